"""The Python front door: load, explain, project, audit, report, train, evaluate.

    import xpoint

    ckpt = xpoint.load("model.pt")                      # a Checkpoint
    expl = xpoint.Explainer(ckpt).explain("mug.ply")    # an Explanation
    projected = xpoint.project(ckpt, "data/synth")      # a new Checkpoint (prototypes projected)
    projected.save("projected.pt")
    result = xpoint.audit(projected, "data/synth")      # AuditResult (.table, .summary, .record)
    xpoint.build_report(projected, "data/synth", "report/")

Every function takes a `Checkpoint`, a checkpoint dict or a path, and `device="auto"` (resolved
by `xpoint.runtime.resolve_device`: CUDA, then MPS, else the CPU). Each builds its own model from
the checkpoint, so a model of the caller's is never moved; none seeds the global random number
generators or changes other process state (the CLI does that for its own process). Data
arguments are an `.h5` split, a folder holding `train.h5` / `val.h5` (the split each function
needs is named below), or a dataset object (`xpoint.data.h5.ShapeDataset`).

The provenance each result carries is recorded here, not by the CLI: the projection set's and the
source checkpoint's hashes and the post-projection self-check (`project`), the audited model's
and data's hashes (`audit`).

This is the top layer beside `xpoint.cli` (which parses arguments, calls these and prints):
`xpoint.cli -> xpoint.api -> xpoint.reports -> xpoint.explain -> xpoint` (core).
"""

from __future__ import annotations

import contextlib
import gc
import inspect
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import xpoint.evaluate as _evaluation
from xpoint.checkpoint import load_checkpoint
from xpoint.config import Config, deep_merge, from_dict, resolve_config, to_dict
from xpoint.data.h5 import ShapeDataset
from xpoint.data.shapes import LoadedShape
from xpoint.data.shapes import load_shape as _load_shape
from xpoint.errors import UsageError, check_at_least
from xpoint.evaluate import evaluate_model
from xpoint.explain.audit import AuditResult, AuditThresholds, audit_model
from xpoint.explain.explanation import explain_shape
from xpoint.explain.projection import apply_projection, project_prototypes
from xpoint.explain.types import Explanation
from xpoint.metrics import Thresholds, to_json
from xpoint.records import Checkpoint
from xpoint.runtime import file_sha256, preserved_rng, resolve_device

try:  # the self-check's own module (issue 9 moves it out of xpoint.evaluate)
    from xpoint.self_check import self_check_metrics  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - before that move
    from xpoint.evaluate import self_check_metrics  # type: ignore[attr-defined, no-redef]

CheckpointLike = Checkpoint | Mapping[str, Any] | str | os.PathLike[str]
"""What the front door accepts as a model: a `Checkpoint`, a checkpoint dict or a `.pt` path."""


# --- inputs -------------------------------------------------------------------------------------


def load(path: str | os.PathLike[str]) -> Checkpoint:
    """Read an xpoint checkpoint safely (weights_only, on the CPU; nothing in it is executed).

    Raises:
        xpoint.CheckpointError: missing, unreadable, unsafe or not an xpoint checkpoint.
    """
    return Checkpoint.load(path)


def load_shape(
    path: str | os.PathLike[str],
    index: int | None = None,
    *,
    mesh_samples: int = 10000,
    seed: int = 0,
    up: str = "y",
) -> LoadedShape:
    """Load one shape file: point clouds (.ply .pcd .xyz .txt .pts .csv .npy .npz), meshes
    (.obj .stl .off .ply with faces, sampled), or one shape of an `.h5` split (`"val.h5#3"`);
    `up` names the file's up axis (`y`, `-y`, `z`, `-z`, `x`, `-x`), turned to y up.

    See `xpoint.data.shapes.load_shape`. Raises `xpoint.DataError` naming the file.
    """
    return _load_shape(path, index=index, mesh_samples=mesh_samples, seed=seed, up=up)


