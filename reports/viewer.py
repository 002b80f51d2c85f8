"""The offline 3D point viewer: HTML snippets fed by base64 float32 data, and its JS/CSS assets.

One viewer is one shape: a single coordinate array shared by several per-point maps ("layers"),
switched with a select. The JavaScript (`reports/static/viewer.js`, Canvas2D, no dependencies)
draws every `<figure class="xp-viewer">` of the page and sets `data-drawn-points="N"` on its
canvas once N points are drawn.

    html = viewer_block("input", points, {
        "predicted affordance": (expl.predicted, "affordance"),
        "prototype 3": (heat, "heatmap"),
        "unfamiliar": (~familiar, "mask"),
    }, title="my mug")

Layer kinds: "affordance" (class indices into CLASS_NAMES, categorical colours), "heatmap"
(scalars, sequential colours over [vmin, vmax]) and "mask" (booleans: highlighted vs grey).
A layer may also be given as a `Layer` to add a mark (a patch outlined with rings, or unfamiliar
points crossed) or mask labels.
"""

from __future__ import annotations

import base64
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
from markupsafe import Markup, escape

from xpoint.affordances import CLASS_NAMES
from xpoint.metrics import to_json
from xpoint.reports.figures import AFFORDANCE_COLORS, DEFAULT_VIEW, HEAT_STOPS

KINDS = ("affordance", "heatmap", "mask")

MAX_VIEWER_POINTS = 60_000
"""Viewers of larger clouds show a seeded subsample of this many points (the title says so)."""

_ID = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")


@dataclass(frozen=True)
class Layer:
    """One per-point map of a viewer.

    values: (N,) class indices, scalars or booleans, by `kind`.
    mark: optional (N,) bool, points drawn on top with `mark_style` ("ring" or "cross").
    labels: for masks, the names of (off, on).
    """

    values: np.ndarray
    kind: str = "heatmap"
    mark: np.ndarray | None = None
    mark_style: str = "ring"
    labels: tuple[str, str] | None = None
    vmin: float | None = None
    vmax: float | None = None


def encode_f32(array: np.ndarray) -> str:
    """Base64 of the little-endian float32 bytes of `array` (flattened, C order)."""
    return base64.b64encode(np.ascontiguousarray(array, dtype="<f4").tobytes()).decode("ascii")


def decode_f32(text: str) -> np.ndarray:
    """Inverse of `encode_f32`: a flat float32 array."""
    return np.frombuffer(base64.b64decode(text), dtype="<f4").copy()


