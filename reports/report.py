"""`xpoint report`: explain every shape of a split or folder, as a browsable offline report.

    summary = build_report("model.pt", "val.h5", "report/", limit=50, workers=2)
    summary.index        # report/index.html

Layout of the output folder:

    index.html                 provenance, metrics per affordance, prototype gallery, shape list
    report.json                the same as data (summary, metrics, shapes)
    assets/style.css, assets/viewer.js     shared by every page, written once
    prototypes/prototype-<j>.png           the gallery's pictures (unless --no-png)
    shapes/<id>.html           one page per shape (prediction vs ground truth, heatmaps,
                               training examples, familiarity, the explanation JSON)
    shapes/<id>/explanation.json, prediction.png, affordance-<i>-<name>.png
    shapes/<id>/done.json      written last: the shape is complete

**Resumable.** A shape whose `done.json` records the same model (SHA-256), data source, `top_k`
and (when PNGs are wanted) PNGs is skipped, without running the model again; `overwrite=True`
renders every shape again. `index.html` is rewritten at the end of every run, from the
`done.json` of the shapes of this run.

**Parallel.** The model runs in the main process, one shape after the other; rendering (PNG and
HTML, the slow part) goes to `workers` processes (`ProcessPoolExecutor`, spawned, not forked:
the parent holds torch threads) with at most `2 * workers` shapes in flight.

**Metrics** (labelled data): each shape's per-sample benchmark metrics are stored in its
`done.json` and combined for the index as `xpoint.metrics.affordancenet_metrics` would
(`xpoint.reports.report_metrics`). They describe the shapes of the report (`limit` included).
"""

from __future__ import annotations

import concurrent.futures as cf
import gc
import json
import logging
import math
import multiprocessing
import os
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from xpoint.reports.gallery import gallery_cards, prototype_gallery, render_gallery
from xpoint.reports.report_metrics import aggregate_metrics, shape_metrics

from xpoint.affordances import AFFORDANCES, CLASS_NAMES
from xpoint.errors import DataError, UsageError, XPointError

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.explain.types import Explanation

log = logging.getLogger("xpoint")

REPORT_FORMAT = "xpoint.report"
SHAPE_MARKER = "done.json"
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


# ---------------------------------------------------------------------------- shapes


@dataclass(frozen=True)
class ShapeSource:
    """One shape to report on: where it comes from, and its id in the report.

    key: the file-safe id (page `shapes/<key>.html`), unique within the report.
    label: what the pages call it ("Mug 1a2b" or the file name).
    path: the file; index: the shape inside an `.h5` file (None otherwise).
    """

    key: str
    label: str
    path: Path
    index: int | None = None

    def describe(self) -> str:
        """`path` or `path#index`: recorded in done.json to detect a changed source."""
        return f"{self.path}#{self.index}" if self.index is not None else str(self.path)


def safe_id(text: str, max_len: int = 80) -> str:
    """A file-name-safe id from any text: [A-Za-z0-9._-] only, never empty or hidden."""
    out = _SAFE.sub("-", str(text)).strip("-.")[:max_len].strip("-.")
    return out or "shape"


def _unique(key: str, used: set[str]) -> str:
    cand, n = key, 2
    while cand.lower() in used:  # case-insensitive: some file systems are
        cand, n = f"{key}-{n}", n + 1
    used.add(cand.lower())
    return cand


def _h5_sources(path: Path, used: set[str], prefix: str = "") -> list[ShapeSource]:
    from xpoint.data.h5 import open_checked

    with open_checked(path) as f:
        count = int(f["coords"].shape[0])
        ids = [str(x) for x in f["shape_id"].asstr()[:]]
        cats = [str(x) for x in f["category"].asstr()[:]]
    return [
        ShapeSource(
            _unique(safe_id(f"{prefix}{i:05d}-{cats[i]}-{ids[i]}"), used),
            f"{cats[i]} {ids[i]}",
            path,
            i,
        )
        for i in range(count)
    ]


