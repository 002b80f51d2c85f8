"""Batched inference, the benchmark's evaluation, and the paper's Table 2 layout.

`predict` runs a model over a dataset in eval mode and returns the per-point affordance scores
and the soft targets, `evaluate_model` turns them into `xpoint.metrics.affordancenet_metrics`
(plus the No Label row and the paper's 19-row means for the multi-class model), and
`xpoint.tables.format_table` prints the result like the paper's per-class table. The self-check
of synthetic-benchmark checkpoints is `xpoint.self_check`.

Numbers are computed on whatever split is given; for 3D-AffordanceNet that is **val**, since the
benchmark's test split was never released (the paper reports val as well).

**Annotated points.** A model trained on fewer points than the file holds (512 of 2048 for
`cpu-small`) predicts on its own sample of each shape (the farthest-point sample training uses)
and every annotated point takes the scores of its nearest sampled point (as `xpoint explain` maps
back) before the metrics are taken: `AnnotatedPoints` wraps a split file so, and
`evaluate_model` / `predict` carry the scores over when a batch holds `nn_index`. The metrics are
then over the benchmark's annotated points, not over the model's sample.

Batched evaluation gives the same numbers as the benchmark's batch size 1: in eval mode every
shape is processed independently (BatchNorm uses its running statistics, no dropout), so the
batch only changes the order of floating-point work (differences of order 1e-7).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from xpoint.metrics import pick
from xpoint.tables import TABLE_COLUMNS, format_table

NO_LABEL_MEANS = ("mIoU_19", "mAP_19", "mAUC_19")
"""The paper's 19-row means (with No Label) that `headline` keeps when present."""

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.metrics import Thresholds


