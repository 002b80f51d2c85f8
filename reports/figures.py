"""PNG figures of point clouds: affordance colours, heatmaps, explanations, thumbnails.

Point clouds are drawn by projecting them ourselves (orthographic camera, y up, painter's order
far-to-near) instead of using `mplot3d`: the aspect is exactly equal, and the same camera is used
by the HTML viewer (`reports/static`), so a PNG and the interactive view of a shape start from
the same angle.

The PNG writers do not build matplotlib axes: the layout (rows, panel boxes, where each caption
goes) is computed here with matplotlib's own formulas (gridspec cells, equal-aspect boxes), the
points are rasterised with NumPy (`xpoint.reports.raster`, markers as Agg draws them) and
matplotlib draws only the text (titles, captions, the legend) on one figure. An explanation.png
of 15 panels takes a small fraction of the time a figure of 20 axes with scatter plots takes,
and looks the same (`tests/reports/test_figures.py` compares the two pixel by pixel).
`render_cloud` still draws into a matplotlib axes, for figures of your own.

    fig, ax = plt.subplots()
    render_cloud(ax, points, values=heat, highlight=patch, unfamiliar=~familiar)
    render_explanation_png(expl, "explanation.png")
    png = render_thumbnail(points, colors=affordance_rgb(pred), size=96)   # PNG bytes

matplotlib is imported inside the functions (thumbnails need only NumPy), and every
string is drawn with mathtext off, so a '$' in a file name or shape id is just a '$'.
"""

from __future__ import annotations

import os
import textwrap
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from xpoint.affordances import CLASS_NAMES, NO_LABEL_INDEX
from xpoint.explain.palette import AFFORDANCE_COLORS

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from xpoint.explain.types import Explanation


HEAT_STOPS: tuple[str, ...] = ("#e4e5ec", "#fdd49e", "#fc8d59", "#d7301f", "#7f0000")
"""The sequential heatmap colour map, low to high: light grey (inactive) to dark red."""

PATCH_COLOR = "#111111"
"""Outline of highlighted points (a prototype's patch)."""

UNFAMILIAR_COLOR = "#3b3b46"
"""Crosses over unfamiliar points (no prototype active)."""

DEFAULT_VIEW: tuple[float, float] = (25.0, 30.0)
"""(elevation, azimuth) in degrees: slightly from above, turned a little to the side."""

DEFAULT_MAX_POINTS = 8192
"""Panels subsample larger clouds (seeded) to this many points: pictures, not measurements."""

_CROSS_SCALE, _CROSS_WIDTH, _CROSS_ALPHA = 2.0, 0.6, 0.75
"""Unfamiliar crosses: marker area (times the point's), line width (points), opacity."""
_PATCH_SCALE, _PATCH_WIDTH = 3.0, 0.5
"""Highlighted points: marker area (times the point's) and outline width (points)."""


def hex_to_rgb(color: str) -> tuple[float, float, float]:
    """'#rrggbb' -> (r, g, b) in [0, 1]."""
    c = color.lstrip("#")
    if len(c) != 6:
        raise ValueError(f"expected a #rrggbb colour, got {color!r}")
    return tuple(int(c[i : i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]


def affordance_rgb(classes: np.ndarray) -> np.ndarray:
    """Colours of class indices into CLASS_NAMES.

    Args:
        classes: (M,) int in [0, 18]; anything else is drawn as No Label.

    Returns:
        (M, 3) float in [0, 1].
    """
    palette = np.array([hex_to_rgb(c) for c in AFFORDANCE_COLORS])
    idx = np.asarray(classes).astype(np.int64).reshape(-1)
    idx = np.where((idx >= 0) & (idx < len(CLASS_NAMES)), idx, NO_LABEL_INDEX)
    return palette[idx]


def heat_cmap():
    """The matplotlib colour map built from HEAT_STOPS (shared with the HTML viewer)."""
    from matplotlib.colors import LinearSegmentedColormap

    return LinearSegmentedColormap.from_list("xpoint_heat", [hex_to_rgb(c) for c in HEAT_STOPS])


_HEAT_LUT_SIZE = 256
"""Entries of the heat colour map's lookup table (matplotlib's default N)."""


def heat_colors(t: np.ndarray) -> np.ndarray:
    """`heat_cmap()(t)` without matplotlib: (M,) values in [0, 1] -> (M, 4) RGBA.

    The same 256-entry lookup table and index rule (floor(t * 256), 1.0 in the last entry).
    """
    stops = np.array([hex_to_rgb(c) for c in HEAT_STOPS])
    at = np.linspace(0.0, 1.0, len(stops))
    x = np.linspace(0.0, 1.0, _HEAT_LUT_SIZE)
    lut = np.stack([np.interp(x, at, stops[:, ch]) for ch in range(3)], axis=1)
    lut = np.clip(lut, 0.0, 1.0)
    idx = (np.asarray(t, dtype=np.float64) * _HEAT_LUT_SIZE).astype(np.int64)
    idx = np.clip(idx, 0, _HEAT_LUT_SIZE - 1)
    return np.concatenate([lut[idx], np.ones((idx.shape[0], 1))], axis=1)


def camera_rotation(view: tuple[float, float] = DEFAULT_VIEW) -> np.ndarray:
    """Rotation of the orthographic camera: azimuth about y (up), then elevation about x.

    Returns:
        (3, 3) R; for a point p, (R @ p)[0] is screen right, [1] screen up, [2] towards the
        viewer. The HTML viewer uses the same formula.
    """
    elev, azim = np.deg2rad(view[0]), np.deg2rad(view[1])
    ce, se, ca, sa = np.cos(elev), np.sin(elev), np.cos(azim), np.sin(azim)
    ry = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ce, -se], [0.0, se, ce]])
    return rx @ ry