def list_shapes(data: str | os.PathLike[str], limit: int | None = None) -> list[ShapeSource]:
    """The shapes of an `.h5` split, or of every supported file in a folder (sorted by name;
    `.h5` files in it contribute all their shapes).

    Raises:
        DataError: a missing path, a folder without shape files, an unreadable `.h5`.
    """
    from xpoint.data.shapes import SUPPORTED_EXTENSIONS

    path = Path(data)
    if not path.exists():
        raise DataError(f"{path}: no such file or folder")
    used: set[str] = set()
    if path.is_file():
        if path.suffix.lower() not in (".h5", ".hdf5"):
            raise DataError(f"{path}: --data must be an .h5 split or a folder of shape files")
        shapes = _h5_sources(path, used)
    else:
        files = sorted(
            p
            for p in path.iterdir()
            if p.is_file()
            and not p.name.startswith(".")
            and p.suffix.lower() in SUPPORTED_EXTENSIONS
        )
        if not files:
            raise DataError(f"{path}: holds no shape files ({' '.join(SUPPORTED_EXTENSIONS)})")
        stems = [p.stem.lower() for p in files]
        shapes = []
        for p in files:
            if p.suffix.lower() in (".h5", ".hdf5"):
                shapes += _h5_sources(p, used, prefix=f"{safe_id(p.stem)}-")
            else:
                base = p.stem if stems.count(p.stem.lower()) == 1 else p.name
                shapes.append(ShapeSource(_unique(safe_id(base), used), p.name, p))
    if limit is not None:
        if limit < 1:
            raise UsageError(f"--limit must be >= 1, got {limit}")
        shapes = shapes[:limit]
    return shapes


def load_source(src: ShapeSource) -> Any:
    """The `LoadedShape` of a source (labels, category and shape id for `.h5` shapes)."""
    from xpoint.data.shapes import load_shape

    return load_shape(src.path, index=src.index)


# ---------------------------------------------------------------------------- one shape


@dataclass
class ShapeJob:
    """Everything a worker needs to render one shape (picklable)."""

    source: ShapeSource
    out: Path
    expl: Explanation
    png: bool
    top_k: int
    model_sha256: str
    metrics: dict[str, Any] | None
    explain_s: float


def _shape_row(job: ShapeJob) -> dict[str, Any]:
    """The shape's line in the index."""
    from xpoint.reports.figures import label_classes

    expl = job.expl
    data = expl.data
    pred = np.asarray(expl.predicted)
    row: dict[str, Any] = {
        "key": job.source.key,
        "label": job.source.label,
        "href": f"shapes/{job.source.key}.html",
        "category": data.get("input", {}).get("category"),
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


def _truth_rows(expl: Explanation, metrics: Mapping[str, Any] | None) -> list[dict[str, Any]]:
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
                "color": _color(c),
                "truth": int(t.sum()),
                "predicted": int(p.sum()),
                "iou": int((t & p).sum()) / union if union else None,
                "AP": metrics["AP"][c] if metrics else None,
                "AUC": metrics["AUC"][c] if metrics else None,
                "aIoU": metrics["aIoU"][c] if metrics else None,
            }
        )
    return rows


def _color(c: int) -> str:
    from xpoint.reports.figures import AFFORDANCE_COLORS

    return AFFORDANCE_COLORS[c]