def _split(data: Any, name: str) -> tuple[Any, Path | None]:
    """`(data, path)`: a path (a folder means its `name`, `train.h5` / `val.h5`), or a dataset
    object as it is with its own `.path` (None when it has none)."""
    if isinstance(data, (str, os.PathLike)):
        path = Path(data)
        path = path / name if path.is_dir() else path
        return path, path
    if hasattr(data, "__getitem__") and hasattr(data, "__len__"):
        found = getattr(data, "path", None)
        return data, Path(found) if isinstance(found, (str, os.PathLike)) else None
    raise UsageError(
        f"data must be an .h5 path, a folder or a dataset, got {type(data).__name__}",
        parameter="data",
    )


@contextlib.contextmanager
def _dataset(
    data: Any, ckpt: Checkpoint, name: str, *, seeded: bool = True, scored: bool = False
) -> Iterator[tuple[Any, Path | None]]:
    """`(dataset, path)` for a block: a path opened at the model's point count (and closed
    after), or a dataset object as it is. `scored`: the set metrics are taken on, which is every
    annotated point when this xpoint evaluates so (`xpoint.evaluate.AnnotatedPoints`, as
    `xpoint evaluate` does)."""
    if data is None:
        yield None, None
        return
    source, path = _split(data, name)
    if path is None or source is not path:  # a dataset object: the caller's, left open
        yield source, path
        return
    cfg = ckpt.config
    annotated = getattr(_evaluation, "AnnotatedPoints", None) if scored else None
    if annotated is not None:
        dataset = annotated(path, cfg.data.num_points, cfg.seed)
    elif seeded:
        dataset = ShapeDataset(path, num_points=cfg.data.num_points, seed=cfg.seed)
    else:
        dataset = ShapeDataset(path, num_points=cfg.data.num_points)
    try:
        yield dataset, path
    finally:
        dataset.close()


def _file(path: Path | None) -> dict[str, Any]:
    """`{"path", "sha256"}` of an input file (sha256 None when there is no file)."""
    return {
        "path": str(path) if path is not None else None,
        "sha256": file_sha256(path) if path is not None and path.is_file() else None,
    }


# --- explain ------------------------------------------------------------------------------------


class Explainer:
    """Explains shapes with one model: built once, then `explain(shape)` per shape.

    Args:
        ckpt: a `Checkpoint`, a checkpoint dict or a `.pt` path (ideally projected: then each
            prototype shows its training cases).
        device: where the model runs (`auto`, `cpu`, `cuda[:i]`, `mps`, a `torch.device`).
        top_k: prototypes reported per affordance.
        min_fraction: an affordance must cover more than this fraction of the points.
        familiarity: the familiarity threshold (default: the projection's recorded quantile).
        up_model: what `explain(up="auto")` asks for the up axis: an up-axis model file (read
            and checked now), None (the shipped `examples/models/up_axis_synth.pt`) or "none"
            (the model's own familiarity score).

    Attributes:
        checkpoint: the `Checkpoint`.
        device: the resolved `torch.device`.
    """

    def __init__(
        self,
        ckpt: CheckpointLike,
        device: Any = "auto",
        *,
        top_k: int = 3,
        min_fraction: float = 0.02,
        familiarity: float | None = None,
        up_model: str | os.PathLike[str] | None = None,
    ) -> None:
        from xpoint.orientation.classify import check_up_setting

        check_up_setting("auto", up_model)  # a bad file fails here, in one line
        self.up_model = up_model
        self.checkpoint = Checkpoint.of(ckpt)
        self.device = resolve_device(device)
        self.options: dict[str, Any] = {
            "top_k": top_k,
            "min_fraction": min_fraction,
            "familiarity": familiarity,
        }
        self._model = self.checkpoint.model(self.device)
        params = inspect.signature(explain_shape).parameters.values()
        self._takes_up = any(p.name == "up" or p.kind is p.VAR_KEYWORD for p in params)

    def explain(
        self,
        shape: Any,
        *,
        up: str | None = None,
        name: str | None = None,
        index: int | None = None,
        remove_outliers: bool = False,
        seed: int = 0,
    ) -> Explanation:
        """Explain the model's affordance prediction for one shape.

        Args:
            shape: a path (`.ply`, `.obj`, `val.h5#3`, ...), a `LoadedShape` or an (M, 3) array.
            up: the shape's up axis (`y`, `-y`, `z`, `-z`, `x`, `-x` or `auto`: the up-axis
                classifier, see `up_model`) when this xpoint's explanations support
                orientation; None keeps the default (y up, the benchmark's convention).
            name: the object's name in the sentence (default: from the file name).
            index: the shape of an `.h5` file.
            remove_outliers: drop statistical outliers before resampling (scans).
            seed: seeds the repeats drawn when the shape has fewer points than the model.

        Returns:
            An `Explanation` (arrays over the shape's original points; `.data` the JSON).
        """
        options: dict[str, Any] = dict(self.options)
        if up is not None:
            if not self._takes_up:
                raise UsageError(
                    "up: this xpoint's explanations do not support orientation", parameter="up"
                )
            options["up"] = up
            if up == "auto" and self.up_model is not None:
                options["up_model"] = self.up_model
        return explain_shape(
            self._model,
            self.checkpoint.as_dict(),
            shape,
            name=name,
            index=index,
            device=self.device,
            remove_outliers=remove_outliers,
            seed=seed,
            **options,
        )

    def explain_many(self, shapes: Iterable[Any], **options: Any) -> list[Explanation]:
        """`explain` each shape in turn (the model is built once)."""
        return [self.explain(shape, **options) for shape in shapes]