def project_points(points: np.ndarray, view: tuple[float, float] = DEFAULT_VIEW) -> np.ndarray:
    """Camera coordinates of `points` (M, 3) after centring on the bounding box: (M, 3)."""
    pts = np.asarray(points, dtype=np.float64)
    ok = pts[np.isfinite(pts).all(axis=1)]  # non-finite points do not move the centre
    centre = (ok.min(axis=0) + ok.max(axis=0)) / 2.0 if len(ok) else np.zeros(3)
    with np.errstate(invalid="ignore"):  # non-finite points stay non-finite (not drawn)
        return (pts - centre) @ camera_rotation(view).T


def _as_mask(sel: np.ndarray | Sequence[int] | None, m: int, name: str) -> np.ndarray | None:
    """A boolean mask (M,) from a mask or an index list; None stays None."""
    if sel is None:
        return None
    arr = np.asarray(sel)
    if arr.dtype == bool:
        if arr.shape != (m,):
            raise ValueError(f"{name}: mask of shape {arr.shape} for {m} points")
        return arr
    idx = arr.astype(np.int64).reshape(-1)
    if idx.size and (idx.min() < -m or idx.max() >= m):
        raise ValueError(f"{name}: index out of range for {m} points")
    mask = np.zeros(m, dtype=bool)
    mask[idx] = True
    return mask


def render_cloud(
    ax: Axes,
    points: np.ndarray,
    values: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    cmap: Any = None,
    vmin: float | None = None,
    vmax: float | None = None,
    size: float = 4.0,
    view: tuple[float, float] = DEFAULT_VIEW,
    highlight: np.ndarray | Sequence[int] | None = None,
    unfamiliar: np.ndarray | None = None,
    depth_shade: float = 0.35,
    max_points: int | None = DEFAULT_MAX_POINTS,
    seed: int = 0,
) -> Any:
    """Draw a point cloud into a plain 2D axes as an orthographic 3D view.

    Points are sorted far to near (painter's order), far points are faded towards white by up
    to `depth_shade`, and the axes get an equal aspect with no ticks.

    Args:
        ax: a 2D matplotlib axes.
        points: (M, 3); data y is drawn vertical.
        values: (M,) scalars mapped through `cmap` (default: the heat map) over [vmin, vmax]
            (default: the values' range). Ignored when `colors` is given.
        colors: (M, 3) or (M, 4) RGB(A) in [0, 1]. Neither: a neutral grey.
        size: marker area in points^2.
        view: (elevation, azimuth) in degrees.
        highlight: (M,) bool mask or indices, drawn larger with a dark outline on top.
        unfamiliar: (M,) bool mask, drawn as dark crosses on top.
        max_points: subsample (seeded) clouds larger than this; None keeps every point.

    Returns:
        The scatter collection of the base layer (for a colour bar).
    """
    cloud = prepare_cloud(
        points, values, colors, cmap, vmin, vmax, view, highlight, unfamiliar, depth_shade,
        max_points, seed,
    )  # fmt: skip
    cam, rgba = cloud.cam, cloud.rgba
    base = ax.scatter(
        cam[:, 0], cam[:, 1], c=rgba, s=size, linewidths=0, marker="o", rasterized=False
    )
    sel = cloud.unfamiliar
    if sel is not None and sel.any():
        ax.scatter(
            cam[sel, 0],
            cam[sel, 1],
            s=size * _CROSS_SCALE,
            marker="x",
            linewidths=_CROSS_WIDTH,
            c=UNFAMILIAR_COLOR,
            alpha=_CROSS_ALPHA,
        )
    sel = cloud.highlight
    if sel is not None and sel.any():
        ax.scatter(
            cam[sel, 0],
            cam[sel, 1],
            c=rgba[sel],
            s=size * _PATCH_SCALE,
            marker="o",
            edgecolors=PATCH_COLOR,
            linewidths=_PATCH_WIDTH,
        )
    _frame(ax, cam)
    return base


@dataclass
class Cloud:
    """A cloud ready to draw: camera coordinates in painter's order and final colours.

    Attributes:
        cam: (K, 3) camera coordinates (x right, y up, z towards the viewer), far to near.
        rgba: (K, 4) colours, depth-faded.
        highlight, unfamiliar: (K,) bool masks in the same order, or None.
    """

    cam: np.ndarray
    rgba: np.ndarray
    highlight: np.ndarray | None
    unfamiliar: np.ndarray | None


