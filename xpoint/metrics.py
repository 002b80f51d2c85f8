"""The 3D-AffordanceNet evaluation protocol (`utils/eval.py`, function `evaluation`), exactly, fast.

Reference notes, section 2. For scores R and soft targets T, both (S, N, A):

- MSE per class over all samples and points with the *soft* targets: sum (T - R)^2 / (S N).
  The benchmark prints their sum over classes (`MSE_sum`); the paper's tables average them
  (`MSE_mean`). Both are reported, named.
- Ground truth binarised at >= 0.5. For every (sample, class) pair with at least one positive:
  AP (sklearn's `average_precision_score`: step-wise, tied scores form one threshold), AUC
  (sklearn's `roc_auc_score`, i.e. Mann-Whitney with ties counted 1/2; NaN when every point is
  positive, where sklearn raises and the benchmark would crash), and aIoU = the mean over
  thresholds thr of |(p >= thr) and t| / |(p >= thr) or t|, with thr = linspace(0, 1, 20) (the
  benchmark's code, the default) or 0, 0.01, ..., 0.99 (the benchmark's web page, "page").
- Per class: the mean over the samples where the class is present; then the plain mean over
  classes. A class without positives in any sample is NaN and left out of the class means (the
  benchmark would print NaN); such classes are listed in `skipped_classes`.

Scores are cast to float32 first, as the benchmark's results array is float32. The
implementation sorts each (sample, class) column once (as packed integer keys carrying the label
bit) and computes AP and AUC for all columns with cumulative sums over the tie groups, and aIoU
from per-column threshold histograms. It agrees with a scikit-learn loop to ~1e-12 (tests) and is
orders of magnitude faster.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import PurePath
from typing import Any, Literal

import numpy as np

from xpoint.affordances import AFFORDANCES, NO_LABEL, NO_LABEL_INDEX, NUM_AFFORDANCES

Thresholds = Literal["code", "page"]

HEADLINE = ("mIoU", "mAP", "mAUC", "MSE_mean")
"""The headline numbers of a metrics dict (fractions over the 18 affordances; `MSE_mean` per
point). Summaries pick these, with a few more keys each, through `pick`."""


def pick(metrics: Mapping[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    """The entries of `metrics` named in `keys` that it has, in the order of `keys`."""
    return {key: metrics[key] for key in keys if key in metrics}


def nested_metrics(value: Any) -> Mapping[str, Any] | None:
    """A nested metrics entry (`metrics["val"]`, `metrics["self_check"]`): its `"metrics"`
    dict when it wraps one, else itself; None when it is not a mapping."""
    if not isinstance(value, Mapping):
        return None
    inner = value.get("metrics", value)
    return inner if isinstance(inner, Mapping) else None


_CHUNK_ELEMENTS = 1 << 18
"""Scores processed per chunk (samples x classes x points): small enough to stay in cache
(2^18 was the fastest of 2^16 .. 2^22 on a 2-core CPU)."""


def threshold_grid(thresholds: Thresholds = "code") -> np.ndarray:
    """The aIoU thresholds: "code" = linspace(0, 1, 20); "page" = 0, 0.01, ..., 0.99 (float64)."""
    if thresholds == "code":
        return np.linspace(0.0, 1.0, 20)
    if thresholds == "page":
        return np.arange(100) / 100.0
    raise ValueError(f"thresholds must be 'code' or 'page', got {thresholds!r}")


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if type(x).__module__.startswith("torch"):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.ndim != 3:
        raise ValueError(f"{name} must be (S, N, A), got shape {arr.shape}")
    return arr.astype(np.float32, copy=False)


def _float32_at_least(values: np.ndarray) -> np.ndarray:
    """The smallest float32 >= each float64 value, so that p >= v <=> p >= result for float32 p."""
    rounded = values.astype(np.float32)
    low = rounded.astype(np.float64) < values
    rounded[low] = np.nextafter(rounded[low], np.float32(np.inf))
    return rounded


def _ordered_bits(scores: np.ndarray) -> np.ndarray:
    """int64 in [0, 2^32) whose order is the float32 order of `scores` (-0.0 equals +0.0)."""
    bits = (scores + np.float32(0.0)).view(np.int32)  # + 0.0 turns -0.0 into +0.0
    ordered = np.where(bits < 0, bits ^ np.int32(0x7FFFFFFF), bits).astype(np.int64)
    return ordered + (1 << 31)


_ROW_SHIFT = 34
"""Row offsets in the packed keys: keys of row r lie in [r 2^34 - 2^33, r 2^34)."""


def _column_metrics(
    scores: np.ndarray,
    labels: np.ndarray,
    grid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """AP, AUC, aIoU and positive count of each row ("column" of one sample and class).

    Each score is packed with its label into one int64 key, ~((bits << 1) | label) + row 2^34, so a
    row-wise sort orders every row by descending score (ties adjacent, tie groups = equal key >> 1)
    and the flattened array is globally sorted, which lets one `searchsorted` find every row's
    count of points >= each threshold.

    Args:
        scores: (M, N) float32, finite.
        labels: (M, N) bool, the binarised targets.
        grid: (K,) float64 aIoU thresholds.

    Returns:
        ap, auc, aiou (M,) float64 (NaN without positives; AUC also NaN without negatives) and
        positives (M,) int64.
    """
    m, n = scores.shape
    offsets = np.arange(m, dtype=np.int64)[:, None] << _ROW_SHIFT
    keys = np.sort(~((_ordered_bits(scores) << 1) | labels) + offsets, axis=1)
    tp = np.cumsum((keys & 1) == 0, axis=1, dtype=np.int32)  # positives among the top k+1
    positives = tp[:, -1].astype(np.int64)
    group = keys >> 1
    ends = np.empty((m, n), dtype=bool)  # last point of each tie group
    np.not_equal(group[:, :-1], group[:, 1:], out=ends[:, :-1])
    ends[:, -1] = True
    per_row = np.count_nonzero(ends, axis=1)
    starts = np.zeros(m, dtype=np.int64)
    np.cumsum(per_row[:-1], out=starts[1:])
    count_end = np.broadcast_to(np.arange(1, n + 1, dtype=np.int64), (m, n))[ends]
    tp_end = tp[ends].astype(np.int64)
    tp_prev = np.empty_like(tp_end)
    tp_prev[1:] = tp_end[:-1]
    tp_prev[starts] = 0
    count_prev = np.empty_like(count_end)
    count_prev[1:] = count_end[:-1]
    count_prev[starts] = 0
    tp_group = tp_end - tp_prev
    # AP = sum over thresholds (R_k - R_{k-1}) P_k  (sklearn's average_precision_score)
    ap = np.add.reduceat(tp_group * (tp_end / count_end), starts)
    # AUC: each negative counts the positives above it plus half the tied ones (Mann-Whitney);
    # the doubled numerator is an exact integer
    neg_group = (count_end - count_prev) - tp_group
    auc2 = np.add.reduceat(neg_group * (tp_prev + tp_end), starts)
    # aIoU: points >= thr form a prefix of each row; IoU = TP / (P + FP)
    thr_keys = ~(_ordered_bits(_float32_at_least(grid)) << 1)  # label 0 sorts last in its group
    queries = thr_keys[None, :] + offsets
    count = (
        np.searchsorted(keys.reshape(-1), queries.reshape(-1), side="right").reshape(m, -1)
        - np.arange(m, dtype=np.int64)[:, None] * n
    )
    tp_thr = np.where(count > 0, np.take_along_axis(tp, np.maximum(count - 1, 0), axis=1), 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ap = ap / positives
        auc = auc2 / (2.0 * positives * (n - positives))
        aiou = (tp_thr / (positives[:, None] + count - tp_thr)).mean(axis=1)
    none = positives == 0
    ap[none] = np.nan
    aiou[none] = np.nan
    auc[none | (positives == n)] = np.nan
    return ap, auc, aiou, positives


def _nanmean(values: np.ndarray, axis: int) -> np.ndarray:
    """Mean over `axis` ignoring NaN; NaN where nothing is left (no RuntimeWarning)."""
    valid = ~np.isnan(values)
    count = valid.sum(axis=axis)
    total = np.where(valid, values, 0.0).sum(axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def per_sample_metrics(
    scores: Any,
    targets: Any,
    thresholds: Thresholds = "code",
) -> dict[str, np.ndarray]:
    """The per-(sample, class) AP, AUC and aIoU of the benchmark, before any averaging.

    Args:
        scores: (S, N, A) predicted probabilities (NumPy or torch), finite.
        targets: (S, N, A) soft ground truth, binarised at >= 0.5.
        thresholds: the aIoU grid, "code" or "page" (`threshold_grid`).

    Returns:
        {"AP", "AUC", "aIoU"}: (S, A) float64, NaN where undefined; "positives": (S, A) int64;
        "squared_error": (A,) float64, sum over samples and points of (target - score)^2.
    """
    r = _as_numpy(scores, "scores")
    t = _as_numpy(targets, "targets")
    if r.shape != t.shape:
        raise ValueError(f"scores {r.shape} and targets {t.shape} must have the same shape")
    if not np.isfinite(r).all():
        raise ValueError("scores contain NaN or infinite values")
    s, n, a = r.shape
    grid = threshold_grid(thresholds)
    out: dict[str, np.ndarray] = {key: np.full((s, a), np.nan) for key in ("AP", "AUC", "aIoU")}
    out["positives"] = np.zeros((s, a), dtype=np.int64)
    out["squared_error"] = np.zeros(a)
    step = max(1, _CHUNK_ELEMENTS // max(1, n * a))
    for lo in range(0, s, step):
        hi = min(s, lo + step)
        diff = t[lo:hi].astype(np.float64) - r[lo:hi]
        out["squared_error"] += np.einsum("snc,snc->c", diff, diff)
        cols = np.ascontiguousarray(r[lo:hi].transpose(0, 2, 1)).reshape(-1, n)
        lab = np.ascontiguousarray(t[lo:hi].transpose(0, 2, 1) >= 0.5).reshape(-1, n)
        ap, auc, aiou, pos = _column_metrics(cols, lab, grid)
        out["AP"][lo:hi] = ap.reshape(hi - lo, a)
        out["AUC"][lo:hi] = auc.reshape(hi - lo, a)
        out["aIoU"][lo:hi] = aiou.reshape(hi - lo, a)
        out["positives"][lo:hi] = pos.reshape(hi - lo, a)
    return out


def _class_mean(values: np.ndarray) -> float:
    """Plain mean over the classes with a defined value (NaN when none has one)."""
    return float(_nanmean(values, axis=0))


def affordancenet_metrics(
    scores: Any, targets: Any, thresholds: Thresholds = "code", names: Sequence[str] = AFFORDANCES
) -> dict[str, Any]:
    """The benchmark's metrics of `scores` against `targets` (module docstring), as fractions.

    Args:
        scores: (S, N, A) predicted probabilities (NumPy or torch), e.g. sigmoids or the affordance
            columns of a softmax.
        targets: (S, N, A) soft ground truth in [0, 1].
        thresholds: the aIoU threshold grid, "code" (linspace(0, 1, 20), the default) or "page".
        names: the A class names (default: the 18 affordances in canonical order).

    Returns:
        {"per_class": {name: {"AP", "AUC", "aIoU", "MSE", "samples"}}, "mAP", "mAUC", "mIoU",
        "MSE_sum", "MSE_mean", "skipped_classes", "num_classes_evaluated", "thresholds",
        "num_samples"}. "samples" counts the samples in which the class has positives. Undefined
        values are NaN (`to_json` turns them into None): a class without positives anywhere has NaN
        AP, AUC and aIoU and is left out of mAP, mAUC and mIoU; a class whose only positive samples
        are all-positive has NaN AUC and is left out of mAUC alone.
    """
    names = tuple(names)
    r = _as_numpy(scores, "scores")
    s, n, a = r.shape
    if len(names) != a:
        raise ValueError(f"got {len(names)} class names for {a} score columns")
    if s == 0 or n == 0:
        raise ValueError(f"scores {r.shape}: need at least one sample and one point")
    per = per_sample_metrics(r, targets, thresholds)
    mse = per["squared_error"] / (s * n)
    present = (per["positives"] > 0).sum(axis=0)
    ap_c = _nanmean(per["AP"], axis=0)
    auc_c = _nanmean(per["AUC"], axis=0)
    iou_c = _nanmean(per["aIoU"], axis=0)
    per_class = {
        name: {
            "AP": float(ap_c[c]),
            "AUC": float(auc_c[c]),
            "aIoU": float(iou_c[c]),
            "MSE": float(mse[c]),
            "samples": int(present[c]),
        }
        for c, name in enumerate(names)
    }
    return {
        "per_class": per_class,
        "mAP": _class_mean(ap_c),
        "mAUC": _class_mean(auc_c),
        "mIoU": _class_mean(iou_c),
        "MSE_sum": float(mse.sum()),
        "MSE_mean": float(mse.mean()),
        "skipped_classes": [name for c, name in enumerate(names) if present[c] == 0],
        "num_classes_evaluated": int((present > 0).sum()),
        "thresholds": thresholds,
        "num_samples": int(s),
    }


def multiclass_no_label_metrics(
    probs19: Any,
    labels: Any,
    thresholds: Thresholds = "code",
) -> dict[str, Any]:
    """The paper's No Label row: AP, AUC, aIoU and MSE of the No Label probability.

    Its target is 1 where the multi-class target is No Label (no affordance reaches 0.5), else 0.

    Args:
        probs19: (S, N, 19) softmax probabilities of the multi-class model.
        labels: (S, N, 18) soft affordance labels.

    Returns:
        {"AP", "AUC", "aIoU", "MSE", "samples"} as in `affordancenet_metrics`' per-class entries.
    """
    from xpoint.data.transforms import multiclass_targets

    p = _as_numpy(probs19, "probs19")
    y = _as_numpy(labels, "labels")
    if p.shape[-1] != NUM_AFFORDANCES + 1 or y.shape != (*p.shape[:2], NUM_AFFORDANCES):
        raise ValueError(f"probs19 {p.shape} must be (S, N, 19) and labels {y.shape} (S, N, 18)")
    target = (multiclass_targets(y) == NO_LABEL_INDEX).astype(np.float32)[..., None]
    result = affordancenet_metrics(p[..., NO_LABEL_INDEX:], target, thresholds, names=(NO_LABEL,))
    return result["per_class"][NO_LABEL]


def with_no_label_averages(metrics: dict[str, Any], no_label: dict[str, Any]) -> dict[str, float]:
    """The paper's "Average" row: the mean of its 19 rows (18 affordances and No Label).

    That arithmetic reproduces the paper's 18.6/21.5 mIoU, 46.5/50.9 mAP and 79.9/83.1 mAUC
    exactly; `affordancenet_metrics`' mIoU / mAP / mAUC average the 18 affordances. Classes with
    an undefined (NaN) value are left out, as there.

    Returns:
        {"mIoU_19", "mAP_19", "mAUC_19", "MSE_mean_19"} (fractions).
    """
    rows = [*metrics["per_class"].values(), no_label]
    out = {}
    for key, name in (
        ("aIoU", "mIoU_19"),
        ("AP", "mAP_19"),
        ("AUC", "mAUC_19"),
        ("MSE", "MSE_mean_19"),
    ):
        values = np.asarray([_nan(row.get(key)) for row in rows], dtype=np.float64)
        out[name] = _class_mean(values)
    return out


def _nan(value: Any) -> float:
    return math.nan if value is None else float(value)


def to_json(metrics: Any) -> Any:
    """A copy of a JSON-like structure that strict JSON accepts (`allow_nan=False`): NaN and
    infinities become None, NumPy scalars and arrays Python numbers and lists, tuples lists,
    paths strings, mapping keys strings.

    The one JSON sanitiser: metrics, audits (`xpoint.explain.audit`) and the reports' JSON
    (`xpoint.reports.viewer.nan_to_none`) use it.
    """
    if isinstance(metrics, dict):
        return {str(k): to_json(v) for k, v in metrics.items()}
    if isinstance(metrics, (list, tuple)):
        return [to_json(v) for v in metrics]
    if isinstance(metrics, np.ndarray):
        return to_json(metrics.tolist())
    if isinstance(metrics, np.generic):
        metrics = metrics.item()
    if isinstance(metrics, float) and not math.isfinite(metrics):
        return None
    if isinstance(metrics, PurePath):
        return str(metrics)
    return metrics
