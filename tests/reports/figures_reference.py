"""The matplotlib-axes figures as they were drawn before NumPy rasterisation (commit d33dc02).

Kept verbatim as the test oracle of `xpoint.reports.figures`: `test_figures.py` renders the same
explanations with both and compares the pixels. One axes per panel, `scatter` for the points,
subfigures per row; slow (most of the time goes to building the axes), but it is what the
figures looked like.
"""

from __future__ import annotations

import os
import textwrap
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from xpoint.affordances import CLASS_NAMES, NO_LABEL_INDEX

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure, SubFigure
    from xpoint.explain.types import Explanation, TrainingExample

AFFORDANCE_COLORS: tuple[str, ...] = (
    "#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4",
    "#f032e6", "#9dc81e", "#469990", "#9a6324", "#000075", "#800000",
    "#808000", "#e6b800", "#b58ce6", "#2ecc8f", "#ff7fa8", "#d9a066",
    "#c4c4c8",
)  # fmt: skip
"""One colour per CLASS_NAMES entry (19): 18 distinct affordance colours, then grey (No Label)."""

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
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0 if len(pts) else np.zeros(3)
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

    base = ax.scatter(
        cam[:, 0], cam[:, 1], c=rgba, s=size, linewidths=0, marker="o", rasterized=False
    )
    if unf is not None:
        sel = unf[keep][order]
        if sel.any():
            ax.scatter(
                cam[sel, 0],
                cam[sel, 1],
                s=size * 2.0,
                marker="x",
                linewidths=0.6,
                c=UNFAMILIAR_COLOR,
                alpha=0.75,
            )
    if hi is not None:
        sel = hi[keep][order]
        if sel.any():
            ax.scatter(
                cam[sel, 0],
                cam[sel, 1],
                c=rgba[sel],
                s=size * 3.0,
                marker="o",
                edgecolors=PATCH_COLOR,
                linewidths=0.5,
            )
    _frame(ax, cam)
    return base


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
        return np.asarray((cmap or heat_cmap())(t), dtype=np.float64)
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
    ax: Axes, classes: Sequence[int], loc: str = "center left", fontsize: float = 8.0, **kwargs: Any
) -> Any:
    """A legend of the affordance colours of `classes` (indices into CLASS_NAMES)."""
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
    return ax.legend(
        handles=handles,
        loc=loc,
        fontsize=fontsize,
        frameon=False,
        handletextpad=0.3,
        borderaxespad=0.0,
        **kwargs,
    )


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


# ---------------------------------------------------------------------------- explanation rows

_PANEL = 2.5  # inches per panel
_ROW_TITLE = 0.75  # inches above each row for its title
_TITLE_SIZE = 9.5
_CAPTION_SIZE = 8.0