def prepare_cloud(
    points: np.ndarray,
    values: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    cmap: Any = None,
    vmin: float | None = None,
    vmax: float | None = None,
    view: tuple[float, float] = DEFAULT_VIEW,
    highlight: np.ndarray | Sequence[int] | None = None,
    unfamiliar: np.ndarray | None = None,
    depth_shade: float = 0.35,
    max_points: int | None = DEFAULT_MAX_POINTS,
    seed: int = 0,
) -> Cloud:
    """Project, subsample, sort far to near and colour a cloud (arguments as `render_cloud`)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got {pts.shape}")
    m = pts.shape[0]
    hi = _as_mask(highlight, m, "highlight")
    unf = _as_mask(unfamiliar, m, "unfamiliar")
    rgba = _point_colors(m, values, colors, cmap, vmin, vmax)

    keep = np.arange(m)
    if max_points is not None and m > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(m, size=max_points, replace=False))
        if hi is not None:  # never drop the highlighted points
            keep = np.union1d(keep, np.flatnonzero(hi))
    keep = keep[np.isfinite(pts[keep]).all(axis=1)]  # non-finite points are not drawn
    cam = project_points(pts, view)[keep]
    rgba = rgba[keep]
    order = np.argsort(cam[:, 2], kind="stable")
    cam, rgba = cam[order], rgba[order]
    if depth_shade > 0 and len(cam):
        z = cam[:, 2]
        span = float(z.max() - z.min()) or 1.0
        fade = depth_shade * (z.max() - z) / span
        rgba = rgba.copy()
        rgba[:, :3] = rgba[:, :3] * (1.0 - fade[:, None]) + fade[:, None]

    hi_sel = hi[keep][order] if hi is not None else None
    unf_sel = unf[keep][order] if unf is not None else None
    return Cloud(cam=cam, rgba=rgba, highlight=hi_sel, unfamiliar=unf_sel)


def _point_colors(
    m: int,
    values: np.ndarray | None,
    colors: np.ndarray | None,
    cmap: Any,
    vmin: float | None,
    vmax: float | None,
) -> np.ndarray:
    """(M, 4) RGBA from explicit colours, values through a colour map, or grey."""
    if colors is not None:
        col = np.asarray(colors, dtype=np.float64)
        if col.shape not in ((m, 3), (m, 4)):
            raise ValueError(f"colors must be ({m}, 3) or ({m}, 4), got {col.shape}")
        if col.shape[1] == 3:
            col = np.concatenate([col, np.ones((m, 1))], axis=1)
        return col
    if values is not None:
        val = np.asarray(values, dtype=np.float64).reshape(-1)
        if val.shape != (m,):
            raise ValueError(f"values must be ({m},), got {val.shape}")
        finite = val[np.isfinite(val)]
        lo = float(vmin) if vmin is not None else (float(finite.min()) if finite.size else 0.0)
        hi = float(vmax) if vmax is not None else (float(finite.max()) if finite.size else 1.0)
        t = (val - lo) / (hi - lo) if hi > lo else np.zeros(m)
        t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
        if cmap is None:
            return heat_colors(t)
        return np.asarray(cmap(t), dtype=np.float64)
    grey = hex_to_rgb(AFFORDANCE_COLORS[NO_LABEL_INDEX])
    return np.tile([*grey, 1.0], (m, 1))


def _frame(ax: Axes, cam: np.ndarray) -> None:
    """Equal aspect, a little margin, no axes decoration."""
    if len(cam):
        r = float(np.abs(cam[:, :2]).max()) or 1.0
    else:
        r = 1.0
    ax.set_xlim(-r * 1.05, r * 1.05)
    ax.set_ylim(-r * 1.05, r * 1.05)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_axis_off()


def affordance_legend(
    ax: Axes | Figure,
    classes: Sequence[int],
    loc: str = "center left",
    fontsize: float = 8.0,
    **kwargs: Any,
) -> Any:
    """A legend of the affordance colours of `classes` (indices into CLASS_NAMES), in an axes
    or a figure (then place it with `bbox_to_anchor`)."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            markersize=6,
            markerfacecolor=AFFORDANCE_COLORS[c],
            markeredgewidth=0,
            label=CLASS_NAMES[c].replace("_", " "),
        )
        for c in classes
    ]
    options: dict[str, Any] = {"loc": loc, "fontsize": fontsize, "frameon": False}
    options.update(handletextpad=0.3, borderaxespad=0.0, **kwargs)
    legend = ax.legend(handles=handles, **options)
    for text in legend.get_texts():
        text.set_parse_math(False)
    return legend


def present_classes(*predictions: np.ndarray) -> list[int]:
    """Sorted class indices present in any of the (M,) arrays, No Label last."""
    found: set[int] = set()
    for p in predictions:
        found.update(int(c) for c in np.unique(np.asarray(p)))
    found = {c if 0 <= c < len(CLASS_NAMES) else NO_LABEL_INDEX for c in found}
    return sorted(found, key=lambda c: (c == NO_LABEL_INDEX, c))


def label_classes(labels: np.ndarray) -> np.ndarray:
    """Ground-truth class per point from soft scores (M, 18): argmax, No Label below 0.5."""
    lab = np.asarray(labels, dtype=np.float64)
    cls = lab.argmax(axis=1)
    return np.where(lab.max(axis=1) >= 0.5, cls, NO_LABEL_INDEX)


# ---------------------------------------------------------------------------- layout

_PANEL = 2.5  # inches per panel
_ROW_TITLE = 0.75  # inches above each row for its title
_TITLE_SIZE = 9.5
_CAPTION_SIZE = 8.0
_TITLE_COLOR = "#222222"
_MESSAGE_COLOR = "#555555"
_CAPTION_PAD = 2.0  # points between a panel and its caption