def json_for_script(obj: Any) -> str:
    """JSON that is safe inside `<script type="application/json">`: `<`, `>`, `&` and the
    JavaScript line separators are written as \\u escapes (so `</script>` cannot close the
    block), and NaN/inf become null (valid JSON)."""
    text = json.dumps(nan_to_none(obj), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    for ch, rep in (
        ("<", "\\u003c"),
        (">", "\\u003e"),
        ("&", "\\u0026"),
        ("\u2028", "\\u2028"),
        ("\u2029", "\\u2029"),
    ):
        text = text.replace(ch, rep)
    return text


def nan_to_none(obj: Any) -> Any:
    """A copy of a JSON-like structure with non-finite floats (and numpy scalars) made valid
    (`xpoint.metrics.to_json`)."""
    return to_json(obj)


def _layer(
    name: str,
    spec: Layer | tuple[Any, str],
    n: int,
    keep: np.ndarray | None,
) -> dict[str, Any]:
    layer = spec if isinstance(spec, Layer) else Layer(np.asarray(spec[0]), spec[1])
    if layer.kind not in KINDS:
        raise ValueError(f"layer {name!r}: kind must be one of {KINDS}, got {layer.kind!r}")
    values = np.asarray(layer.values, dtype=np.float64).reshape(-1)
    if values.shape[0] != n:
        raise ValueError(f"layer {name!r}: {values.shape[0]} values for {n} points")
    if keep is not None:
        values = values[keep]
    out: dict[str, Any] = {"name": str(name), "kind": layer.kind}
    if layer.kind == "heatmap":
        finite = values[np.isfinite(values)]
        lo = (
            float(layer.vmin)
            if layer.vmin is not None
            else min(0.0, float(finite.min()) if finite.size else 0.0)
        )
        hi = (
            float(layer.vmax)
            if layer.vmax is not None
            else (float(finite.max()) if finite.size else 1.0)
        )
        out["vmin"], out["vmax"] = lo, (hi if hi > lo else lo + 1.0)
        values = np.nan_to_num(values, nan=lo, posinf=hi, neginf=lo)
    elif layer.kind == "mask":
        values = (values > 0.5).astype(np.float64)
        out["labels"] = list(layer.labels or ("off", "on"))
    out["values"] = encode_f32(values)
    if layer.mark is not None:
        mark = np.asarray(layer.mark).reshape(-1)
        if mark.dtype != bool:  # indices
            idx, mark = mark.astype(np.int64), np.zeros(n, dtype=bool)
            mark[idx] = True
        if mark.shape[0] != n:
            raise ValueError(f"layer {name!r}: mark of {mark.shape[0]} for {n} points")
        if keep is not None:
            mark = mark[keep]
        out["mark"] = encode_f32(mark.astype(np.float64))
        out["markStyle"] = layer.mark_style
    return out


def viewer_block(
    viewer_id: str,
    points: np.ndarray,
    layers: Mapping[str, Layer | tuple[Any, str]],
    title: str = "",
    max_points: int = MAX_VIEWER_POINTS,
    css_class: str = "",
    coords_from: str | None = None,
) -> Markup:
    """The HTML of one interactive viewer (a `<figure class="xp-viewer">`).

    Args:
        viewer_id: the element id, unique in the page ([A-Za-z][A-Za-z0-9_-]*).
        points: (N, 3) coordinates, embedded once as base64 float32.
        layers: name -> (values (N,), kind) or a `Layer`; the first one is shown first.
        title: shown above the canvas (escaped).
        max_points: larger clouds are subsampled (seeded) to this many points.
        css_class: extra classes for the figure (e.g. "xp-small").
        coords_from: the id of an earlier viewer of the same `points` (same `max_points`) in the
            page: this one then embeds only its layers and reuses those coordinates.

    Returns:
        Markup, safe to insert into an autoescaped Jinja2 template.
    """
    if not _ID.match(viewer_id):
        raise ValueError(f"viewer id {viewer_id!r} must match {_ID.pattern}")
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"viewer {viewer_id}: points must be (N, 3), got {pts.shape}")
    if not layers:
        raise ValueError(f"viewer {viewer_id}: needs at least one layer")
    n = pts.shape[0]
    keep = None
    if n > max_points:
        keep = np.sort(np.random.default_rng(0).choice(n, size=max_points, replace=False))
        title = f"{title} (showing {max_points} of {n} points)"
    shown = pts if keep is None else pts[keep]
    payload: dict[str, Any] = {"n": int(shown.shape[0]), "source_points": n}
    if coords_from is None:
        payload["coords"] = encode_f32(shown)
    elif not _ID.match(coords_from):
        raise ValueError(f"viewer {viewer_id}: coords_from {coords_from!r} is not a viewer id")
    else:
        payload["coordsFrom"] = coords_from
    payload["layers"] = [_layer(name, spec, n, keep) for name, spec in layers.items()]
    classes = "xp-viewer" + (f" {escape(css_class)}" if css_class else "")
    html = (
        f'<figure class="{classes}" id="{viewer_id}" data-points="{shown.shape[0]}">'
        f'<figcaption class="xp-head"><span class="xp-title">{escape(title)}</span>'
        f'<select class="xp-layer" aria-label="map"></select>'
        f'<input class="xp-size" type="range" min="0.5" max="6" step="0.25" value="2" '
        f'aria-label="point size" title="point size"></figcaption>'
        f'<div class="xp-stage"><canvas class="xp-canvas" width="320" height="320" '
        f'aria-label="{escape(title)}: drag to rotate, wheel to zoom, double-click to reset">'
        f'</canvas><div class="xp-tip" hidden></div></div>'
        f'<div class="xp-legend"></div>'
        f'<script type="application/json" class="xp-data">{json_for_script(payload)}</script>'
        f"</figure>"
    )
    return Markup(html)


def viewer_config() -> dict[str, Any]:
    """The page-wide viewer settings: palette and class names, heat stops, initial view."""
    return {
        "classes": list(CLASS_NAMES),
        "palette": list(AFFORDANCE_COLORS),
        "heat": list(HEAT_STOPS),
        "view": list(DEFAULT_VIEW),
        "background": "#ffffff",
        "mask": [HEAT_STOPS[0], "#d7301f"],
    }


def viewer_config_block() -> Markup:
    """`<script type="application/json" id="xp-viewer-config">`: once per page."""
    return Markup(
        '<script type="application/json" id="xp-viewer-config">'
        f"{json_for_script(viewer_config())}</script>"
    )


@cache
def asset_text(name: str) -> str:
    """The text of a static asset shipped in `reports/static` ("viewer.js", "style.css")."""
    return (resources.files("xpoint.reports") / "static" / name).read_text(encoding="utf-8")


def viewer_js() -> str:
    """The viewer's JavaScript (inline it once per page, or write it to assets/viewer.js)."""
    return asset_text("viewer.js")


def page_css() -> str:
    """The stylesheet of the viewer and of every page."""
    return asset_text("style.css")