class AnnotatedPoints:
    """A split file seen by a model with `num_points` inputs, scored on every annotated point.

    Item i: `points` (n, 3) the model's input (the resampled, normalised shape exactly as
    `ShapeDataset(path, num_points=n, seed=seed)` gives it), `labels` (N, 18) the labels of all
    N annotated points, `nn_index` (N,) int64 the sampled point nearest to each annotated point
    (in the file's coordinates), `shape_id`, `category`. When n equals N the sample is the shape
    itself and `nn_index` is the identity.

    Args:
        path: an xpoint `.h5` split.
        num_points: n, the model's input size.
        seed: the model's config seed (resampling, as in training).
        indices: use only these shapes (in this order).
    """

    def __init__(self, path: Any, num_points: int, seed: int = 0, indices: Any = None) -> None:
        from xpoint.data.h5 import ShapeDataset

        self.path = path
        self.sampled = ShapeDataset(path, num_points=num_points, seed=seed)
        self.raw = ShapeDataset(path, normalize=False)
        self.indices = list(range(len(self.raw))) if indices is None else [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        index = self.indices[i]
        sample = self.sampled[index]
        raw = self.raw.read_raw(index)
        n_file, n = self.raw.file_num_points, self.sampled.num_points
        if n_file == n:
            nn_index = torch.arange(n_file)
        else:
            full = torch.as_tensor(raw["points"], dtype=torch.float64)
            pick = _sample_indices(n_file, n, raw["points"], self.sampled.seed, index)
            nn_index = torch.cdist(full, full[pick]).argmin(dim=1)
        return {
            "points": sample["points"],
            "labels": torch.as_tensor(raw["labels"], dtype=torch.float32),
            "nn_index": nn_index,
            "shape_id": sample["shape_id"],
            "category": sample["category"],
        }

    def close(self) -> None:
        self.sampled.close()
        self.raw.close()


def _sample_indices(n_file: int, n: int, points: Any, seed: int, index: int) -> Any:
    """The rows `ShapeDataset(..., num_points=n, seed=seed)[index]` samples, (n,) int64."""
    import numpy as np
    import torch

    from xpoint.data.preprocess import resample_indices

    rng = np.random.default_rng([seed, index])
    return torch.as_tensor(resample_indices(n_file, n, points, rng), dtype=torch.long)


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
                carry = _carry(batch.get("nn_index"))
                scores.append(carry(model.affordance_probabilities(output.logits).float().cpu()))
                targets.append(batch["labels"].float().cpu())
                if multiclass:
                    probs.append(carry(torch.softmax(output.logits.float(), dim=-1).cpu()))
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


def _carry(nn_index: Any) -> Any:
    """Map (B, n, K) scores onto the annotated points: (B, N, K) via `nn_index` (B, N)."""
    if nn_index is None:
        return lambda values: values

    def carry(values: Any) -> Any:
        index = nn_index.long().unsqueeze(-1).expand(-1, -1, values.shape[-1])
        return values.gather(1, index)

    return carry


def evaluate_model(
    model: Any,
    dataset: Any,
    *,
    batch_size: int = 16,
    device: Any = "cpu",
    thresholds: Thresholds = "code",
    progress: bool = True,
) -> dict[str, Any]:
    """The benchmark's metrics for `model` on `dataset` (see `xpoint.metrics`).

    With an `AnnotatedPoints` dataset the metrics are over every annotated point (module
    docstring); `points_evaluated` says which.

    Returns:
        The dict of `xpoint.metrics.affordancenet_metrics` (fractions: `per_class`, `mAP`,
        `mAUC`, `mIoU` (means over the 18 affordances), `MSE_sum`, `MSE_mean`,
        `skipped_classes`, ...) plus, for multi-class models, `no_label` (the paper's No Label
        row) and the paper's 19-row means `mIoU_19`, `mAP_19`, `mAUC_19`, `MSE_mean_19`
        (`xpoint.metrics.with_no_label_averages`); `num_samples` (S), `points_evaluated`
        ("annotated" or "model input"), `num_points` (points per shape scored), `task` and
        `thresholds`.
    """
    predictions = predict(model, dataset, batch_size=batch_size, device=device, progress=progress)
    return dataset_metrics(model, dataset, predictions, thresholds=thresholds)


def dataset_metrics(
    model: Any,
    dataset: Any,
    predictions: tuple[Any, Any, Mapping[str, Any]],
    *,
    thresholds: Thresholds = "code",
) -> dict[str, Any]:
    """`metrics_from_predictions` of `model`'s `predict` output (scores, targets, extra) on
    all of `dataset`: the task is the model's, `points_evaluated` the dataset's."""
    scores, targets, extra = predictions
    return metrics_from_predictions(
        scores,
        targets,
        extra,
        task=getattr(model, "task", "multiclass"),
        thresholds=thresholds,
        points_evaluated=points_evaluated(dataset),
    )


def points_evaluated(dataset: Any) -> str:
    """ "annotated" for an `AnnotatedPoints` dataset (or a `Subset` of one), else "model input"."""
    inner = getattr(dataset, "dataset", dataset)
    return "annotated" if isinstance(inner, AnnotatedPoints) else "model input"


def metrics_from_predictions(
    scores: Any,
    targets: Any,
    extra: Mapping[str, Any],
    *,
    task: str,
    thresholds: Thresholds = "code",
    points_evaluated: str = "model input",
) -> dict[str, Any]:
    """`evaluate_model`'s dict from `predict`'s (scores, targets, extra) (also used to merge
    the shards of a distributed evaluation, `xpoint.distributed.evaluate_distributed`);
    `points_evaluated` is recorded as given ("annotated" or "model input")."""
    from xpoint.metrics import (
        affordancenet_metrics,
        multiclass_no_label_metrics,
        with_no_label_averages,
    )

    metrics = dict(affordancenet_metrics(scores, targets, thresholds=thresholds))
    if extra.get("probs") is not None:
        metrics["no_label"] = multiclass_no_label_metrics(extra["probs"], targets)
        metrics.update(with_no_label_averages(metrics, metrics["no_label"]))
    metrics["num_samples"] = int(scores.shape[0])
    metrics["points_evaluated"] = points_evaluated
    metrics["num_points"] = int(scores.shape[1])
    metrics["task"] = task
    metrics["thresholds"] = thresholds
    return metrics


def headline(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The averages of a metrics dict: mIoU, mAP, mAUC, MSE_sum, MSE_mean (fractions, over the
    18 affordances) and, when present, the paper's 19-row means mIoU_19, mAP_19, mAUC_19."""
    return pick(metrics, ("mIoU", "mAP", "mAUC", "MSE_sum", "MSE_mean", *NO_LABEL_MEANS))


__all__ = [
    "TABLE_COLUMNS",
    "AnnotatedPoints",
    "dataset_metrics",
    "evaluate_model",
    "format_table",
    "headline",
    "metrics_from_predictions",
    "points_evaluated",
    "predict",
]