Box = tuple[float, float, float, float]
"""(x0, y0, width, height) in figure fractions, y up (matplotlib's figure coordinates)."""


@dataclass
class _Panel:
    box: Box  # the square box of the cloud (the equal-aspect axes box)
    cloud: Cloud
    size: float  # marker area in points^2


@dataclass
class Layout:
    """What a figure shows and where: clouds, texts and legends, in figure fractions.

    Attributes:
        width, height: inches.
        panels: point clouds in square boxes.
        texts: (x, y, text, style, dy) with style the matplotlib text properties and dy an
            offset upwards in points.
        legends: (classes, box) affordance legends, centred left in the box.
    """

    width: float
    height: float
    panels: list[_Panel] = field(default_factory=list)
    texts: list[tuple[float, float, str, dict[str, Any], float]] = field(default_factory=list)
    legends: list[tuple[list[int], Box]] = field(default_factory=list)


def _square(cell: Box, layout: Layout) -> Box:
    """The largest square (in inches) centred in `cell`: matplotlib's equal-aspect axes box."""
    x0, y0, w, h = cell
    side = min(w * layout.width, h * layout.height)  # inches
    sw, sh = side / layout.width, side / layout.height
    return (x0 + (w - sw) / 2.0, y0 + (h - sh) / 2.0, sw, sh)


def _row_cells(layout: Layout, row: Box, columns: int, title: str) -> list[Box]:
    """A row: its title (at most two lines, bold) and the boxes of its `columns` panel slots."""
    lines = textwrap.wrap(title, 26 * columns) or [""]
    if len(lines) > 2:
        lines = [lines[0], textwrap.shorten(" ".join(lines[1:]), 26 * columns, placeholder=" …")]
    rx, ry, rw, rh = row
    style = {
        "fontsize": _TITLE_SIZE,
        "ha": "left",
        "va": "top",
        "fontweight": "bold",
        "color": _TITLE_COLOR,
    }
    layout.texts.append((rx + 0.012 * rw, ry + 0.99 * rh, "\n".join(lines), style, 0.0))
    row_height = rh * layout.height  # inches
    left, right, bottom, wspace = 0.01, 0.99, 0.02, 0.06
    top = 1.0 - (0.08 + 0.17 * len(lines) + 0.32) / row_height
    cell_w = (right - left) / (columns + wspace * (columns - 1))
    return [
        (rx + (left + c * cell_w * (1.0 + wspace)) * rw, ry + bottom * rh, cell_w * rw,
         (top - bottom) * rh)
        for c in range(columns)
    ]  # fmt: skip


def _caption(layout: Layout, box: Box, text: str, width: int = 34) -> None:
    """A panel caption centred above its box (as an axes title with pad 2)."""
    x0, y0, w, h = box
    style = {"fontsize": _CAPTION_SIZE, "ha": "center", "va": "baseline"}
    lines = "\n".join(textwrap.wrap(text, width)) or " "
    layout.texts.append((x0 + w / 2.0, y0 + h, lines, style, _CAPTION_PAD))


def _message(layout: Layout, box: Box, text: str, **style: Any) -> None:
    """Text centred in a box."""
    x0, y0, w, h = box
    style = {"fontsize": _CAPTION_SIZE, "ha": "center", "va": "center", **style}
    layout.texts.append((x0 + w / 2.0, y0 + h / 2.0, text, style, 0.0))


def _cloud(
    layout: Layout, cell: Box, points: np.ndarray, caption: str, width: int = 34, **kwargs: Any
) -> None:
    """A point-cloud panel in `cell`: drawn in the cell's centred square, captioned above."""
    pts = np.asarray(points, dtype=np.float64)
    cloud = prepare_cloud(pts, **kwargs)
    box = _square(cell, layout)
    layout.panels.append(_Panel(box, cloud, _size(len(pts))))
    _caption(layout, box, caption, width)


def prediction_row(layout: Layout, row: Box, expl: Explanation, columns: int) -> None:
    """Row 0: the input coloured by predicted affordance (and the ground truth when known),
    familiarity, and the legend of the affordances shown."""
    pred = np.asarray(expl.predicted)
    name = str(expl.json_dict().get("input", {}).get("name", "input"))
    unfamiliar = ~np.asarray(expl.familiar, dtype=bool)
    unf = float(np.mean(unfamiliar)) if len(pred) else 0.0
    cells = _row_cells(layout, row, columns, f"{name}: {len(pred)} points, {unf:.0%} unfamiliar")
    classes = [pred]
    panels: list[tuple[str, dict[str, Any]]] = [
        ("predicted affordance", {"colors": affordance_rgb(pred)})
    ]
    if expl.labels is not None:
        gt = label_classes(expl.labels)
        classes.append(gt)
        panels.append(("ground truth", {"colors": affordance_rgb(gt)}))
    panels.append(
        (
            "familiarity: crosses where no prototype is active",
            {
                "colors": np.tile([*hex_to_rgb(HEAT_STOPS[0]), 1.0], (len(pred), 1)),
                "unfamiliar": unfamiliar,
            },
        )
    )
    panels = panels[: max(columns - 1, 1)]
    for cell, (title, kwargs) in zip(cells, panels):
        _cloud(layout, cell, expl.points, title, **kwargs)
    if columns > len(panels):
        layout.legends.append((present_classes(*classes), cells[len(panels)]))


