"""Batched inference, the benchmark's evaluation, and the paper's Table 2 layout.

`predict` runs a model over a dataset in eval mode and returns the per-point affordance scores
and the soft targets, `evaluate_model` turns them into `xpoint.metrics.affordancenet_metrics`
(plus the No Label row for the multi-class model), and `format_table` prints the result like the
paper's per-class table (optionally two models side by side with the change in mIoU).

Numbers are computed on whatever split is given; for 3D-AffordanceNet that is **val**, since the
benchmark's test split was never released (the paper reports val as well).

Batched evaluation gives the same numbers as the benchmark's batch size 1: in eval mode every
shape is processed independently (BatchNorm uses its running statistics, no dropout), so the
batch only changes the order of floating-point work (differences of order 1e-7).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from xpoint.affordances import AFFORDANCES, NO_LABEL

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mIoU", "aIoU"),
    ("mAP", "AP"),
    ("mAUC", "AUC"),
    ("MSE", "MSE"),
)
"""(column title, key in a per-class metrics dict), in the paper's order."""

_AVERAGE_KEYS = {"aIoU": "mIoU", "AP": "mAP", "AUC": "mAUC", "MSE": "MSE_mean"}


def predict(
    model: Any, dataset: Any, *, batch_size: int = 16, device: Any = "cpu", progress: bool = True
) -> tuple[Any, Any, dict[str, Any]]:
    """Run `model` over every shape of `dataset`, in order, without gradients.

    Args:
        model: an `XPointNet` (put in eval mode for the call; its mode is restored after).
        dataset: a torch `Dataset` of sample dicts (`points` (N, 3), `labels` (N, 18), ...), e.g.
            `xpoint.data.h5.ShapeDataset`; every sample must have the same N.
        batch_size: shapes per forward pass.
        device: where to run (`torch.device` or a spec such as "cpu", "cuda", "auto").
        progress: show a progress bar on stderr (when it is a terminal).

    Returns:
        `(scores, targets, extra)`: `scores` (S, N, 18) float32 affordance probabilities
        (`model.affordance_probabilities`), `targets` (S, N, 18) float32 soft labels, and
        `extra` with `probs` (S, N, C) float32, the full softmax for the multi-class model
        (C = 19, the last column is No Label; None for multi-label), `shape_ids` and
        `categories` (lists of S strings).
    """
    import torch
    from torch.utils.data import DataLoader

    from xpoint.progress import progress as _progress
    from xpoint.runtime import resolve_device

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not isinstance(device, torch.device):
        device = resolve_device(str(device))
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    multiclass = getattr(model, "task", "multiclass") == "multiclass"
    scores, targets, probs = [], [], []
    shape_ids: list[str] = []
    categories: list[str] = []
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            batches = (
                _progress(loader, desc="evaluate", total=len(loader), unit="batch")
                if progress
                else loader
            )
            for batch in batches:
                xyz = batch["points"].to(device, dtype=torch.float32)
                output = model(xyz)
                scores.append(model.affordance_probabilities(output.logits).float().cpu())
                targets.append(batch["labels"].float().cpu())
                if multiclass:
                    probs.append(torch.softmax(output.logits.float(), dim=-1).cpu())
                shape_ids.extend(str(s) for s in batch.get("shape_id", []))
                categories.extend(str(c) for c in batch.get("category", []))
    finally:
        model.train(was_training)
    if not scores:
        raise ValueError("predict: the dataset is empty")
    extra: dict[str, Any] = {
        "probs": torch.cat(probs).numpy() if multiclass else None,
        "shape_ids": shape_ids,
        "categories": categories,
    }
    return torch.cat(scores).numpy(), torch.cat(targets).numpy(), extra


def evaluate_model(
    model: Any,
    dataset: Any,
    *,
    batch_size: int = 16,
    device: Any = "cpu",
    thresholds: str = "code",
    progress: bool = True,
) -> dict[str, Any]:
    """The benchmark's metrics for `model` on `dataset` (see `xpoint.metrics`).

    Returns:
        The dict of `xpoint.metrics.affordancenet_metrics` (fractions: `per_class`, `mAP`,
        `mAUC`, `mIoU`, `MSE_sum`, `MSE_mean`, `skipped_classes`, ...) plus `no_label` (the
        paper's No Label row, multi-class models only), `num_samples` (S), `task` and
        `thresholds`.
    """
    scores, targets, extra = predict(
        model, dataset, batch_size=batch_size, device=device, progress=progress
    )
    return metrics_from_predictions(
        scores, targets, extra, task=getattr(model, "task", "multiclass"), thresholds=thresholds
    )