# --- project ------------------------------------------------------------------------------------


def _recorded_self_check(metrics: Mapping[str, Any]) -> dict[str, Any] | None:
    """The self-check split a checkpoint's metrics record, or None."""
    record = metrics.get("self_check")
    if isinstance(record, Mapping) and isinstance(record.get("spec"), Mapping):
        return dict(record["spec"])
    return None


def project(
    ckpt: CheckpointLike,
    data: Any,
    *,
    val: Any = None,
    top_k: int = 5,
    refit: str = "cap",
    push: bool = True,
    finetune_epochs: int = 0,
    finetune_lr: float = 1e-3,
    batch_size: int = 16,
    device: Any = "auto",
    seed: int = 0,
    progress: bool = False,
    precision: str = "fp32",
) -> Checkpoint:
    """Project every prototype onto training points; return the projected checkpoint.

    See `xpoint.explain.projection` for the method. The result is a new, unsaved `Checkpoint`
    (call `.save(path)`); `ckpt` is not changed. Its projection record (typed:
    `Checkpoint.projection`, `xpoint.records.ProjectionRecord`) carries the projection set's and
    the source checkpoint's paths and hashes (and the validation split's); the earlier metrics
    move to `metrics["before_projection"]`; when the source recorded a self-check it is measured
    again on the projected weights (`metrics["self_check"]`).

    Args:
        ckpt: the trained model.
        data: the projection set (usually the training split; a folder means its `train.h5`).
        val: a split to measure what projection costs (before, after); a folder means `val.h5`.
        top_k: training cases kept per prototype, from distinct shapes.
        refit: how (mu, sigma) follow the new anchor: cap, match, owned, class or keep.
        push: False keeps the prototypes and only records their training cases.
        finetune_epochs: epochs of head-only training after the push.
        finetune_lr: the learning rate of that training.
        batch_size: shapes per forward pass (the result does not depend on it).
        device: where the model runs.
        seed: seeds the fine-tuning's shuffling.
        progress: progress bars on stderr.
        precision: the backbone's autocast precision, fp32 / bf16 / fp16 (`xpoint.precision`).
    """
    from xpoint.precision import set_precision

    check_at_least("finetune_epochs", finetune_epochs, 0)
    source = Checkpoint.of(ckpt)
    dev = resolve_device(device)
    with (
        _dataset(data, source, "train.h5", seeded=False) as (train, train_path),
        _dataset(val, source, "val.h5", seeded=False) as (val_ds, val_path),
    ):
        model = set_precision(source.model(dev), precision)
        result = project_prototypes(
            model,
            train,
            top_k=top_k,
            batch_size=batch_size,
            device=dev,
            push=push,
            refit=refit,  # type: ignore[arg-type]  # validated by project_prototypes
            finetune_head_epochs=finetune_epochs,
            finetune_lr=finetune_lr,
            val_dataset=val_ds,
            seed=seed,
            progress=progress,
        )
    result.record["projection_set"].update(_file(train_path))
    if val is not None:
        result.record["validation_set"] = _file(val_path)
    result.record["source_checkpoint"] = {
        "path": str(source.path) if source.path is not None else None,
        "sha256": source.sha256,
    }
    out = apply_projection(source.as_dict(), result)
    spec = _recorded_self_check(source.metrics)
    if spec is not None:  # the recorded self-check described the weights before projection
        out["metrics"]["self_check"] = self_check_metrics(
            model, spec, num_points=source.config.data.num_points, batch_size=batch_size, device=dev
        )
    return Checkpoint(out)