def affordance_row(
    layout: Layout, row: Box, expl: Explanation, affordance: dict[str, Any], columns: int
) -> None:
    """One predicted affordance: its top prototype's heatmap beside that prototype's examples.

    Args:
        affordance: one entry of `expl.data["affordances"]`.
        columns: panel slots; the heatmap takes the first, training examples the rest.
    """
    title = str(affordance.get("sentence") or affordance.get("name", ""))
    cells = _row_cells(layout, row, columns, title)
    protos = affordance.get("prototypes") or []
    if not protos:
        _message(layout, cells[0], "no prototype of this affordance")
        return
    top = protos[0]
    j = int(top["prototype"])
    heat = expl.heatmaps.get(j)
    if heat is None:
        heat = np.zeros(len(expl.points))
    caption = (
        f"prototype {j} on the input: a={_num(top.get('activation'))}, "
        f"contribution {_num(top.get('contribution'))}"
    )
    unfamiliar = ~np.asarray(expl.familiar, bool)
    _cloud(layout, cells[0], expl.points, caption, values=heat, unfamiliar=unfamiliar, vmin=0.0)
    examples = list(expl.examples.get(j, []))[: columns - 1]
    if not examples:
        message = "no training examples\n(the model is not projected)"
        _message(layout, cells[1] if columns > 1 else cells[0], message, color=_MESSAGE_COLOR)
        return
    for cell, ex in zip(cells[1:], examples):
        caption = f"{ex.category} {ex.shape_id} (a={_num(ex.activation)})"
        _cloud(
            layout,
            cell,
            ex.coords,
            caption,
            values=np.asarray(ex.heatmap, dtype=np.float64),
            highlight=np.asarray(ex.patch, dtype=np.int64),
            vmin=0.0,
        )


def _size(m: int) -> float:
    """Marker area that keeps a cloud readable at any point count."""
    return float(np.clip(9000.0 / max(m, 1), 0.6, 8.0))


def _num(x: Any) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return "?"
    if not np.isfinite(v):
        return "n/a"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def explanation_layout(expl: Explanation, max_examples: int = 3) -> Layout:
    """The explanation as one figure: a prediction row, then one row per predicted affordance.

    Args:
        expl: the explanation (arrays per original point, M).
        max_examples: training examples shown per affordance (columns = 1 + max_examples).
    """
    affordances = list(expl.json_dict().get("affordances") or [])
    columns = max(3, 1 + max_examples)
    rows = 1 + max(len(affordances), 1)
    layout = Layout(columns * _PANEL, rows * (_PANEL + _ROW_TITLE))

    def row(i: int) -> Box:
        return (0.0, 1.0 - (i + 1) / rows, 1.0, 1.0 / rows)

    prediction_row(layout, row(0), expl, columns)
    for i, aff in enumerate(affordances):
        affordance_row(layout, row(i + 1), expl, aff, columns)
    if not affordances:  # centred where a default subplot of the row would be
        x0, y0, w, h = row(1)
        box = (x0 + 0.125 * w, y0 + 0.11 * h, 0.775 * w, 0.77 * h)
        _message(layout, box, "no affordance predicted on this shape", fontsize=_TITLE_SIZE)
    return layout


# ---------------------------------------------------------------------------- drawing


def _text_figure(
    layout: Layout,
    dpi: float,
    texts: Sequence[int] | None = None,
    legends: Sequence[int] | None = None,
) -> tuple[Figure, list[Any]]:
    """A Figure with the layout's texts and legends (no axes, no points).

    Args:
        texts, legends: which of them (indices; default all).

    Returns:
        The figure and its artists: the texts, then the legends.
    """
    from matplotlib.transforms import ScaledTranslation

    fig = _new_figure(layout.width, layout.height, dpi)
    artists = []
    for i in range(len(layout.texts)) if texts is None else texts:
        x, y, text, style, dy = layout.texts[i]
        transform = fig.transFigure
        if dy:
            transform = transform + ScaledTranslation(0.0, dy / 72.0, fig.dpi_scale_trans)
        artists.append(fig.text(x, y, text, transform=transform, parse_math=False, **style))
    for i in range(len(layout.legends)) if legends is None else legends:
        classes, box = layout.legends[i]
        artists.append(
            affordance_legend(
                fig, classes, ncols=1, bbox_to_anchor=box, bbox_transform=fig.transFigure
            )
        )
    return fig, artists


def _new_figure(width: float, height: float, dpi: float = 100.0) -> Figure:
    """A Figure on the Agg canvas, not registered with pyplot (safe in workers and threads)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _agg_canvas(fig: Figure) -> FigureCanvasAgg:
    """The Agg canvas of a `_new_figure` (its pixels and renderer)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas
    if not isinstance(canvas, FigureCanvasAgg):
        raise TypeError(f"expected a figure on the Agg canvas, got {type(canvas).__name__}")
    return canvas