def render_shape(job: ShapeJob) -> dict[str, Any]:
    """Write one shape's page, JSON and PNGs, then its done.json; return its index row.

    Runs in a worker process (or in-process with one worker).
    """
    from xpoint.reports.explanation_page import explanation_context, json_text, render_page
    from xpoint.reports.figures import render_affordance_png, render_prediction_png

    from xpoint.io import write_json, write_text

    t0 = time.perf_counter()
    src, expl = job.source, job.expl
    folder = job.out / "shapes" / src.key
    folder.mkdir(parents=True, exist_ok=True)
    (folder / SHAPE_MARKER).unlink(missing_ok=True)  # incomplete until written again
    write_text(folder / "explanation.json", json_text(expl.data) + "\n")
    affordances = list(expl.data.get("affordances") or [])
    pngs: dict[int, str] = {}
    prediction_png = None
    if job.png:
        render_prediction_png(expl, folder / "prediction.png")
        prediction_png = f"{src.key}/prediction.png"
        for i, aff in enumerate(affordances):
            name = f"affordance-{i + 1}-{safe_id(str(aff.get('name', '')))}.png"
            render_affordance_png(expl, aff, folder / name)
            pngs[i] = f"{src.key}/{name}"
    keep = {Path(p).name for p in pngs.values()} | ({"prediction.png"} if job.png else set())
    for old in folder.glob("*.png"):  # left over from an earlier render of this shape
        if old.name not in keep:
            old.unlink()
    ex = explanation_context(expl, prefix="v", affordance_png=pngs.get)
    html = render_page(
        "report_shape.html.j2",
        assets_href="../assets",
        title=f"{src.label}: xpoint report",
        ex=ex,
        source=src,
        prediction_png=prediction_png,
        truth_rows=_truth_rows(expl, job.metrics),
        json_href=f"{src.key}/explanation.json",
    )
    write_text(job.out / "shapes" / f"{src.key}.html", html)
    row = _shape_row(job)
    row["render_s"] = time.perf_counter() - t0
    row["explain_s"] = job.explain_s
    write_json(
        folder / SHAPE_MARKER,
        {
            "format": f"{REPORT_FORMAT}.shape",
            "key": src.key,
            "source": src.describe(),
            "model_sha256": job.model_sha256,
            "top_k": job.top_k,
            "png": job.png,
            "row": row,
            "metrics": job.metrics,
        },
    )
    return row


def read_marker(out: Path, src: ShapeSource) -> dict[str, Any] | None:
    """A shape's done.json, or None when missing or unreadable."""
    path = out / "shapes" / src.key / SHAPE_MARKER
    try:
        marker = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def _is_done(
    marker: Mapping[str, Any] | None,
    src: ShapeSource,
    model_sha: str,
    top_k: int,
    png: bool,
    out: Path,
) -> bool:
    return (
        bool(marker)
        and marker.get("model_sha256") == model_sha
        and marker.get("source") == src.describe()
        and marker.get("top_k") == top_k
        and (bool(marker.get("png")) or not png)
        and (out / "shapes" / f"{src.key}.html").is_file()
    )


# ---------------------------------------------------------------------------- the report


@dataclass
class ReportSummary:
    """What a report run did."""

    out: Path
    index: Path
    total: int
    rendered: int
    skipped: int
    failed: list[dict[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    explain_seconds: float = 0.0
    metrics: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-friendly dict (the command prints it)."""
        return {
            "out": str(self.out),
            "index": str(self.index),
            "shapes": self.total,
            "rendered": self.rendered,
            "skipped": self.skipped,
            "failed": self.failed,
            "seconds": round(self.seconds, 3),
            "explain_seconds": round(self.explain_seconds, 3),
            "mIoU": None if not self.metrics else _finite_or_none(self.metrics["mIoU"]),
            "mAP": None if not self.metrics else _finite_or_none(self.metrics["mAP"]),
        }


def _finite_or_none(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _check_out(out: Path) -> None:
    """Refuse a non-empty folder that is not an xpoint report (never write over other files)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: --out exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "report.json").is_file():
        raise UsageError(
            f"{out}: --out is a non-empty folder that is not an xpoint report; "
            f"choose a new or empty folder"
        )


def _write_assets(out: Path) -> None:
    from xpoint.reports.viewer import page_css, viewer_js

    from xpoint.io import write_text

    for name, text in (("style.css", page_css()), ("viewer.js", viewer_js())):
        path = out / "assets" / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            write_text(path, text)


def _executor(workers: int) -> cf.Executor | None:
    if workers <= 1:
        return None
    return cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn")
    )


