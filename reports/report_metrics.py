"""The benchmark's metrics over the shapes of a report, computed one shape at a time.

When a report explains a labelled shape it keeps that shape's per-sample AP, AUC and aIoU and its
squared error (`shape_metrics`, from `xpoint.metrics.per_sample_metrics`); the index combines them
(`aggregate_metrics`) exactly as `xpoint.metrics.affordancenet_metrics` averages its per-sample
rows: per class the mean over the shapes where the class is present, MSE over all points, then
plain means over the classes that have a value. So a resumed report needs no model pass over the
shapes it skips, and shapes of different point counts combine too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from xpoint.affordances import AFFORDANCES

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.explain.types import Explanation

_METRIC_KEYS = ("AP", "AUC", "aIoU")


def shape_metrics(expl: Explanation) -> dict[str, Any] | None:
    """The benchmark's per-sample metrics of one labelled shape, for `aggregate_metrics`.

    Uses the finite original points. Returns None for an unlabelled shape, else {"AP", "AUC",
    "aIoU": 18 floats or None, "positives": 18 ints, "squared_error": 18 floats, "points": n}.
    """
    from xpoint.metrics import per_sample_metrics

    if expl.labels is None:
        return None
    probs = np.asarray(expl.probabilities, dtype=np.float32)
    labels = np.asarray(expl.labels, dtype=np.float32)
    ok = np.isfinite(probs).all(axis=1)
    if not ok.any():
        return None
    per = per_sample_metrics(probs[ok][None], labels[ok][None])
    out: dict[str, Any] = {
        k: [None if math.isnan(v) else float(v) for v in per[k][0]] for k in _METRIC_KEYS
    }
    out["positives"] = [int(v) for v in per["positives"][0]]
    out["squared_error"] = [float(v) for v in per["squared_error"]]
    out["points"] = int(ok.sum())
    return out


def aggregate_metrics(
    rows: Sequence[Mapping[str, Any]], names: Sequence[str] = AFFORDANCES
) -> dict[str, Any] | None:
    """Combine `shape_metrics` of several shapes as `affordancenet_metrics` would on them
    stacked: per class the mean over the shapes where it is present, MSE over all points, then
    plain means over the classes that have a value.

    Returns:
        None without rows, else {"per_class": {name: {"AP", "AUC", "aIoU", "MSE", "samples"}},
        "mAP", "mAUC", "mIoU", "MSE_sum", "MSE_mean", "skipped_classes", "num_samples"}
        (undefined values NaN).
    """
    rows = [r for r in rows if r]
    if not rows:
        return None
    a = len(names)

    def stack(key: str) -> np.ndarray:
        return np.array([[np.nan if v is None else v for v in r[key]] for r in rows], float)

    per_key = {k: _nanmean0(stack(k)) for k in _METRIC_KEYS}
    present = (np.array([r["positives"] for r in rows]) > 0).sum(axis=0)
    sq = np.array([r["squared_error"] for r in rows], dtype=np.float64).sum(axis=0)
    mse = sq / float(sum(int(r["points"]) for r in rows))
    per_class = {
        names[c]: {
            "AP": float(per_key["AP"][c]),
            "AUC": float(per_key["AUC"][c]),
            "aIoU": float(per_key["aIoU"][c]),
            "MSE": float(mse[c]),
            "samples": int(present[c]),
        }
        for c in range(a)
    }
    return {
        "per_class": per_class,
        "mAP": _nanmean_all(per_key["AP"]),
        "mAUC": _nanmean_all(per_key["AUC"]),
        "mIoU": _nanmean_all(per_key["aIoU"]),
        "MSE_sum": float(mse.sum()),
        "MSE_mean": float(mse.mean()),
        "skipped_classes": [names[c] for c in range(a) if present[c] == 0],
        "num_samples": len(rows),
    }


def _nanmean0(values: np.ndarray) -> np.ndarray:
    valid = ~np.isnan(values)
    count = valid.sum(axis=0)
    total = np.where(valid, values, 0.0).sum(axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _nanmean_all(values: np.ndarray) -> float:
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else float("nan")