def _draw_panel(image: np.ndarray, panel: _Panel, dpi: float, fig_px: tuple[float, float]):
    """Rasterise one panel's cloud into `image` (H, W, 3) float, where the axes would be."""
    from xpoint.reports import raster

    cam, rgba = panel.cloud.cam, panel.cloud.rgba
    if not len(cam):
        return
    r = float(np.abs(cam[:, :2]).max()) or 1.0
    lo, span = -r * 1.05, 2.1 * r
    x0, y0, w, h = panel.box
    fw, fh = fig_px
    height = image.shape[0]
    px = (x0 + (cam[:, 0] - lo) / span * w) * fw
    py = height - (y0 + (cam[:, 1] - lo) / span * h) * fh  # image rows run down
    scale = dpi / 72.0
    raster.splat_discs(image, px, py, 0.5 * np.sqrt(panel.size) * scale, rgba)
    unf = panel.cloud.unfamiliar
    if unf is not None and unf.any():
        raster.splat_crosses(
            image,
            px[unf],
            py[unf],
            0.5 * np.sqrt(panel.size * _CROSS_SCALE) * scale,
            _CROSS_WIDTH * scale,
            hex_to_rgb(UNFAMILIAR_COLOR),
            alpha=_CROSS_ALPHA,
        )
    hi = panel.cloud.highlight
    if hi is not None and hi.any():
        raster.splat_discs(
            image,
            px[hi],
            py[hi],
            0.5 * np.sqrt(panel.size * _PATCH_SCALE) * scale,
            rgba[hi],
            edge_color=hex_to_rgb(PATCH_COLOR),
            edge_width=_PATCH_WIDTH * scale,
        )


_TEXT_CACHE: OrderedDict[tuple[Any, ...], tuple[int, int, np.ndarray]] = OrderedDict()
"""Drawn texts and legends, by what and where they are: (row, column, RGB pixels on white)."""
_TEXT_CACHE_SIZE = 1024
_TEXT_MARGIN = 3  # pixels kept around a text's extent (antialiasing, glyph overhang)


def _text_keys(layout: Layout, dpi: float) -> list[tuple[Any, ...]]:
    """A key per text, then per legend: everything its pixels depend on."""
    page = (layout.width, layout.height, float(dpi))
    keys: list[tuple[Any, ...]] = []
    for x, y, text, style, dy in layout.texts:
        keys.append(("text", x, y, text, tuple(sorted(style.items())), dy, *page))
    for classes, box in layout.legends:
        keys.append(("legend", tuple(classes), tuple(box), *page))
    return keys


def _draw_texts(layout: Layout, dpi: float) -> np.ndarray:
    """The layout's texts and legends on white: (H, W, 4) uint8, as matplotlib draws them.

    A text or legend drawn before at the same place (a caption shown for every shape of a
    report) is pasted from a cache instead of being drawn again; texts are dark on white and do
    not overlap, so pasting (the darker of the two pixels) gives the same pixels.
    """
    keys = _text_keys(layout, dpi)
    missing = [i for i, key in enumerate(keys) if key not in _TEXT_CACHE]
    n_texts = len(layout.texts)
    fig, artists = _text_figure(
        layout,
        dpi,
        [i for i in missing if i < n_texts],
        [i - n_texts for i in missing if i >= n_texts],
    )
    canvas = _agg_canvas(fig)
    canvas.draw()
    rgba = np.array(canvas.buffer_rgba())  # (H, W, 4) uint8, white where nothing is
    height, width = rgba.shape[:2]
    if missing:
        renderer = canvas.get_renderer()
        boxes = []
        for artist in artists:
            ext = artist.get_window_extent(renderer)
            m = _TEXT_MARGIN
            r0 = max(int(np.floor(height - ext.y1)) - m, 0)
            r1 = min(int(np.ceil(height - ext.y0)) + m, height)
            c0 = max(int(np.floor(ext.x0)) - m, 0)
            c1 = min(int(np.ceil(ext.x1)) + m, width)
            boxes.append((r0, r1, c0, c1))
        for i, (key, (r0, r1, c0, c1)) in enumerate(zip((keys[j] for j in missing), boxes)):
            overlaps = any(
                r0 < b[1] and b[0] < r1 and c0 < b[3] and b[2] < c1
                for j, b in enumerate(boxes)
                if j != i
            )
            if not overlaps and r1 > r0 and c1 > c0:  # alone in its box: reusable as it is
                _TEXT_CACHE[key] = (r0, c0, rgba[r0:r1, c0:c1, :3].copy())
                while len(_TEXT_CACHE) > _TEXT_CACHE_SIZE:
                    _TEXT_CACHE.popitem(last=False)
    for i, key in enumerate(keys):
        if i in missing:
            continue
        _TEXT_CACHE.move_to_end(key)
        r0, c0, pixels = _TEXT_CACHE[key]
        r1, c1 = min(r0 + pixels.shape[0], height), min(c0 + pixels.shape[1], width)
        target = rgba[r0:r1, c0:c1, :3]
        np.minimum(target, pixels[: r1 - r0, : c1 - c0], out=target)
    return rgba


