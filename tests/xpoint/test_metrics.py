"""The benchmark metrics against a slow scikit-learn loop written like the official eval loop."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from xpoint.affordances import AFFORDANCES, NO_LABEL_INDEX
from xpoint.metrics import (
    affordancenet_metrics,
    multiclass_no_label_metrics,
    per_sample_metrics,
    threshold_grid,
    to_json,
)


def _reference_metrics(scores: np.ndarray, targets: np.ndarray, grid: np.ndarray) -> dict:
    """The official evaluation loop, sample by sample and class by class, with scikit-learn."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    r = scores.astype(np.float32)
    t = targets.astype(np.float32)
    s, n, a = r.shape
    ap = np.full((s, a), np.nan)
    auc = np.full((s, a), np.nan)
    iou = np.full((s, a), np.nan)
    tb = (t >= 0.5).astype(int)
    for i in range(s):
        for c in range(a):
            truth, pred = tb[i, :, c], r[i, :, c]
            if truth.sum() == 0:
                continue
            ap[i, c] = average_precision_score(truth, pred)
            if truth.sum() < n:  # sklearn cannot score a sample without negatives
                auc[i, c] = roc_auc_score(truth, pred)
            ious = []
            for thr in grid:
                hit = pred >= thr
                ious.append(np.sum(hit & (truth == 1)) / np.sum(hit | (truth == 1)))
            iou[i, c] = np.mean(ious)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of all-NaN columns
        per_class = {
            key: np.nanmean(v, axis=0) for key, v in (("AP", ap), ("AUC", auc), ("aIoU", iou))
        }
        summary = {f"m{key}": np.nanmean(per_class[key]) for key in ("AP", "AUC")}
        summary["mIoU"] = np.nanmean(per_class["aIoU"])
    mse = ((t.astype(np.float64) - r) ** 2).sum(axis=(0, 1)) / (s * n)
    return {"AP": ap, "AUC": auc, "aIoU": iou, "per_class": per_class, "MSE": mse, **summary}