# --- audit, evaluate ------------------------------------------------------------------------------


def audit(
    ckpt: CheckpointLike,
    data: Any,
    *,
    device: Any = "auto",
    thresholds: AuditThresholds | Mapping[str, Any] | None = None,
    **options: Any,
) -> AuditResult:
    """Audit every prototype on a labelled split (a folder means its `val.h5`).

    `options` are those of `xpoint.explain.audit.audit_model` (`top_k`, `support_fraction`,
    `batch_size`, `stability`, `faithfulness`, `suppression`, `limit`, `seed`, ...);
    `thresholds` an `AuditThresholds` or a dict of its fields (`min_purity`, `max_dead`, ...).
    The summary's provenance records the model's and the data's paths and hashes.

    Returns:
        An `AuditResult`: `.table` (a row per prototype), `.summary` (the JSON dict),
        `.record` (the same, typed: `xpoint.records.AuditSummary`), `.passed`.
    """
    source = Checkpoint.of(ckpt)
    dev = resolve_device(device)
    if isinstance(thresholds, Mapping):
        thresholds = AuditThresholds(**thresholds)
    with _dataset(data, source, "val.h5") as (dataset, path):
        result = audit_model(
            source.model(dev),
            dataset,
            ckpt=source.as_dict(),
            device=dev,
            thresholds=thresholds,
            **options,
        )
    data_file = _file(path)
    result.summary["provenance"].update(
        {
            "model": str(source.path) if source.path is not None else None,
            "model_sha256": source.sha256,
            "data": data_file["path"] or result.summary["provenance"].get("data"),
            "data_sha256": data_file["sha256"],
        }
    )
    return result


def evaluate(
    ckpt: CheckpointLike,
    data: Any,
    *,
    device: Any = "auto",
    batch_size: int = 16,
    thresholds: Thresholds = "code",
    progress: bool = False,
) -> dict[str, Any]:
    """The benchmark's metrics of a model on a labelled split (a folder means its `val.h5`).

    Returns:
        `xpoint.evaluate.evaluate_model`'s metrics, JSON-ready (NaN as None: `mIoU`, `mAP`,
        `mAUC`, `MSE_sum`, `MSE_mean`, `per_class`, ...), plus `checkpoint`, `data`, `baseline`
        and `backbone` (what `xpoint evaluate --json` prints).
    """
    check_at_least("batch_size", batch_size, 1)
    source = Checkpoint.of(ckpt)
    dev = resolve_device(device)
    with _dataset(data, source, "val.h5", scored=True) as (dataset, path):
        metrics = to_json(
            evaluate_model(
                source.model(dev),
                dataset,
                batch_size=batch_size,
                device=dev,
                thresholds=thresholds,
                progress=progress,
            )
        )
    cfg = source.config
    metrics["checkpoint"] = str(source.path) if source.path is not None else None
    metrics["data"] = str(path) if path is not None else None
    metrics["baseline"] = not cfg.model.prototypes
    metrics["backbone"] = cfg.model.backbone
    return metrics


# --- report ---------------------------------------------------------------------------------------


