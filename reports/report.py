"""`xpoint report`: explain every shape of a split or folder, as a browsable offline report.

    summary = build_report("model.pt", "val.h5", "report/", limit=50, workers=2)
    summary.index        # report/index.html

Layout of the output folder:

    xpoint-report.json         written first: the folder is a report (see `report_folder`)
    index.html                 the shapes (thumbnail, affordances, familiarity), what failed or
                               was skipped, metrics per affordance, provenance
    prototypes.html            the prototype gallery
    report.json                the same as data (summary, metrics, shapes, failed, skipped)
    manifest.txt               every file the report wrote (the only files it ever deletes)
    assets/style.css, assets/viewer.js     shared by every page
    prototypes/prototype-<j>.png           the gallery's pictures (unless --no-png)
    shapes/<id>.html, shapes/<id>/...      one page and folder per shape (`report_render`)

**Survives anything.** The folder is a report from its first write and locked while a run writes
into it; a run cut off at any point (kill -9, Ctrl-C, a full disk) is resumed by running the same
command again: a shape whose `done.json` is complete and records the same model (SHA-256), source,
`top_k` and (when wanted) PNGs is not explained again; `overwrite=True` renders every shape
again. A shape that fails for any reason, reading, explaining or rendering, is listed with the
reason, and the report goes on. Nothing is written through a symbolic link or outside `out`.

**Parallel.** The model runs in this process with one torch thread, a batch of shapes at a time
(`report_explain`), while a thread reads and prepares the next batch; pages and PNGs are
rendered by `workers` spawned processes with at most `2 * workers` shapes in flight, so the
model and the rendering overlap. `workers=0` renders in this process. Under `torchrun
--nproc_per_node=N -m xpoint report ...` each rank explains and renders a shard of the shapes
and rank 0 writes the index (`report_ranks`).

**Metrics** (labelled data): each shape's per-sample benchmark metrics are stored in its
`done.json` and combined for the index as `xpoint.metrics.affordancenet_metrics` would
(`xpoint.reports.report_metrics`). They describe the shapes of the report (`limit` included).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from xpoint.errors import UsageError, XPointError
from xpoint.reports import report_ranks as ranks
from xpoint.reports.gallery import prototype_gallery, render_gallery
from xpoint.reports.report_explain import BATCH_SIZE, ReportExplainer, torch_threads
from xpoint.reports.report_folder import ReportFolder
from xpoint.reports.report_index import (
    REPORT_VERSION,
    data_record,
    finite_or_none,
    model_record,
    write_pages,
)
from xpoint.reports.report_metrics import aggregate_metrics
from xpoint.reports.report_pool import RenderPool
from xpoint.reports.report_prepare import ShapeFailure, is_no_space, read_one
from xpoint.reports.report_render import (
    REPORT_FORMAT,
    SHAPE_MARKER,
    ShapeJob,
    is_done,
    read_marker,
    render_shape,
    warm_up,
)
from xpoint.reports.report_shapes import (
    ShapeScan,
    ShapeSource,
    list_shapes,
    load_source,
    safe_id,
    scan_shapes,
)

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.explain.types import Explanation

__all__ = [
    "REPORT_FORMAT",
    "SHAPE_MARKER",
    "ReportSummary",
    "ShapeJob",
    "ShapeSource",
    "build_report",
    "list_shapes",
    "load_source",
    "render_shape",
    "safe_id",
    "scan_shapes",
]

log = logging.getLogger("xpoint")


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
    passed_over: list[dict[str, str]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """A JSON-friendly dict (the command prints it)."""
        return {
            "out": str(self.out),
            "index": str(self.index),
            "shapes": self.total,
            "rendered": self.rendered,
            "skipped": self.skipped,
            "failed": self.failed,
            "files_skipped": self.passed_over,
            "seconds": round(self.seconds, 3),
            "explain_seconds": round(self.explain_seconds, 3),
            "mIoU": None if not self.metrics else finite_or_none(self.metrics["mIoU"]),
            "mAP": None if not self.metrics else finite_or_none(self.metrics["mAP"]),
        }


# ---------------------------------------------------------------------------- inputs


@dataclass
class _Model:
    model: Any
    ckpt: dict[str, Any]
    path: str | None
    sha256: str


def _load(ckpt_or_path: Any, device: Any) -> _Model:
    """The model from a checkpoint path, an `xpoint.Checkpoint`-like object (`as_dict()`,
    `path`, `sha256`) or a checkpoint dict; the SHA-256 names the weights for resuming."""
    from xpoint.checkpoint import load_model
    from xpoint.runtime import file_sha256

    if isinstance(ckpt_or_path, (str, os.PathLike)):
        model, ckpt = load_model(ckpt_or_path, device=device)
        return _Model(model, ckpt, str(ckpt_or_path), file_sha256(ckpt_or_path))
    if hasattr(ckpt_or_path, "as_dict"):
        data = dict(ckpt_or_path.as_dict())
        path = getattr(ckpt_or_path, "path", None)
        sha = getattr(ckpt_or_path, "sha256", None)
    elif isinstance(ckpt_or_path, Mapping):
        data = dict(ckpt_or_path)
        path = data.get("path")
        sha = file_sha256(path) if path and Path(path).is_file() else None
    else:
        raise UsageError(
            f"model: expected a checkpoint path, an xpoint.Checkpoint or a checkpoint dict, "
            f"got {type(ckpt_or_path).__name__}"
        )
    model, ckpt = load_model(data, device=device)
    return _Model(model, ckpt, str(path) if path else None, sha or _weights_sha256(ckpt))


def _work_left(model: Any, out: Path, shapes: list[ShapeSource], **settings: Any) -> bool:
    """False when every shape of `out` is already done for this model file and settings (a
    resumed run then starts no rendering process); True when unsure (not a file, no folder)."""
    from xpoint.runtime import file_sha256

    if settings.pop("overwrite") or not isinstance(model, (str, os.PathLike)):
        return True
    if not Path(model).is_file() or not ReportFolder.is_report(out):
        return True
    folder, sha = ReportFolder(out), file_sha256(model)
    return not all(
        is_done(read_marker(folder, s), s, folder, model_sha=sha, **settings) for s in shapes
    )


def _weights_sha256(ckpt: Mapping[str, Any]) -> str:
    """SHA-256 over the state dict (names, shapes, bytes) of a checkpoint only in memory."""
    import hashlib

    h = hashlib.sha256()
    for name, tensor in sorted((ckpt.get("state_dict") or {}).items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return "weights:" + h.hexdigest()


def _check_settings(workers: int, top_k: int, batch_size: int) -> None:
    if batch_size < 1:
        raise UsageError(f"batch_size must be >= 1, got {batch_size}")
    if workers < 0:
        raise UsageError(f"workers must be >= 0, got {workers}")
    if top_k < 1:
        raise UsageError(f"top_k must be >= 1, got {top_k}")


def _write_assets(folder: ReportFolder) -> None:
    from xpoint.reports.viewer import page_css, viewer_js

    for name, text in (("style.css", page_css()), ("viewer.js", viewer_js())):
        if folder.read_text(f"assets/{name}") != text:
            folder.write_text(f"assets/{name}", text)


def _full_disk(folder: ReportFolder, exc: BaseException) -> XPointError:
    return XPointError(
        f"{folder.root}: no space left on the device ({exc}); free some space and run the same "
        "command again: the report resumes where it stopped"
    )


@contextlib.contextmanager
def _disk_full_is_one_line(folder: ReportFolder) -> Iterator[None]:
    """A full disk while writing the report's own pages: one line, not an OSError."""
    try:
        yield
    except OSError as exc:
        if is_no_space(exc):
            raise _full_disk(folder, exc) from exc
        raise