def _new_figure(width: float, height: float) -> Figure:
    """A Figure on the Agg canvas, not registered with pyplot (safe in workers and threads)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _caption(ax: Axes, text: str, width: int = 34) -> None:
    # an explicit y skips matplotlib's automatic title placement (half the drawing time)
    ax.set_title("\n".join(textwrap.wrap(text, width)) or " ", fontsize=_CAPTION_SIZE, pad=2, y=1.0)


def _row_axes(sub: Any, columns: int, title: str) -> np.ndarray:
    """A row: its title (at most two lines, bold) and `columns` panel axes below it."""
    lines = textwrap.wrap(title, 26 * columns) or [""]
    if len(lines) > 2:
        lines = [lines[0], textwrap.shorten(" ".join(lines[1:]), 26 * columns, placeholder=" …")]
    sub.suptitle(
        "\n".join(lines),
        fontsize=_TITLE_SIZE,
        x=0.012,
        ha="left",
        y=0.99,
        va="top",
        fontweight="bold",
        color="#222222",
    )
    row_height = float(sub.bbox.height) / float(sub.dpi)  # inches, figure or subfigure
    top = 1.0 - (0.08 + 0.17 * len(lines) + 0.32) / row_height
    return sub.subplots(
        1,
        columns,
        squeeze=False,
        gridspec_kw={"left": 0.01, "right": 0.99, "bottom": 0.02, "top": top, "wspace": 0.06},
    )[0]


def draw_prediction_row(sub: Figure | SubFigure, expl: Explanation, columns: int) -> None:
    """Row 0: the input coloured by predicted affordance (and the ground truth when known).

    `sub` is a (sub)figure; the row uses `columns` panel slots.
    """
    pred = np.asarray(expl.predicted)
    name = str(expl.data.get("input", {}).get("name", "input"))
    unf = float(np.mean(~np.asarray(expl.familiar, dtype=bool))) if len(pred) else 0.0
    axes = _row_axes(sub, columns, f"{name}: {len(pred)} points, {unf:.0%} unfamiliar")
    unfamiliar = ~np.asarray(expl.familiar, dtype=bool)
    size = _size(len(pred))
    classes = [pred]
    _hide_all(axes)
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
    for ax, (title, kwargs) in zip(axes, panels):
        ax.set_visible(True)
        render_cloud(ax, expl.points, size=size, **kwargs)
        _caption(ax, title)
    if columns > len(panels):
        legend_ax = axes[len(panels)]
        legend_ax.set_visible(True)
        legend_ax.set_axis_off()
        affordance_legend(legend_ax, present_classes(*classes), ncols=1)


def draw_affordance_row(
    sub: Figure | SubFigure, expl: Explanation, affordance: dict[str, Any], columns: int
) -> None:
    """One predicted affordance: its top prototype's heatmap beside that prototype's examples.

    Args:
        affordance: one entry of `expl.data["affordances"]`.
        columns: panel slots; the heatmap takes the first, training examples the rest.
    """
    axes = _row_axes(sub, columns, str(affordance.get("sentence") or affordance.get("name", "")))
    _hide_all(axes)
    protos = affordance.get("prototypes") or []
    ax0 = axes[0]
    ax0.set_visible(True)
    if not protos:
        ax0.set_axis_off()
        ax0.text(
            0.5,
            0.5,
            "no prototype of this affordance",
            ha="center",
            va="center",
            fontsize=_CAPTION_SIZE,
            transform=ax0.transAxes,
        )
        return
    top = protos[0]
    j = int(top["prototype"])
    heat = expl.heatmaps.get(j)
    if heat is None:
        heat = np.zeros(len(expl.points))
    render_cloud(
        ax0,
        expl.points,
        values=heat,
        unfamiliar=~np.asarray(expl.familiar, bool),
        size=_size(len(expl.points)),
        vmin=0.0,
    )
    _caption(
        ax0,
        f"prototype {j} on the input: a={_num(top.get('activation'))}, "
        f"contribution {_num(top.get('contribution'))}",
    )
    examples = list(expl.examples.get(j, []))[: columns - 1]
    if not examples:
        ax = axes[1] if columns > 1 else ax0
        ax.set_visible(True)
        ax.set_axis_off()
        ax.text(
            0.5,
            0.5,
            "no training examples\n(the model is not projected)",
            ha="center",
            va="center",
            fontsize=_CAPTION_SIZE,
            color="#555555",
            transform=ax.transAxes,
        )
        return
    for ax, ex in zip(axes[1:], examples):
        ax.set_visible(True)
        draw_example(ax, ex)


def draw_example(ax: Axes, example: TrainingExample) -> None:
    """A training example: its shape with the prototype's heatmap, the patch outlined."""
    coords = np.asarray(example.coords, dtype=np.float64)
    heat = np.asarray(example.heatmap, dtype=np.float64)
    render_cloud(
        ax,
        coords,
        values=heat,
        highlight=np.asarray(example.patch, dtype=np.int64),
        size=_size(len(coords)),
        vmin=0.0,
    )
    _caption(ax, f"{example.category} {example.shape_id} (a={_num(example.activation)})")


