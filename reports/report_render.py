"""One shape of a report on disk: its page, JSON, PNGs and thumbnail, then its `done.json`.

`render_shape(job)` runs in a rendering process (or in the report's own process with
`workers=0`) and writes only through `ReportFolder` (inside the report, never through a link).
The shape's `done.json` is written first as *incomplete* and rewritten as complete last, so a
shape cut off half-way is rendered again by the next run. Files of an earlier render of the
shape that this render does not write again are deleted only when the report's manifest lists
them.

Layout under the report folder, per shape `<key>`:

    shapes/<key>.html                      the page
    shapes/<key>/explanation.json          the explanation (schema `xpoint.explanation`)
    shapes/<key>/prediction.png, affordance-<i>-<name>.png, thumbnail.png   (with PNGs)
    shapes/<key>/done.json                 settings, the index row, metrics, files written
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from xpoint.affordances import AFFORDANCES
from xpoint.explain.palette import AFFORDANCE_COLORS
from xpoint.reports.report_folder import ReportFolder
from xpoint.reports.report_shapes import ShapeSource, safe_id

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.explain.types import Explanation

REPORT_FORMAT = "xpoint.report"
SHAPE_MARKER = "done.json"
THUMBNAIL = "thumbnail.png"
THUMBNAIL_SIZE = 160
"""Thumbnail width and height in pixels."""


@dataclass
class ShapeJob:
    """Everything a rendering process needs for one shape (picklable).

    previous: the files under `shapes/<key>/` the manifest lists from earlier renders.
    """

    source: ShapeSource
    out: Path
    expl: Explanation
    png: bool
    top_k: int
    model_sha256: str
    explain_s: float
    previous: set[str] = field(default_factory=set)
    metrics: dict[str, Any] | None = None

    @property
    def base(self) -> str:
        """`shapes/<key>`: the shape's folder, relative to the report."""
        return f"shapes/{self.source.key}"