def build_report(
    model_path: str | os.PathLike[str],
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    limit: int | None = None,
    workers: int = 1,
    overwrite: bool = False,
    png: bool = True,
    top_k: int = 3,
    device: Any = "cpu",
    seed: int = 0,
    explain: Callable[..., Explanation] | None = None,
    command: str | None = None,
) -> ReportSummary:
    """Explain every shape of `data` with the model and write the report into `out`.

    Args:
        model_path: an xpoint checkpoint (`.pt`).
        data: an `.h5` split (labelled: metrics and ground truth) or a folder of shape files.
        out: the report folder (created; an existing one must be an xpoint report).
        limit: only the first `limit` shapes.
        workers: rendering processes (1: render in this process).
        overwrite: render shapes already done again.
        png: write PNG figures (the pages then show them beside the interactive viewers).
        top_k: prototypes reported per affordance.
        device: where the model runs.
        seed: seeds resampling of shapes with fewer points than the model.
        explain: the explanation function (default `xpoint.explain.explanation.explain_shape`).
        command: the command line, for the provenance.

    Returns:
        A `ReportSummary` (shapes rendered, skipped, failed; timings; the metrics).
    """
    from xpoint.checkpoint import load_model
    from xpoint.io import write_json
    from xpoint.progress import progress
    from xpoint.runtime import file_sha256, provenance, resolve_device

    t_start = time.perf_counter()
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if top_k < 1:
        raise UsageError(f"--top-k must be >= 1, got {top_k}")
    out = Path(out)
    model_path = Path(model_path)
    _check_out(out)
    shapes = list_shapes(data, limit)
    device = resolve_device(str(device)) if isinstance(device, str) else device
    model, ckpt = load_model(model_path, device=device)
    model_sha = file_sha256(model_path)
    # torch leaves a large heap of long-lived objects; without freezing them, each of
    # matplotlib's many small allocations can trigger a full collection that walks it all
    # (measured: a third of the PNG time). Undone before returning (see the end).
    frozen_before = gc.get_freeze_count()
    gc.freeze()
    if explain is None:
        from xpoint.explain.explanation import explain_shape as explain
    out.mkdir(parents=True, exist_ok=True)
    _write_assets(out)

    rows: dict[str, dict[str, Any]] = {}
    metrics_rows: dict[str, dict[str, Any] | None] = {}
    failed: list[dict[str, str]] = []
    rendered = skipped = 0
    explain_s = 0.0
    pool = _executor(workers)
    pending: dict[cf.Future[dict[str, Any]], ShapeJob] = {}

    def collect(block: bool) -> None:
        nonlocal rendered
        if not pending:
            return
        done, _ = cf.wait(
            list(pending), return_when=cf.FIRST_COMPLETED if block else cf.ALL_COMPLETED
        )
        for fut in done:
            job = pending.pop(fut)
            rows[job.source.key] = fut.result()
            metrics_rows[job.source.key] = job.metrics
            rendered += 1

    try:
        for src in progress(shapes, desc="report", total=len(shapes), unit="shape"):
            marker = None if overwrite else read_marker(out, src)
            if _is_done(marker, src, model_sha, top_k, png, out):
                rows[src.key] = marker["row"]
                metrics_rows[src.key] = marker.get("metrics")
                skipped += 1
                continue
            try:
                t0 = time.perf_counter()
                loaded = load_source(src)
                expl = explain(
                    model, ckpt, loaded, index=src.index, top_k=top_k, device=device, seed=seed
                )
                dt = time.perf_counter() - t0
            except XPointError as exc:
                log.warning("report: %s: %s", src.label, exc)
                failed.append({"shape": src.label, "error": str(exc)})
                continue
            explain_s += dt
            job = ShapeJob(src, out, expl, png, top_k, model_sha, shape_metrics(expl), dt)
            if pool is None:
                rows[src.key] = render_shape(job)
                metrics_rows[src.key] = job.metrics
                rendered += 1
            else:
                pending[pool.submit(render_shape, job)] = job
                while len(pending) >= 2 * workers:
                    collect(block=True)
        collect(block=False)
        gallery = prototype_gallery(model, ckpt)
        render_gallery(out, gallery, png, model_sha, pool)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    ordered = [rows[s.key] for s in shapes if s.key in rows]
    metrics = aggregate_metrics([metrics_rows[s.key] for s in shapes if metrics_rows.get(s.key)])
    info = {
        "format": REPORT_FORMAT,
        "version": 1,
        "model": {
            "path": str(model_path),
            "sha256": model_sha,
            "task": getattr(model, "task", None),
            "num_prototypes": int(model.prototypes.num_prototypes)
            if model.prototypes is not None
            else 0,
            "projected": ckpt.get("projection") is not None,
            "config": ckpt.get("config"),
            "versions": ckpt.get("versions"),
            "created": ckpt.get("created"),
            "metrics": _headline(ckpt.get("metrics")),
        },
        "data": {
            "path": str(data),
            "shapes": len(shapes),
            "limit": limit,
            "labelled": metrics is not None,
            "provenance": _data_provenance(data),
        },
        "settings": {
            "top_k": top_k,
            "png": png,
            "workers": workers,
            "device": str(device),
            "seed": seed,
        },
        "provenance": provenance(command=command or "report"),
        "run": {
            "rendered": rendered,
            "skipped": skipped,
            "failed": failed,
            "seconds": time.perf_counter() - t_start,
            "explain_seconds": explain_s,
        },
        "metrics": metrics,
        "shapes": ordered,
    }
    from xpoint.reports.viewer import nan_to_none

    write_json(out / "report.json", nan_to_none(info))
    index = out / "index.html"
    _write_index(index, info, gallery, png)
    summary = ReportSummary(
        out=out,
        index=index,
        total=len(shapes),
        rendered=rendered,
        skipped=skipped,
        failed=failed,
        seconds=time.perf_counter() - t_start,
        explain_seconds=explain_s,
        metrics=metrics,
    )
    if not frozen_before:
        gc.unfreeze()  # the caller's collector state as it was
    return summary