# ---------------------------------------------------------------------------- one run


class _Run:
    """The state of one report run: what is done, rendered, failed; the pool in flight."""

    def __init__(self, folder: ReportFolder, m: _Model, explainer: ReportExplainer, **opts: Any):
        self.folder, self.m, self.explainer = folder, m, explainer
        self.png: bool = opts["png"]
        self.top_k: int = opts["top_k"]
        self.overwrite: bool = opts["overwrite"]
        self.batch_size: int = opts["batch_size"]
        self.rows: dict[str, dict[str, Any]] = {}
        self.metrics: dict[str, dict[str, Any] | None] = {}
        self.failed: list[dict[str, str]] = []
        self.rendered = self.skipped = 0
        self.explain_s = 0.0
        self.manifest = folder.manifest()
        self.pending: dict[cf.Future[dict[str, Any]], ShapeJob] = {}

    def steps(self, shapes: list[ShapeSource], pool: RenderPool) -> Iterator[str]:
        """Report every shape; yields each shape's key once its outcome is final."""
        todo = []
        for src in shapes:
            if self._resume(src):
                yield src.key
            else:
                todo.append(src)
        for src, expl, seconds in self._explained(todo):
            if isinstance(expl, BaseException):
                self._fail(src, "explaining", expl)
                yield src.key
                continue
            self.explain_s += seconds
            self._submit(pool, src, expl, seconds)
            while len(self.pending) >= pool.capacity + self.batch_size:
                yield from self._collect(cf.FIRST_COMPLETED)
        while self.pending:
            yield from self._collect(cf.ALL_COMPLETED)

    def _resume(self, src: ShapeSource) -> bool:
        if self.overwrite:
            return False
        marker = read_marker(self.folder, src)
        done = is_done(
            marker, src, self.folder, model_sha=self.m.sha256, top_k=self.top_k, png=self.png
        )
        if done and marker is not None:  # done implies a marker
            self.rows[src.key] = marker["row"]
            self.metrics[src.key] = marker.get("metrics")
            self.skipped += 1
        return done

    def _explained(self, todo: list[ShapeSource]) -> Iterator[tuple[ShapeSource, Any, float]]:
        """(source, Explanation or exception, seconds) per shape, a batch at a time; the next
        batch is read and prepared (`report_prepare.read_one`) in a thread meanwhile, while this
        one runs through the model. The thread keeps the `.h5` files it reads open (and checked
        once) until the run ends."""
        from xpoint.data.shapes import OpenSplits

        batches = [todo[i : i + self.batch_size] for i in range(0, len(todo), self.batch_size)]
        recipe = self.explainer.preparation()
        splits = OpenSplits()  # used by the read-ahead thread alone; closed after it ends

        def read(batch: list[ShapeSource]) -> list[tuple[ShapeSource, Any]]:
            return [(src, read_one(src, recipe, splits)) for src in batch]

        with splits, cf.ThreadPoolExecutor(1, thread_name_prefix="xpoint-read") as ahead:
            coming = [ahead.submit(read, b) for b in batches[:1]]
            for i, batch in enumerate(batches):
                ready = coming.pop().result()
                coming += [ahead.submit(read, b) for b in batches[i + 1 : i + 2]]
                yield from self._explain(batch, ready)

    def _explain(
        self, batch: list[ShapeSource], ready: list[tuple[ShapeSource, Any]]
    ) -> list[tuple[ShapeSource, Any, float]]:
        results = [(src, got, 0.0) for src, got in ready if isinstance(got, BaseException)]
        good = [(src, got) for src, got in ready if not isinstance(got, BaseException)]
        results += self.explainer.explain([s for s, _ in good], [g for _, g in good])
        order = {s.key: i for i, s in enumerate(batch)}
        return sorted(results, key=lambda r: order[r[0].key])

    def _submit(self, pool: RenderPool, src: ShapeSource, expl: Explanation, dt: float) -> None:
        previous = {r for r in self.manifest if r.startswith(f"shapes/{src.key}/")}
        job = ShapeJob(src, self.folder.root, expl, self.png, self.top_k, self.m.sha256, dt)
        job.previous = previous
        self.pending[pool.submit(render_shape, job)] = job

    def _collect(self, when: str) -> Iterator[str]:
        done, _ = cf.wait(list(self.pending), return_when=when)
        for fut in done:
            job = self.pending.pop(fut)
            exc = fut.exception()
            if exc is not None:
                self._fail(job.source, "rendering", exc)
            else:
                result = fut.result()
                self.rows[job.source.key] = result["row"]
                self.metrics[job.source.key] = result["metrics"]
                self.rendered += 1
            yield job.source.key

    def _fail(self, src: ShapeSource, stage: str, exc: BaseException) -> None:
        failure = exc if isinstance(exc, ShapeFailure) else ShapeFailure.of(stage, exc)
        if failure.no_space:
            raise _full_disk(self.folder, exc) from exc
        stage, reason = failure.stage, str(failure)
        log.warning("report: %s failed (%s)", src.label, reason)
        self.failed.append({"shape": src.label, "key": src.key, "stage": stage, "error": reason})