def category_guess(data: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The explanation's ranked guess of what the shape looks like, as [{"category", "share"}]
    (empty when the explanation has none)."""
    guess = data.get("looks_like")
    if isinstance(guess, Mapping):
        guess = guess.get("categories") or guess.get("ranking")
    out = []
    for g in guess if isinstance(guess, list) else []:
        if isinstance(g, Mapping) and g.get("category") is not None:
            share = g.get("share", g.get("fraction"))
            out.append({"category": str(g["category"]), "share": share})
    return out[:3]


def shape_row(job: ShapeJob, thumbnail: str | None) -> dict[str, Any]:
    """The shape's card on the index: label, thumbnail, affordances, familiarity, agreement."""
    from xpoint.reports.figures import label_classes

    expl = job.expl
    data: dict[str, Any] = expl.data or {}
    pred = np.asarray(expl.predicted)
    row: dict[str, Any] = {
        "key": job.source.key,
        "label": job.source.label,
        "href": f"shapes/{job.source.key}.html",
        "thumbnail": thumbnail,
        "category": data.get("input", {}).get("category"),
        "looks_like": category_guess(data),
        "up": (data.get("orientation") or {}).get("up"),
        "up_uncertain": bool((data.get("orientation") or {}).get("uncertain")),
        "points": int(pred.shape[0]),
        "unfamiliar_fraction": (data.get("familiarity") or {}).get("unfamiliar_fraction"),
        "affordances": [
            {"name": a["name"], "fraction": a.get("fraction"), "score": a.get("score")}
            for a in data.get("affordances") or []
        ],
        "agreement": None,
        "mean_aiou": None,
    }
    if expl.labels is not None and pred.size:
        row["agreement"] = float((label_classes(expl.labels) == pred).mean())
    if job.metrics:
        vals = [v for v in job.metrics["aIoU"] if v is not None]
        row["mean_aiou"] = float(np.mean(vals)) if vals else None
    return row


def truth_rows(expl: Explanation, metrics: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """Prediction vs ground truth per affordance present in either (labelled shapes)."""
    from xpoint.reports.figures import label_classes

    if expl.labels is None:
        return []
    pred = np.asarray(expl.predicted)
    truth = label_classes(expl.labels)
    rows = []
    for c, name in enumerate(AFFORDANCES):
        t, p = truth == c, pred == c
        if not t.any() and not p.any():
            continue
        union = int((t | p).sum())
        rows.append(
            {
                "name": name,
                "color": AFFORDANCE_COLORS[c],
                "truth": int(t.sum()),
                "predicted": int(p.sum()),
                "iou": int((t & p).sum()) / union if union else None,
                "AP": metrics["AP"][c] if metrics else None,
                "AUC": metrics["AUC"][c] if metrics else None,
                "aIoU": metrics["aIoU"][c] if metrics else None,
            }
        )
    return rows


def _thumbnail(expl: Explanation, path: Path) -> None:
    """thumbnail.png: the shape coloured by predicted affordance (`figures.render_thumbnail`,
    NumPy only); unfamiliar points crossed as on the pages' figures."""
    from xpoint.reports.figures import affordance_rgb, render_thumbnail

    pts = np.asarray(expl.points, dtype=np.float64)
    keep = np.isfinite(pts).all(axis=1)
    data = render_thumbnail(
        pts[keep],
        colors=affordance_rgb(np.asarray(expl.predicted)[keep]),
        size=THUMBNAIL_SIZE,
        unfamiliar=~np.asarray(expl.familiar, dtype=bool)[keep],
    )
    Path(path).write_bytes(data)


def _write_pngs(job: ShapeJob, folder: ReportFolder) -> tuple[dict[int, str], list[str]]:
    """prediction.png, one PNG per affordance row and the thumbnail; (pngs by row, files)."""
    from xpoint.reports.figures import render_affordance_png, render_prediction_png

    key, base = job.source.key, job.base
    written = []
    with folder.writing(f"{base}/prediction.png") as tmp:
        render_prediction_png(job.expl, tmp)
    written.append(f"{base}/prediction.png")
    pngs: dict[int, str] = {}
    for i, aff in enumerate((job.expl.data or {}).get("affordances") or []):
        name = f"affordance-{i + 1}-{safe_id(str(aff.get('name', '')))}.png"
        with folder.writing(f"{base}/{name}") as tmp:
            render_affordance_png(job.expl, aff, tmp)
        written.append(f"{base}/{name}")
        pngs[i] = f"{key}/{name}"
    with folder.writing(f"{base}/{THUMBNAIL}") as tmp:
        _thumbnail(job.expl, tmp)
    written.append(f"{base}/{THUMBNAIL}")
    return pngs, written


def _write_page(job: ShapeJob, folder: ReportFolder, pngs: dict[int, str], text: str) -> str:
    """The shape's page; `text`: its explanation.json as written (the page shows it too)."""
    from xpoint.reports.explanation_page import explanation_context, render_page

    src = job.source
    html = render_page(
        "report_shape.html.j2",
        assets_href="../assets",
        title=f"{src.label}: xpoint report",
        ex=explanation_context(job.expl, prefix="v", affordance_png=pngs.get, text=text),
        source=src,
        prediction_png=f"{src.key}/prediction.png" if job.png else None,
        truth_rows=truth_rows(job.expl, job.metrics),
        json_href=f"{src.key}/explanation.json",
    )
    folder.write_text(f"shapes/{src.key}.html", html)
    return f"shapes/{src.key}.html"


def _marker(job: ShapeJob, complete: bool, **extra: Any) -> dict[str, Any]:
    return {
        "format": f"{REPORT_FORMAT}.shape",
        "complete": complete,
        "key": job.source.key,
        "source": job.source.describe(),
        "model_sha256": job.model_sha256,
        "top_k": job.top_k,
        "png": job.png,
        **extra,
    }


def render_shape(job: ShapeJob) -> dict[str, Any]:
    """Score the shape (labelled: `report_metrics.shape_metrics`), write its files (see the
    module docstring); return {"row": its index row, "metrics": its metrics or None}."""
    from xpoint.reports.explanation_page import json_text
    from xpoint.reports.report_metrics import shape_metrics

    t0 = time.perf_counter()
    job.metrics = shape_metrics(job.expl)
    folder = ReportFolder(job.out)
    base = job.base
    folder.write_json(f"{base}/{SHAPE_MARKER}", _marker(job, complete=False))
    text = json_text(job.expl.data or {})
    folder.write_text(f"{base}/explanation.json", text + "\n")
    written = [f"{base}/{SHAPE_MARKER}", f"{base}/explanation.json"]
    pngs: dict[int, str] = {}
    if job.png:
        pngs, files = _write_pngs(job, folder)
        written += files
    written.append(_write_page(job, folder, pngs, text))
    listed = set(job.previous)
    for stale in sorted(listed - set(written)):  # an earlier render's files, ours by the manifest
        if stale.startswith(f"{base}/"):
            folder.remove(stale, manifest=listed)
    row = shape_row(job, f"{base}/{THUMBNAIL}" if job.png else None)
    row["render_s"] = time.perf_counter() - t0
    row["explain_s"] = job.explain_s
    marker = _marker(job, complete=True, row=row, metrics=job.metrics, files=sorted(written))
    folder.write_json(f"{base}/{SHAPE_MARKER}", marker)
    return {"row": row, "metrics": job.metrics}


_SHAPE_PAGES = (
    "_base.html.j2",
    "_explanation.html.j2",
    "explanation.html.j2",
    "report_shape.html.j2",
)
"""The templates of a shape's pages (`xpoint explain` and the report's shape pages) and the
partials they include."""


def warm_up(png: bool) -> None:
    """Import what rendering needs (run once per rendering process while the model loads), then
    freeze the imported objects out of the garbage collector's generations: matplotlib's many
    small allocations otherwise trigger collections that walk them all. This is the rendering
    process's own state (the caller's process is never frozen)."""
    import gc

    from xpoint.reports import explanation_page

    env = explanation_page.environment()
    for name in _SHAPE_PAGES:  # compiled now, not at the first shape (0.1 s)
        env.get_template(name)
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401

        from xpoint.reports.figures import warm_up_drawing

        warm_up_drawing()
    gc.freeze()


def read_marker(folder: ReportFolder, src: ShapeSource) -> dict[str, Any] | None:
    """A shape's done.json, or None when missing, unreadable or reached through a link."""
    import json

    text = folder.read_text(f"shapes/{src.key}/{SHAPE_MARKER}")
    if text is None:
        return None
    try:
        marker = json.loads(text)
    except ValueError:
        return None
    return marker if isinstance(marker, dict) else None


def is_done(
    marker: Mapping[str, Any] | None,
    src: ShapeSource,
    folder: ReportFolder,
    *,
    model_sha: str,
    top_k: int,
    png: bool,
) -> bool:
    """Whether the shape's files are complete for these settings (PNGs count as a superset)."""
    return (
        marker is not None
        and bool(marker)
        and marker.get("complete", True) is True
        and isinstance(marker.get("row"), dict)
        and marker.get("model_sha256") == model_sha
        and marker.get("source") == src.describe()
        and marker.get("top_k") == top_k
        and (bool(marker.get("png")) or not png)
        and folder.exists(f"shapes/{src.key}.html")
    )