def _data_provenance(data: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The provenance an .h5 split records (how it was made), or None for a folder."""
    path = Path(data)
    if not path.is_file():
        return None
    from xpoint.data.h5 import open_checked, read_provenance

    with open_checked(path) as f:
        return read_provenance(f) or None


def _headline(metrics: Any) -> dict[str, Any] | None:
    if not isinstance(metrics, Mapping):
        return None
    keep = {k: metrics[k] for k in ("mIoU", "mAP", "mAUC", "MSE_mean", "epoch") if k in metrics}
    val = metrics.get("val")
    if isinstance(val, Mapping):
        inner = val.get("metrics", val)
        keep["val"] = {k: inner[k] for k in ("mIoU", "mAP", "mAUC", "MSE_mean") if k in inner}
    return keep or None


def _write_index(
    path: Path, info: dict[str, Any], gallery: list[dict[str, Any]], png: bool
) -> None:
    from xpoint.reports.explanation_page import render_page

    from xpoint.io import write_text

    metrics = info["metrics"]
    metric_rows = []
    if metrics:
        for c, name in enumerate(AFFORDANCES):
            m = metrics["per_class"][name]
            metric_rows.append(
                {"name": name, "label": name.replace("_", " "), "color": _color(c), **m}
            )
    html = render_page(
        "report_index.html.j2",
        assets_href="assets",
        title=f"xpoint report: {Path(info['model']['path']).name}",
        info=info,
        metrics=metrics,
        metric_rows=metric_rows,
        gallery=list(gallery_cards(gallery, png)),
        config_text=json.dumps(info["model"]["config"], indent=2, default=str),
        data_provenance_text=json.dumps(info["data"]["provenance"], indent=2, default=str)
        if info["data"]["provenance"]
        else None,
        shapes=info["shapes"],
        colors=dict(zip(CLASS_NAMES, map(_color, range(len(CLASS_NAMES))))),
    )
    write_text(path, html)