def _hide_all(axes: Sequence[Axes]) -> None:
    for ax in axes:
        ax.set_visible(False)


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


# ---------------------------------------------------------------------------- whole figures


def explanation_figure(expl: Explanation, max_examples: int = 3) -> Figure:
    """The explanation as one figure: a prediction row, then one row per predicted affordance.

    Args:
        expl: the explanation (arrays per original point, M).
        max_examples: training examples shown per affordance (columns = 1 + max_examples).
    """
    affordances = list(expl.data.get("affordances") or [])
    columns = max(3, 1 + max_examples)
    rows = 1 + max(len(affordances), 1)
    fig = _new_figure(columns * _PANEL, rows * (_PANEL + _ROW_TITLE))
    subs = np.atleast_1d(fig.subfigures(rows, 1, hspace=0.0))
    draw_prediction_row(subs[0], expl, columns)
    if affordances:
        for sub, aff in zip(subs[1:], affordances):
            draw_affordance_row(sub, expl, aff, columns)
    else:
        ax = subs[1].subplots()
        ax.set_axis_off()
        ax.text(
            0.5,
            0.5,
            "no affordance predicted on this shape",
            ha="center",
            va="center",
            fontsize=_TITLE_SIZE,
            transform=ax.transAxes,
        )
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 100) -> None:
    """Write `fig` as a PNG atomically (never a half-written file)."""
    from xpoint.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, facecolor="white")


def render_explanation_png(
    expl: Explanation, path: str | os.PathLike[str], dpi: int = 100, max_examples: int = 3
) -> float:
    """Write `explanation.png`: the input by predicted affordance, then per predicted affordance
    its top prototype's heatmap on the input (unfamiliar points crossed) beside the training
    patches that prototype was projected onto.

    Returns:
        The seconds it took (figure building and PNG encoding).
    """
    t0 = time.perf_counter()
    save_figure(explanation_figure(expl, max_examples=max_examples), path, dpi=dpi)
    return time.perf_counter() - t0


def render_prediction_png(expl: Explanation, path: str | os.PathLike[str], dpi: int = 100) -> None:
    """Prediction, ground truth (when known) and familiarity with the affordance legend."""
    columns = 4 if expl.labels is not None else 3
    fig = _new_figure(columns * _PANEL, _PANEL + _ROW_TITLE)
    draw_prediction_row(fig, expl, columns)
    save_figure(fig, path, dpi=dpi)


def render_affordance_png(
    expl: Explanation,
    affordance: dict[str, Any],
    path: str | os.PathLike[str],
    max_examples: int = 3,
    dpi: int = 100,
) -> None:
    """One affordance row (heatmap + training patches) as a PNG."""
    columns = 1 + max_examples
    fig = _new_figure(columns * _PANEL, _PANEL + _ROW_TITLE)
    draw_affordance_row(fig, expl, affordance, columns)
    save_figure(fig, path, dpi=dpi)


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
    fig = _new_figure(_PANEL * (1.25 if colorbar else 1.0), _PANEL + 0.3)
    ax = fig.add_axes((0.02, 0.02, 0.76 if colorbar else 0.96, 0.84))
    render_cloud(
        ax,
        points,
        values=values,
        colors=colors,
        highlight=highlight,
        unfamiliar=unfamiliar,
        size=_size(len(points)),
        vmin=0.0 if values is not None else None,
    )
    _caption(ax, title, 30)
    if colorbar and values is not None:
        import matplotlib.cm as mcm
        from matplotlib.colors import Normalize

        vals = np.asarray(values, dtype=np.float64)
        hi = float(np.nanmax(vals)) if vals.size else 1.0
        cax = fig.add_axes((0.82, 0.15, 0.04, 0.6))
        fig.colorbar(
            mcm.ScalarMappable(Normalize(0.0, hi if hi > 0 else 1.0), heat_cmap()), cax=cax
        )
        cax.tick_params(labelsize=6)
    save_figure(fig, path, dpi=dpi)
