"""The self-check of a checkpoint trained on the synthetic benchmark: numbers anyone can verify.

A `best.pt` trained on data made by `xpoint.data.synth` records its metrics on a split the
generator makes again from a recorded seed (the data's seed + `SELF_CHECK_SEED_OFFSET`, split
`val`), plus the sha256 of those shapes (`self_check_spec`, `record_self_check`);
`verify_self_check` regenerates the shapes, re-evaluates and compares.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from xpoint.evaluate import evaluate_model, headline

SELF_CHECK_SEED_OFFSET = 1_000_003
"""The self-check split uses the data generator's seed plus this, so its shapes are new."""


def self_check_spec(data_provenance: Mapping[str, Any], cfg: Any) -> dict[str, Any] | None:
    """The self-check split for data made by the synthetic generator, else None.

    The split is `cfg.train.self_check` shapes from `xpoint.data.synth.generate_split` with the
    training data's generator seed plus a fixed offset, split "val", at the training file's
    point count and categories. It is recorded in `best.pt` with the model's metrics on it.
    """
    if cfg.train.self_check <= 0:
        return None
    source = data_provenance.get("train", {}).get("source", {})
    generator = str(source.get("generator", ""))
    if not (generator.startswith("xpoint.data.synth") or source.get("source") == "synthetic"):
        return None
    seed = source.get("seed")
    if not isinstance(seed, int):
        return None
    return {
        "generator": "xpoint.data.synth.generate_split",
        "shapes": int(cfg.train.self_check),
        "seed": seed + SELF_CHECK_SEED_OFFSET,
        "split": "val",
        "num_points": int(data_provenance["train"]["file_num_points"]),
        "categories": source.get("categories"),
    }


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


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


__all__ = [
    "SELF_CHECK_SEED_OFFSET",
    "record_self_check",
    "self_check_dataset",
    "self_check_metrics",
    "self_check_spec",
    "verify_self_check",
]