# ---------------------------------------------------------------------------- the report


def _report_info(
    run: _Run, scan: ShapeScan, data: Any, settings: dict[str, Any], **extra: Any
) -> dict[str, Any]:
    from xpoint.runtime import provenance

    shapes = scan.shapes
    metrics = aggregate_metrics([m for s in shapes if (m := run.metrics.get(s.key))])
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "model": model_record(run.m.model, run.m.ckpt, run.m.path, run.m.sha256),
        "data": {
            **data_record(data, len(shapes), settings["limit"], settings["recursive"]),
            "labelled": metrics is not None,
        },
        "settings": settings,
        "provenance": provenance(command=extra["command"]),
        "run": {
            "rendered": run.rendered,
            "skipped": run.skipped,
            "failed": run.failed,
            "seconds": time.perf_counter() - extra["t_start"],
            "explain_seconds": run.explain_s,
            "world_size": ranks.world_size(),  # processes of a torchrun (`report_ranks`)
        },
        "metrics": metrics,
        "skipped": scan.skipped,
        "shapes": [run.rows[s.key] for s in shapes if s.key in run.rows],
    }


def build_report(
    model: Any,
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    limit: int | None = None,
    recursive: bool = False,
    workers: int | None = None,
    overwrite: bool = False,
    png: bool = True,
    top_k: int = 3,
    device: Any = "cpu",
    seed: int = 0,
    up: str | None = None,
    up_model: str | None = None,
    batch_size: int = BATCH_SIZE,
    explain: Callable[..., Explanation] | None = None,
    command: str | None = None,
) -> ReportSummary:
    """Explain every shape of `data` with the model and write the report into `out`.

    Args:
        model: a checkpoint path (`.pt`), an `xpoint.Checkpoint` or a checkpoint dict.
        data: an `.h5` split (labelled: metrics and ground truth) or a folder of shape files.
        out: the report folder (created; an existing one must be an xpoint report).
        limit: only the first `limit` shapes.
        recursive: a folder's subfolders too.
        workers: rendering processes (0: render in this process; None: 2, or the CPU count
            when smaller, `xpoint.tuning.default_render_workers`, as `xpoint report`).
        overwrite: render shapes already done again.
        png: write PNG figures and thumbnails (pages keep their interactive viewers anyway).
        top_k: prototypes reported per affordance.
        device: where the model runs.
        seed: seeds resampling of shapes with fewer points than the model.
        up: the up axis of the shapes, passed to the explanation (None: its default).
        up_model: with `up="auto"`, the up-axis model file (None: the shipped one; "none": the
            model's own familiarity score).
        batch_size: shapes explained together (a run cut off loses at most one batch).
        explain: the explanation function (default `xpoint.explain.explanation.explain_shape`).
        command: the command line, for the provenance (default: this function's call).

    Returns:
        A `ReportSummary` (shapes rendered, skipped, failed; timings; the metrics).
    """
    from xpoint.progress import progress
    from xpoint.runtime import resolve_device

    t_start = time.perf_counter()
    if workers is None:
        from xpoint.tuning import default_render_workers

        workers = default_render_workers()
    _check_settings(workers, top_k, batch_size)
    if up_model is not None:
        from xpoint.orientation.classify import check_up_setting

        check_up_setting(up, up_model)
    scan = scan_shapes(data, limit, recursive)
    command = command or f"xpoint.reports.build_report(data={str(data)!r}, out={str(out)!r})"
    settings = {
        "top_k": top_k, "png": png, "workers": workers, "device": str(device), "seed": seed,
        "limit": limit, "recursive": recursive, "up": up, "batch_size": batch_size,
    }  # fmt: skip
    if up_model is not None:
        settings["up_model"] = up_model
    busy = _work_left(model, Path(out), scan.shapes, top_k=top_k, png=png, overwrite=overwrite)
    with RenderPool(workers if busy else 0, warm=(warm_up, png)) as pool:  # start while loading
        device = resolve_device(str(device)) if isinstance(device, str) else device
        m = _load(model, device)
        explainer = ReportExplainer(
            m.model, m.ckpt, path=m.path, sha256=m.sha256, top_k=top_k, device=device,
            seed=seed, up=up, up_model=up_model, explain=explain,
        )  # fmt: skip
        # under torchrun rank 0 holds the folder, each rank reports its shard (`report_ranks`)
        with ranks.open_folder(out, command) as folder, _disk_full_is_one_line(folder):
            if ranks.is_main():
                _write_assets(folder)
            run = _Run(
                folder, m, explainer, png=png, top_k=top_k, overwrite=overwrite,
                batch_size=batch_size,
            )  # fmt: skip
            mine = ranks.my_shapes(scan.shapes, batch_size)
            with torch_threads(1):
                for _ in progress(run.steps(mine, pool), "report", len(mine), "shape"):
                    pass
            ranks.gather_run(run, [s.key for s in scan.shapes])
            if not ranks.is_main():
                return _summary(out, out, scan, run, None, t_start)
            gallery = prototype_gallery(m.model, m.ckpt)
            run.failed += render_gallery(folder, gallery, png, m.sha256, pool)
            info = _report_info(run, scan, data, settings, command=command, t_start=t_start)
            index = write_pages(folder, info, gallery, png)
    return _summary(out, index, scan, run, info["metrics"], t_start)


def _summary(
    out: Any, index: Any, scan: ShapeScan, run: _Run, metrics: Any, t_start: float
) -> ReportSummary:
    """The `ReportSummary` of a run (on a rank other than 0 of a torchrun: its own shard's
    counts and no metrics; rank 0 writes the report)."""
    return ReportSummary(
        out=Path(out),
        index=Path(index),
        total=len(scan.shapes),
        rendered=run.rendered,
        skipped=run.skipped,
        failed=run.failed,
        seconds=time.perf_counter() - t_start,
        explain_seconds=run.explain_s,
        metrics=metrics,
        passed_over=scan.skipped,
    )