def _data(
    seed: int,
    s: int = 9,
    n: int = 150,
    quantise: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    scores = rng.random((s, n, 18)).astype(np.float32)
    if quantise is not None:  # many exactly tied scores
        scores = (np.round(scores * quantise) / quantise).astype(np.float32)
    # scores equal to the thresholds of the "code" and the "page" grids
    scores[:, :, 7] = np.float32(np.linspace(0, 1, 20))[rng.integers(0, 20, (s, n))]
    scores[:, :, 8] = (rng.integers(0, 100, (s, n)) / 100.0).astype(np.float32)
    targets = (rng.random((s, n, 18)) ** 3).astype(np.float32)  # soft, ~20 % >= 0.5
    targets[:, :, 4] = 0.3  # layable: no positives anywhere
    targets[0, :, 2] = 0.75  # an all-positive sample
    targets[1:, :, 2] = np.where(targets[1:, :, 2] >= 0.5, 0.4, targets[1:, :, 2])
    targets[0, :, 1] = 1.0  # contain: all-positive in sample 0, ordinary elsewhere
    if s >= 4:
        targets[3, :, 6] = 0.1  # support absent from one sample
        targets[2, :, 9] = 0.0
        targets[2, 17, 9] = 0.5  # move: a single positive, exactly at the binarisation threshold
    return scores, targets


def _assert_matches(ours: dict, reference: dict, names: tuple[str, ...] = AFFORDANCES) -> None:
    for c, name in enumerate(names):
        for key in ("AP", "AUC", "aIoU"):
            expected = reference["per_class"][key][c]
            got = ours["per_class"][name][key]
            if math.isnan(expected):
                assert math.isnan(got), (name, key)
            else:
                assert got == pytest.approx(expected, abs=1e-12), (name, key)
        assert ours["per_class"][name]["MSE"] == pytest.approx(reference["MSE"][c], rel=1e-9)
    for key in ("mAP", "mAUC", "mIoU"):
        assert ours[key] == pytest.approx(reference[key], abs=1e-12), key
    assert ours["MSE_sum"] == pytest.approx(reference["MSE"].sum(), rel=1e-9)
    assert ours["MSE_mean"] == pytest.approx(reference["MSE"].mean(), rel=1e-9)


@pytest.mark.parametrize("quantise", [None, 4, 10])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_sklearn_reference(seed: int, quantise: int | None) -> None:
    scores, targets = _data(seed, quantise=quantise)
    ours = affordancenet_metrics(scores, targets)
    reference = _reference_metrics(scores, targets, threshold_grid("code"))
    _assert_matches(ours, reference)
    per = per_sample_metrics(scores, targets)
    for key in ("AP", "AUC", "aIoU"):
        np.testing.assert_allclose(per[key], reference[key], atol=1e-12, equal_nan=True)
    assert ours["skipped_classes"] == ["layable"]
    assert ours["num_classes_evaluated"] == 17
    assert math.isnan(ours["per_class"]["layable"]["AP"])
    # lift is positive only in its all-positive sample: AP and aIoU defined, AUC undefined
    assert ours["per_class"]["lift"]["AP"] == 1.0
    assert math.isnan(ours["per_class"]["lift"]["AUC"])
    assert ours["per_class"]["support"]["samples"] == 8
    assert ours["num_samples"] == 9 and ours["thresholds"] == "code"


def test_page_thresholds() -> None:
    scores, targets = _data(3)
    ours = affordancenet_metrics(scores, targets, thresholds="page")
    grid = np.arange(100) / 100.0
    _assert_matches(ours, _reference_metrics(scores, targets, grid))
    assert ours["thresholds"] == "page"
    assert ours["mIoU"] != affordancenet_metrics(scores, targets)["mIoU"]
    assert threshold_grid("code").size == 20 and threshold_grid("page").size == 100
    with pytest.raises(ValueError):
        threshold_grid("paper")  # type: ignore[arg-type]


def test_chunking_and_torch_input_give_the_same_numbers(monkeypatch: pytest.MonkeyPatch) -> None:
    import xpoint.metrics as metrics

    scores, targets = _data(4, s=13, n=64, quantise=8)
    whole = affordancenet_metrics(torch.from_numpy(scores), torch.from_numpy(targets))
    monkeypatch.setattr(metrics, "_CHUNK_ELEMENTS", 64 * 18 * 2)  # 2 samples per chunk
    chunked = affordancenet_metrics(scores.astype(np.float64), targets)
    for name in AFFORDANCES:  # AP, AUC, aIoU are per sample: bit-identical; MSE sums reorder
        a, b = whole["per_class"][name], chunked["per_class"][name]
        assert json.dumps(
            to_json({k: a[k] for k in ("AP", "AUC", "aIoU", "samples")})
        ) == json.dumps(to_json({k: b[k] for k in ("AP", "AUC", "aIoU", "samples")}))
        assert a["MSE"] == pytest.approx(b["MSE"], rel=1e-12)
    assert whole["mAP"] == chunked["mAP"] and whole["mIoU"] == chunked["mIoU"]


def test_negative_scores_and_signed_zeros() -> None:
    """Scores are not probabilities here: the key packing must order negatives and -0.0 == +0.0."""
    rng = np.random.default_rng(5)
    scores = np.round(rng.normal(size=(4, 80, 18)), 1).astype(np.float32)
    scores[0, :40, 0] = -0.0
    scores[0, 40:, 0] = 0.0
    targets = (rng.random((4, 80, 18)) < 0.3).astype(np.float32)
    ours = affordancenet_metrics(scores, targets)
    _assert_matches(ours, _reference_metrics(scores, targets, threshold_grid("code")))
    assert ours["per_class"]["grasp"]["AUC"] is not None


def test_known_values() -> None:
    """A case small enough to do by hand: one sample, 4 points, one class."""
    scores = np.array([0.9, 0.8, 0.8, 0.1], dtype=np.float32).reshape(1, 4, 1)
    targets = np.array([1.0, 0.0, 1.0, 0.0], dtype=np.float32).reshape(1, 4, 1)
    out = affordancenet_metrics(scores, targets, names=("x",))["per_class"]["x"]
    # thresholds 0.9 -> P=1 R=.5; 0.8 (tie group of 2) -> P=2/3 R=1  => AP = .5*1 + .5*2/3
    assert out["AP"] == pytest.approx(0.5 + 0.5 * 2 / 3)
    # pairs (pos, neg): (0.9,0.8) 1, (0.9,0.1) 1, (0.8,0.8) 1/2, (0.8,0.1) 1  => 3.5 / 4
    assert out["AUC"] == pytest.approx(3.5 / 4)
    # IoU at thr in linspace(0,1,20): p>=thr is {all} for thr<=.1, {0,1,2} for thr<=.8,
    # {0} for thr<=.9, {} above: IoU 2/4, 2/3, 1/2, 0
    grid = np.linspace(0, 1, 20)
    ious = np.select(
        [grid <= np.float32(0.1), grid <= np.float32(0.8), grid <= np.float32(0.9)],
        [2 / 4, 2 / 3, 1 / 2],
        0.0,
    )
    assert out["aIoU"] == pytest.approx(ious.mean())
    assert out["MSE"] == pytest.approx((0.1**2 + 0.8**2 + 0.2**2 + 0.1**2) / 4, rel=1e-6)


def test_to_json_replaces_nan() -> None:
    scores, targets = _data(6, s=3, n=40)
    out = to_json(affordancenet_metrics(scores, targets))
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text)["per_class"]["layable"]["AP"] is None


def test_invalid_inputs() -> None:
    scores, targets = _data(7, s=2, n=10)
    with pytest.raises(ValueError, match="same shape"):
        affordancenet_metrics(scores, targets[:, :5])
    with pytest.raises(ValueError, match=r"\(S, N, A\)"):
        affordancenet_metrics(scores[0], targets[0])
    bad = scores.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        affordancenet_metrics(bad, targets)
    with pytest.raises(ValueError, match="names"):
        affordancenet_metrics(scores, targets, names=("a", "b"))


def test_no_label_row() -> None:
    rng = np.random.default_rng(8)
    logits = rng.normal(size=(5, 60, 19))
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    labels = (rng.random((5, 60, 18)) ** 4).astype(np.float32)
    row = multiclass_no_label_metrics(probs, labels)
    target = (labels.max(-1) < 0.5).astype(np.float32)[..., None]
    reference = _reference_metrics(probs[..., NO_LABEL_INDEX:], target, threshold_grid("code"))
    assert row["AP"] == pytest.approx(reference["per_class"]["AP"][0], abs=1e-12)
    assert row["AUC"] == pytest.approx(reference["per_class"]["AUC"][0], abs=1e-12)
    assert row["aIoU"] == pytest.approx(reference["per_class"]["aIoU"][0], abs=1e-12)
    assert row["MSE"] == pytest.approx(reference["MSE"][0], rel=1e-9)
    assert row["samples"] == 5
    with pytest.raises(ValueError):
        multiclass_no_label_metrics(probs[..., :18], labels)