def metrics_from_predictions(
    scores: Any, targets: Any, extra: Mapping[str, Any], *, task: str, thresholds: str = "code"
) -> dict[str, Any]:
    """`evaluate_model`'s dict from `predict`'s (scores, targets, extra) (also used to merge
    the shards of a distributed evaluation, `xpoint.distributed.evaluate_distributed`)."""
    from xpoint.metrics import affordancenet_metrics, multiclass_no_label_metrics

    metrics = dict(affordancenet_metrics(scores, targets, thresholds=thresholds))
    if extra.get("probs") is not None:
        metrics["no_label"] = multiclass_no_label_metrics(extra["probs"], targets)
    metrics["num_samples"] = int(scores.shape[0])
    metrics["task"] = task
    metrics["thresholds"] = thresholds
    return metrics


def headline(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The averages of a metrics dict: mIoU, mAP, mAUC, MSE_sum, MSE_mean (fractions)."""
    return {
        key: metrics[key]
        for key in ("mIoU", "mAP", "mAUC", "MSE_sum", "MSE_mean")
        if key in metrics
    }


# --- the self-check of a checkpoint trained on synthetic data -----------------------------------


def self_check_dataset(spec: Mapping[str, Any], folder: Any, num_points: int) -> Any:
    """Regenerate the self-check split `spec` describes, write it under `folder`, open it.

    Args:
        spec: `generator`, `shapes`, `seed`, `split`, `num_points`, `categories` (see
            `xpoint.train.self_check_spec`).
        folder: a writable folder (e.g. a temporary one).
        num_points: N, the model's input size (shapes are resampled like in training).

    Returns:
        `(dataset, sha256)`: a `ShapeDataset` over the regenerated shapes and the sha256 of
        their coordinates and labels (float32 bytes), which identifies the generator's output.
    """
    import hashlib
    from pathlib import Path

    import numpy as np

    from xpoint.data.h5 import ShapeDataset, write_dataset
    from xpoint.data.synth import generate_split

    if spec.get("generator") != "xpoint.data.synth.generate_split":
        raise ValueError(f"unknown self-check generator {spec.get('generator')!r}")
    split = generate_split(
        int(spec["shapes"]),
        seed=int(spec["seed"]),
        split=str(spec["split"]),
        num_points=int(spec["num_points"]),
        categories=spec.get("categories"),
    )
    coords = np.ascontiguousarray(split["coords"], dtype=np.float32)
    labels = np.ascontiguousarray(split["labels"], dtype=np.float32)
    digest = hashlib.sha256(coords.tobytes() + labels.tobytes()).hexdigest()
    path = write_dataset(
        Path(folder) / "self_check.h5",
        coords,
        labels,
        split["shape_id"],
        split["category"],
        part_id=split.get("part_id"),
        provenance={"source": "self-check", **dict(spec)},
        overwrite=True,
    )
    return ShapeDataset(path, num_points=num_points), digest


def self_check_metrics(
    model: Any,
    spec: Mapping[str, Any],
    *,
    num_points: int,
    batch_size: int = 16,
    device: Any = "cpu",
) -> dict[str, Any]:
    """The model's metrics on the regenerated self-check split (what `best.pt` records).

    Returns:
        `{"spec": spec, "data_sha256": ..., "num_points": N, "metrics": {...}}` with the
        metrics of `evaluate_model` (JSON-friendly: NaN as None).
    """
    import tempfile

    from xpoint.metrics import to_json

    with tempfile.TemporaryDirectory(prefix="xpoint-self-check-") as tmp:
        dataset, digest = self_check_dataset(spec, tmp, num_points)
        try:
            metrics = evaluate_model(
                model, dataset, batch_size=batch_size, device=device, progress=False
            )
        finally:
            dataset.close()
    return {
        "spec": dict(spec),
        "data_sha256": digest,
        "num_points": int(num_points),
        "metrics": to_json(metrics),
    }


def _find_self_check_spec(ckpt: Mapping[str, Any]) -> dict[str, Any] | None:
    """The self-check split a checkpoint records (also before projection), or the one its
    training data implies (`xpoint.train.self_check_spec`), or None."""
    from xpoint.checkpoint import checkpoint_config
    from xpoint.config import replace

    metrics = ckpt.get("metrics") or {}
    for holder in (metrics, metrics.get("before_projection") or {}):
        record = holder.get("self_check")
        if isinstance(record, Mapping) and isinstance(record.get("spec"), Mapping):
            return dict(record["spec"])
    data = (ckpt.get("provenance") or {}).get("data")
    if not isinstance(data, Mapping):
        return None
    from xpoint.train import self_check_spec

    cfg = checkpoint_config(ckpt)
    if cfg.train.self_check <= 0:
        cfg = replace(cfg, train=replace(cfg.train, self_check=20))
    return self_check_spec(data, cfg)


def record_self_check(
    path: Any,
    *,
    out: Any = None,
    spec: Mapping[str, Any] | None = None,
    batch_size: int = 16,
    device: Any = "cpu",
) -> dict[str, Any]:
    """Measure a checkpoint's self-check with its current weights and store it in the file.

    `xpoint train` does this for `best.pt`; call it again after changing the weights (e.g. after
    `xpoint project`), so the recorded numbers stay the model's own.

    Args:
        path: the checkpoint.
        out: where to write (default: replace `path`, atomically).
        spec: the self-check split (default: the one recorded, else the one the training data
            implies; see `xpoint.train.self_check_spec`).

    Returns:
        The stored record (see `self_check_metrics`).

    Raises:
        xpoint.errors.CheckpointError: no spec given and none can be found (the model was not
            trained on the synthetic benchmark).
    """
    from xpoint.checkpoint import (
        checkpoint_config,
        load_checkpoint,
        load_model,
        write_checkpoint_dict,
    )
    from xpoint.errors import CheckpointError

    ckpt = load_checkpoint(path)
    spec = dict(spec) if spec is not None else _find_self_check_spec(ckpt)
    if spec is None:
        raise CheckpointError(
            f"{path}: no self-check split recorded or implied (it was not "
            f"trained on the synthetic benchmark); pass spec"
        )
    model, _ = load_model(ckpt, device=device)
    result = self_check_metrics(
        model,
        spec,
        num_points=checkpoint_config(ckpt).data.num_points,
        batch_size=batch_size,
        device=device,
    )
    ckpt["metrics"] = {**(ckpt.get("metrics") or {}), "self_check": result}
    write_checkpoint_dict(out if out is not None else path, ckpt)
    return result


def verify_self_check(path: Any, *, device: Any = "cpu") -> dict[str, Any]:
    """Re-run a checkpoint's recorded self-check and compare with what it recorded.

    Returns:
        `{"recorded", "recomputed"}` (headline metrics), `max_abs_diff` over mAP, mAUC, mIoU,
        MSE_sum and every per-class value, and `same_data` (whether the regenerated shapes hash
        to the recorded sha256).

    Raises:
        xpoint.errors.CheckpointError: the checkpoint records no self-check.
    """
    from xpoint.checkpoint import load_model
    from xpoint.errors import CheckpointError

    model, ckpt = load_model(path, device=device)
    record = ckpt.get("metrics", {}).get("self_check")
    if not isinstance(record, Mapping):
        raise CheckpointError(
            f"{path}: records no self-check (train on synthetic data with train.self_check > 0)"
        )
    fresh = self_check_metrics(
        model, record["spec"], num_points=int(record["num_points"]), device=device
    )
    diffs = [
        _abs_diff(record["metrics"].get(k), fresh["metrics"].get(k))
        for k in ("mAP", "mAUC", "mIoU", "MSE_sum")
    ]
    for name, row in record["metrics"].get("per_class", {}).items():
        other = fresh["metrics"].get("per_class", {}).get(name, {})
        diffs.extend(_abs_diff(row.get(k), other.get(k)) for k in ("AP", "AUC", "aIoU", "MSE"))
    return {
        "recorded": headline(record["metrics"]),
        "recomputed": headline(fresh["metrics"]),
        "max_abs_diff": max(diffs) if diffs else 0.0,
        "same_data": fresh["data_sha256"] == record.get("data_sha256"),
    }


def _abs_diff(a: Any, b: Any) -> float:
    """|a - b|, 0 when both are missing (None / NaN), infinity when only one is."""
    a, b = _number(a), _number(b)
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b)


# --- the paper's Table 2 ------------------------------------------------------------------------


def _display_name(name: str) -> str:
    """`wrap_grasp` -> `Wrap grasp`, `no_label` -> `No Label` (the paper's spelling)."""
    if name == NO_LABEL:
        return "No Label"
    return name.replace("_", " ").capitalize()


def _number(value: Any) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return math.nan
    return value


def _cell(value: Any, key: str) -> str:
    """A percentage with 1 decimal, or an MSE with 3 decimals; `-` for a skipped (NaN) value."""
    value = _number(value)
    if math.isnan(value):
        return "-"
    return f"{value:.3f}" if key == "MSE" else f"{100.0 * value:.1f}"


def _rows(metrics: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(label, {AP, AUC, aIoU, MSE}) per table row: affordances, No Label, Average."""
    per_class = metrics.get("per_class", {})
    rows = [(_display_name(a), dict(per_class.get(a, {}))) for a in AFFORDANCES]
    if isinstance(metrics.get("no_label"), Mapping):
        rows.append((_display_name(NO_LABEL), dict(metrics["no_label"])))
    average = {key: metrics.get(source) for key, source in _AVERAGE_KEYS.items()}
    rows.append(("Average", average))
    return rows


def format_table(
    metrics: Mapping[str, Any],
    compare: Mapping[str, Any] | None = None,
    names: Sequence[str] = ("Baseline", "Prototypical"),
) -> str:
    """The paper's per-class table (Table 2) as monospaced text.

    Rows: the 18 affordances, No Label (when the metrics have it: multi-class models), and
    Average (mIoU / mAP / mAUC are the benchmark's means over the 18 affordances; the MSE column
    averages the per-class MSE like the paper, and the footer gives the benchmark's summed MSE).
    Columns: mIoU, mAP, mAUC in percent (1 decimal), MSE (3 decimals); `-` marks a class that no
    sample contains (skipped by the protocol).

    Args:
        metrics: a dict from `evaluate_model` (the left model).
        compare: a second such dict (the right model). Then both models are printed side by
            side, headed by `names`, with a last column "Change in mIoU": right minus left, in
            percentage points, signed. The paper puts the baseline left and the prototypical
            model right.
        names: headings of the left and right model (only used with `compare`).

    Returns:
        The table, lines joined by newlines, ending with a footer on the split and sample count.
    """
    if compare is not None and len(names) != 2:
        raise ValueError(f"names must hold two headings, got {list(names)}")
    models = [metrics] if compare is None else [metrics, compare]
    row_sets = [_rows(m) for m in models]
    labels = [label for label, _ in row_sets[0]]
    if compare is not None:  # a No Label row present in only one of the two dicts
        right_labels = [label for label, _ in row_sets[1]]
        labels = (
            [label for label in labels if label != "Average"]
            + [label for label in right_labels if label not in labels and label != "Average"]
            + ["Average"]
        )
    lookups = [dict(rows) for rows in row_sets]
    width = max(len("Affordances"), *(len(label) for label in labels))
    colw = 7
    head = " ".join(title.rjust(colw) for title, _ in TABLE_COLUMNS)
    lines: list[str] = []
    if compare is not None:
        block = len(head)
        left, right = str(names[0]), str(names[1])
        lines.append(
            " " * width
            + "  "
            + left[:block].center(block)
            + "  "
            + right[:block].center(block)
            + "  "
            + "Change in".rjust(9)
        )
        lines.append(
            "Affordances".ljust(width) + "  " + head + "  " + head + "  " + "mIoU".rjust(9)
        )
    else:
        lines.append("Affordances".ljust(width) + "  " + head)
    rule = "-" * len(lines[-1])
    lines.append(rule)
    for label in labels:
        if label == "Average":
            lines.append(rule)
        cells = []
        for lookup in lookups:
            row = lookup.get(label, {})
            cells.append(" ".join(_cell(row.get(key), key).rjust(colw) for _, key in TABLE_COLUMNS))
        line = label.ljust(width) + "  " + "  ".join(cells)
        if compare is not None:
            a = _number(lookups[0].get(label, {}).get("aIoU"))
            b = _number(lookups[1].get(label, {}).get("aIoU"))
            change = "-" if math.isnan(a) or math.isnan(b) else f"{100.0 * (b - a):+.2f}"
            line += "  " + change.rjust(9)
        lines.append(line)
    lines.append(rule)
    lines.extend(_footer(models, names if compare is not None else None))
    return "\n".join(lines)


def _footer(models: Sequence[Mapping[str, Any]], names: Sequence[str] | None) -> list[str]:
    """Sample counts, the summed MSE, skipped classes, and the reminder that this is val."""
    out = []
    for i, m in enumerate(models):
        prefix = f"{names[i]}: " if names is not None else ""
        skipped = m.get("skipped_classes")
        if isinstance(skipped, (list, tuple)):
            skipped_text = ", ".join(map(str, skipped)) if skipped else "none"
        elif skipped is None:
            skipped_text = "none"
        else:
            skipped_text = str(skipped)
        samples = m.get("num_samples", "?")
        mse_sum = _number(m.get("MSE_sum"))
        mse_text = "-" if math.isnan(mse_sum) else f"{mse_sum:.3f}"
        out.append(
            f"{prefix}{samples} shapes; MSE summed over classes (benchmark) {mse_text}; "
            f"classes without positives (skipped) {skipped_text}"
        )
    out.append(
        "mIoU/mAP/mAUC in %, MSE as a fraction; on the given split (for "
        "3D-AffordanceNet: val, the test split is unreleased)."
    )
    return out


__all__ = [
    "TABLE_COLUMNS",
    "evaluate_model",
    "format_table",
    "headline",
    "metrics_from_predictions",
    "predict",
    "record_self_check",
    "self_check_dataset",
    "self_check_metrics",
    "verify_self_check",
]