def render_layout(layout: Layout, dpi: float = 100.0, texts: bool = True) -> np.ndarray:
    """Draw a layout: (H, W, 4) uint8 RGBA, H = height * dpi and W = width * dpi pixels.

    texts: False draws only the clouds (on white).
    """
    if texts:
        rgba = _draw_texts(layout, dpi)
    else:
        fig, _ = _text_figure(layout, dpi, texts=[], legends=[])
        canvas = _agg_canvas(fig)
        canvas.draw()
        rgba = np.array(canvas.buffer_rgba())
    height, width = rgba.shape[:2]
    fig_px = (layout.width * dpi, layout.height * dpi)
    for panel in layout.panels:
        # work on the rows and columns the panel covers (plus a marker's reach)
        x0, y0, w, h = panel.box
        pad = int(np.ceil(np.sqrt(8.0 * _PATCH_SCALE) * dpi / 72.0)) + 2
        c0 = max(int(x0 * fig_px[0]) - pad, 0)
        c1 = min(int((x0 + w) * fig_px[0]) + pad + 1, width)
        r0 = max(int(height - (y0 + h) * fig_px[1]) - pad, 0)
        r1 = min(int(height - y0 * fig_px[1]) + pad + 1, height)
        crop = rgba[r0:r1, c0:c1, :3].astype(np.float32) * np.float32(1.0 / 255.0)
        shifted = _Panel(
            (x0 - c0 / fig_px[0], y0 - (height - r1) / fig_px[1], w, h), panel.cloud, panel.size
        )
        _draw_panel(crop, shifted, dpi, fig_px)
        np.clip(crop, 0.0, 1.0, out=crop)
        rgba[r0:r1, c0:c1, :3] = (crop * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)
    return rgba


def warm_up_drawing(dpi: float = 100.0) -> None:
    """Draw a small throwaway figure of every kind of element an explanation has (a bold row
    title, a captioned heatmap cloud with unfamiliar crosses and a highlighted patch, a message,
    the legend of all classes) and encode it, so that a rendering process loads its fonts and
    code paths before its first real figure (0.37 -> 0.24 s for the first explanation's files
    on this project's machine). Nothing is written and the text cache is left as it was."""
    rng = np.random.default_rng(0)
    points = rng.standard_normal((256, 3))
    layout = Layout(3 * _PANEL, _PANEL + _ROW_TITLE)
    cells = _row_cells(layout, (0.0, 0.0, 1.0, 1.0), 3, "warm-up 0123456789: can grasp like")
    _cloud(
        layout,
        cells[0],
        points,
        "prototype 0 on the input: a=1.23, contribution -4.56",
        values=rng.random(256),
        unfamiliar=rng.random(256) < 0.1,
        highlight=np.arange(8),
        vmin=0.0,
    )
    _message(layout, cells[1], "no training examples\n(the model is not projected)")
    layout.legends.append((list(range(len(CLASS_NAMES))), cells[2]))
    saved = OrderedDict(_TEXT_CACHE)
    try:
        rgba = render_layout(layout, dpi)
    finally:
        _TEXT_CACHE.clear()
        _TEXT_CACHE.update(saved)
    from xpoint.reports.raster import encode_png

    encode_png(rgba[..., :3], dpi=dpi, text={"Software": "xpoint (matplotlib text)"})


def _write_png(rgba: np.ndarray, path: str | os.PathLike[str], dpi: float) -> None:
    """Write the RGB channels of an opaque RGBA image as a PNG, atomically."""
    from xpoint.io import atomic_path
    from xpoint.reports.raster import encode_png

    data = encode_png(rgba[..., :3], dpi=dpi, text={"Software": "xpoint (matplotlib text)"})
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def explanation_figure(expl: Explanation, max_examples: int = 3, dpi: float = 100.0) -> Figure:
    """The explanation as a matplotlib Figure (texts, legend, and the clouds as one image).

    `render_explanation_png` writes the same picture without this figure's image step.
    """
    layout = explanation_layout(expl, max_examples=max_examples)
    fig, _ = _text_figure(layout, dpi)
    fig.figimage(render_layout(layout, dpi, texts=False), zorder=-1, origin="upper")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 100) -> None:
    """Write `fig` as a PNG atomically (never a half-written file)."""
    from matplotlib.text import Text

    from xpoint.io import atomic_path

    for text in fig.findobj(Text):  # names come from files: `$...$` is text, never mathtext
        if isinstance(text, Text):
            text.set_parse_math(False)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, facecolor="white")


def render_explanation_png(
    expl: Explanation, path: str | os.PathLike[str], dpi: int = 100, max_examples: int = 3
) -> float:
    """Write `explanation.png`: the input by predicted affordance, then per predicted affordance
    its top prototype's heatmap on the input (unfamiliar points crossed) beside the training
    patches that prototype was projected onto.

    Returns:
        The seconds it took (layout, drawing and PNG encoding).
    """
    t0 = time.perf_counter()
    layout = explanation_layout(expl, max_examples=max_examples)
    _write_png(render_layout(layout, dpi), path, dpi)
    return time.perf_counter() - t0


def render_prediction_png(expl: Explanation, path: str | os.PathLike[str], dpi: int = 100) -> None:
    """Prediction, ground truth (when known) and familiarity with the affordance legend."""
    columns = 4 if expl.labels is not None else 3
    layout = Layout(columns * _PANEL, _PANEL + _ROW_TITLE)
    prediction_row(layout, (0.0, 0.0, 1.0, 1.0), expl, columns)
    _write_png(render_layout(layout, dpi), path, dpi)