def build_report(ckpt: CheckpointLike, data: Any, out: str | os.PathLike[str], **options: Any):
    """Explain every shape of `data` (an `.h5` split or a folder of shape files) and write the
    report (index.html and a page per shape) into `out`.

    `options` are those of `xpoint.reports.report.build_report` (`limit`, `workers`,
    `overwrite`, `png`, `top_k`, `device` (default "auto"), `seed`, `command`). A `Checkpoint`
    only in memory is written to a temporary file first (the report records the file's hash).
    Python's garbage-collector state is as it was before the call.

    Returns:
        A `ReportSummary`.
    """
    from xpoint.reports.report import build_report as _build_report

    options.setdefault("device", "auto")
    options["device"] = resolve_device(options["device"])
    frozen = gc.get_freeze_count()
    try:
        if isinstance(ckpt, (str, os.PathLike)):
            return _build_report(ckpt, data, out, **options)
        source = Checkpoint.of(ckpt)
        if source.path is not None and source.path.is_file():
            return _build_report(source.path, data, out, **options)
        with tempfile.TemporaryDirectory(prefix="xpoint-report-") as tmp:
            path = Path(tmp) / "model.pt"
            Checkpoint(source.data).save(path)
            return _build_report(path, data, out, **options)
    finally:
        if frozen == 0 and gc.get_freeze_count():
            gc.unfreeze()  # the report freezes torch's heap for speed; give the caller theirs back


# --- train --------------------------------------------------------------------------------------


def _config(config: Any) -> Config:
    """A `Config` from a `Config`, a dict (merged over the defaults), a YAML path or None."""
    if config is None:
        return Config()
    if isinstance(config, Config):
        return config
    if isinstance(config, Mapping):
        return from_dict(deep_merge(to_dict(Config()), dict(config)))
    if isinstance(config, (str, os.PathLike)):
        return resolve_config(None, Path(config))
    raise UsageError(
        f"config must be a Config, a dict or a YAML path, got {type(config).__name__}",
        parameter="config",
    )


def train(
    config: Any,
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    device: Any = "auto",
    progress: bool = False,
    command: str | None = None,
) -> dict[str, Any]:
    """Train a model; the run folder `out` gets `best.pt`, `last.pt`, `config.yaml`, the log.

    Args:
        config: a `Config`, a dict of sections merged over the defaults (`{"train": {"epochs":
            5}}`), a YAML file, or None (the defaults). See `xpoint.config`.
        data: a folder with `train.h5` and `val.h5`, or one `.h5` (a stratified part held out).
        out: the run folder; must be new or empty (continue one with `resume`).
        device: where to train.
        progress: a progress bar per epoch on stderr.
        command: recorded in the checkpoints' provenance (default: "python API").

    Returns:
        The run summary (`xpoint.train.train`): `run_dir`, `best_epoch`, `best`, `last`,
        `checkpoints` (`best`, `last`: load them with `xpoint.load`), ...
    """
    from xpoint.train import train as _train

    with preserved_rng():  # training seeds the global generators with cfg.seed; give them back
        return _train(
            _config(config),
            data,
            out,
            device=resolve_device(device),
            progress=progress,
            command=command or "python API: xpoint.train",
        )


def resume_data(run_dir: str | os.PathLike[str]) -> str:
    """The data the run in `run_dir` was trained on, from its `last.pt` provenance."""
    last = Path(run_dir) / "last.pt"
    if not last.is_file():
        raise UsageError(f"{run_dir}: nothing to resume (no last.pt)")
    source = load_checkpoint(last).get("provenance", {}).get("data_source")
    if not source:
        raise UsageError(f"{last}: records no data location; pass data", parameter="data")
    return str(source)


def resume(
    run_dir: str | os.PathLike[str],
    *,
    data: str | os.PathLike[str] | None = None,
    device: Any = "auto",
    progress: bool = False,
    command: str | None = None,
) -> dict[str, Any]:
    """Continue the run in `run_dir` after its last finished epoch, with its own `config.yaml`
    and (unless `data` is given) the data it recorded; the data files must match their
    recorded hashes. Returns the run summary, like `train`."""
    from xpoint.train import train as _train

    run = Path(run_dir)
    config_file = run / "config.yaml"
    if not config_file.is_file():
        raise UsageError(f"{run}: no config.yaml; is it an xpoint run folder?")
    with preserved_rng():
        return _train(
            resolve_config(None, config_file),
            data if data is not None else resume_data(run),
            run,
            device=resolve_device(device),
            resume=True,
            progress=progress,
            command=command or "python API: xpoint.resume",
        )


__all__ = [
    "Checkpoint",
    "CheckpointLike",
    "Explainer",
    "audit",
    "build_report",
    "evaluate",
    "load",
    "load_shape",
    "project",
    "resume",
    "resume_data",
    "train",
]