def render_affordance_png(
    expl: Explanation,
    affordance: dict[str, Any],
    path: str | os.PathLike[str],
    max_examples: int = 3,
    dpi: int = 100,
) -> None:
    """One affordance row (heatmap + training patches) as a PNG."""
    columns = 1 + max_examples
    layout = Layout(columns * _PANEL, _PANEL + _ROW_TITLE)
    affordance_row(layout, (0.0, 0.0, 1.0, 1.0), expl, affordance, columns)
    _write_png(render_layout(layout, dpi), path, dpi)


def render_values_png(
    points: np.ndarray,
    path: str | os.PathLike[str],
    title: str,
    values: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    highlight: np.ndarray | Sequence[int] | None = None,
    unfamiliar: np.ndarray | None = None,
    dpi: int = 100,
    colorbar: bool = False,
) -> None:
    """A single panel (one cloud, one map) as a PNG: heatmaps, familiarity, prototypes."""
    layout = Layout(_PANEL * (1.25 if colorbar else 1.0), _PANEL + 0.3)
    cell = (0.02, 0.02, 0.76 if colorbar else 0.96, 0.84)
    kwargs: dict[str, Any] = {"values": values, "colors": colors, "highlight": highlight}
    kwargs.update(unfamiliar=unfamiliar, vmin=0.0 if values is not None else None)
    _cloud(layout, cell, points, title, 30, **kwargs)
    if not (colorbar and values is not None):
        _write_png(render_layout(layout, dpi), path, dpi)
        return
    import matplotlib.cm as mcm
    from matplotlib.colors import Normalize

    fig, _ = _text_figure(layout, dpi)
    fig.figimage(render_layout(layout, dpi, texts=False), zorder=-1, origin="upper")
    vals = np.asarray(values, dtype=np.float64)
    hi = float(np.nanmax(vals)) if vals.size else 1.0
    cax = fig.add_axes((0.82, 0.15, 0.04, 0.6))
    fig.colorbar(mcm.ScalarMappable(Normalize(0.0, hi if hi > 0 else 1.0), heat_cmap()), cax=cax)
    cax.tick_params(labelsize=6)
    save_figure(fig, path, dpi=dpi)


# ---------------------------------------------------------------------------- thumbnails


def thumbnail_image(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    values: np.ndarray | None = None,
    size: int = 96,
    view: tuple[float, float] = DEFAULT_VIEW,
    highlight: np.ndarray | Sequence[int] | None = None,
    unfamiliar: np.ndarray | None = None,
) -> np.ndarray:
    """A square thumbnail of a cloud on white, without matplotlib: (size, size, 3) uint8.

    Colours as `render_cloud` (`colors`, else `values` through the heat map from 0, else grey);
    the markers are those of a panel scaled to the thumbnail.
    """
    from xpoint.reports import raster

    if size < 8:
        raise ValueError(f"thumbnail size must be >= 8 pixels, got {size}")
    pts = np.asarray(points, dtype=np.float64)
    cloud = prepare_cloud(
        pts, values=values, colors=colors, vmin=0.0 if values is not None else None, view=view,
        highlight=highlight, unfamiliar=unfamiliar,
    )  # fmt: skip
    image = np.ones((size, size, 3))
    if len(cloud.cam):
        r = float(np.abs(cloud.cam[:, :2]).max()) or 1.0
        px = (cloud.cam[:, 0] + 1.05 * r) / (2.1 * r) * size
        py = size - (cloud.cam[:, 1] + 1.05 * r) / (2.1 * r) * size
        # a panel is ~220 px wide at 100 dpi: scale its markers, but keep them visible
        radius = max(0.5 * np.sqrt(_size(len(pts))) * 100.0 / 72.0 * size / 220.0, 0.6)
        raster.splat_discs(image, px, py, radius, cloud.rgba)
        if cloud.unfamiliar is not None and cloud.unfamiliar.any():
            sel = cloud.unfamiliar
            half, width = 1.4 * radius, max(0.6 * radius, 0.5)
            color = hex_to_rgb(UNFAMILIAR_COLOR)
            raster.splat_crosses(image, px[sel], py[sel], half, width, color, _CROSS_ALPHA)
        if cloud.highlight is not None and cloud.highlight.any():
            sel = cloud.highlight
            edge = hex_to_rgb(PATCH_COLOR)
            raster.splat_discs(image, px[sel], py[sel], 1.7 * radius, cloud.rgba[sel], edge, 0.5)
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def render_thumbnail(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    values: np.ndarray | None = None,
    size: int = 96,
    **kwargs: Any,
) -> bytes:
    """`thumbnail_image` encoded as PNG bytes (for an <img src="data:..."> or a file).

    Args:
        points: (M, 3).
        colors: (M, 3|4) RGB(A) in [0, 1], e.g. `affordance_rgb(predicted)`.
        values: (M,) heat values (used when `colors` is None).
        size: width and height in pixels.
        kwargs: view, highlight, unfamiliar (as `thumbnail_image`).
    """
    from xpoint.reports.raster import encode_png

    return encode_png(thumbnail_image(points, colors, values, size, **kwargs))


def write_thumbnail(path: str | os.PathLike[str], points: np.ndarray, **kwargs: Any) -> None:
    """Write `render_thumbnail(points, **kwargs)` to `path` atomically."""
    from xpoint.io import atomic_path

    data = render_thumbnail(points, **kwargs)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
