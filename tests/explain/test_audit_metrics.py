"""Each audit metric against hand-built cases with known answers; fast code against slow oracles."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import nn

from xpoint.affordances import AFFORDANCES
from xpoint.explain.audit import (
    TopKShapes,
    activation_energy,
    anchor_duplicate_pairs,
    class_masks,
    class_specificity,
    consistency_scores,
    curve_area,
    deletion_insertion,
    duplicate_clusters,
    effective_support,
    evidence_scores,
    jaccard,
    part_purity,
    prototype_purity,
    source_duplicate_pairs,
    summarise_curves,
    support_fractions,
    support_indices,
    support_mask,
    support_purity,
    support_size,
    suppression_drops,
    win_counts,
)
from xpoint.explain.audit.redundancy import dead_prototypes, own_class_wins
from xpoint.explain.audit.stability import eligible, jitter, resample, rotation

# --- support sets ------------------------------------------------------------------------------


def test_support_size_is_five_percent_rounded() -> None:
    assert support_size(2048, 0.05) == 102
    assert support_size(128, 0.05) == 6
    assert support_size(10, 0.01) == 1  # never empty
    with pytest.raises(ValueError):
        support_size(100, 0.0)
    with pytest.raises(ValueError):
        support_size(100, 1.5)


def test_support_indices_breaks_ties_towards_lower_index() -> None:
    act = torch.tensor([[0.5], [0.9], [0.5], [0.9], [0.1]])  # (N=5, P=1)
    assert support_indices(act, 3)[0].tolist() == [1, 3, 0]


def test_support_indices_match_a_slow_reference() -> None:
    gen = torch.Generator().manual_seed(0)
    act = torch.rand(3, 40, 5, generator=gen, dtype=torch.float64)
    act[0, :10, 0] = 0.25  # ties
    k = 7
    fast = support_indices(act, k)
    for b in range(3):
        for j in range(5):
            ref = sorted(range(40), key=lambda i: (-float(act[b, i, j]), i))[:k]
            assert fast[b, j].tolist() == ref
    mask = support_mask(act, k)
    assert mask.shape == (3, 5, 40) and mask.sum(-1).eq(k).all()


def test_class_masks_multiclass_uses_the_no_label_rule() -> None:
    labels = torch.zeros(4, 18)
    labels[0, 0] = 0.9
    labels[1, 0], labels[1, 3] = 0.6, 0.8  # two affordances: the larger wins
    labels[2, 5] = 0.4  # below 0.5: No Label
    mc = class_masks(labels, multiclass=True)
    assert mc.shape == (4, 19)
    assert mc[0, 0] and mc[1, 3] and not mc[1, 0] and mc[2, 18] and mc[3, 18]
    ml = class_masks(labels, multiclass=False)
    assert ml.shape == (4, 18)
    assert ml[1, 0] and ml[1, 3] and not ml[2].any()


def test_support_fractions_match_support_purity_oracle() -> None:
    rng = np.random.default_rng(1)
    act = torch.as_tensor(rng.random((2, 30, 4)))
    masks = torch.as_tensor(rng.random((2, 30, 3)) > 0.6)
    sup = support_indices(act, 5)
    fast = support_fractions(sup, masks)
    for b in range(2):
        for j in range(4):
            for c in range(3):
                ref = support_purity(sup[b, j].numpy(), masks[b, :, c].numpy())
                assert fast[b, j, c].item() == pytest.approx(ref)


# --- purity ------------------------------------------------------------------------------------


def _line_shape(n: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """Points 0..n-1; grasp on the first half, contain on the second half."""
    masks = torch.zeros(n, 2, dtype=torch.bool)
    masks[: n // 2, 0] = True
    masks[n // 2 :, 1] = True
    return torch.arange(n, dtype=torch.float64), masks


def test_purity_is_one_when_the_support_lies_in_its_affordance() -> None:
    _, masks = _line_shape()
    act = torch.zeros(20, 1, dtype=torch.float64)
    act[:4, 0] = torch.tensor([4.0, 3.0, 2.0, 1.0])  # support = points 0..3, all grasp
    frac = support_fractions(support_indices(act, 4), masks)  # (1, 2)
    purity, best, best_purity = prototype_purity(frac.numpy()[None, 0], cls=0)
    assert (purity, best, best_purity) == (1.0, 0, 1.0)


def test_purity_is_half_when_half_of_the_support_is_in() -> None:
    _, masks = _line_shape()
    act = torch.zeros(20, 1, dtype=torch.float64)
    act[8:12, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0])  # points 8, 9 grasp; 10, 11 contain
    frac = support_fractions(support_indices(act, 4), masks)
    purity, best, best_purity = prototype_purity(frac.numpy()[None, 0], cls=0)
    assert purity == 0.5 and best_purity == 0.5 and best == 0


def test_purity_averages_over_top_shapes_and_finds_the_best_affordance() -> None:
    # shape 1: all in class 1; shape 2: 3/4 in class 1; prototype labelled class 0
    frac = np.array([[0.0, 1.0], [0.25, 0.75], [0.9, 0.1]])
    valid = np.array([True, True, False])  # the third row is padding
    purity, best, best_purity = prototype_purity(frac, cls=0, valid=valid)
    assert purity == pytest.approx(0.125)
    assert best == 1 and best_purity == pytest.approx(0.875)
    assert math.isnan(prototype_purity(frac, 0, valid=np.zeros(3, bool))[0])


def test_part_purity_takes_the_best_part_across_shapes() -> None:
    parts = np.array([[3, 3, 3, 1], [3, 3, 2, 2]])  # part 3: 3/4 then 2/4 -> mean 0.625
    assert part_purity(parts) == pytest.approx(0.625)
    assert part_purity(np.array([[3, 3, -1, -1]])) == pytest.approx(0.5)  # unknown is off-part
    assert math.isnan(part_purity(np.full((2, 4), -1)))


def test_effective_support_detects_a_prototype_that_fires_on_one_point() -> None:
    act = torch.zeros(50, 2, dtype=torch.float64)
    act[17, 0] = 3.0  # the paper's "cut" case: one point
    act[:, 1] = 0.2  # uniform
    eff = effective_support(act)
    assert eff[0].item() == pytest.approx(1.0)
    assert eff[1].item() == pytest.approx(50.0)


def test_activation_energy_is_the_share_of_activation_inside_the_region() -> None:
    act = torch.tensor([[1.0], [3.0], [0.0], [4.0]], dtype=torch.float64)
    masks = torch.tensor([[True], [True], [False], [False]])
    assert activation_energy(act, masks)[0, 0].item() == pytest.approx(0.5)


# --- top-K shapes ------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 3, 7])
def test_topk_shapes_is_batch_independent_and_exact(batch: int) -> None:
    rng = np.random.default_rng(2)
    s, p, k = 20, 4, 5
    scores = np.round(rng.random((s, p)), 1)  # many ties
    payload = rng.random((s, p, 3))
    tracker = TopKShapes(p, k)
    for start in range(0, s, batch):
        stop = min(s, start + batch)
        tracker.update(scores[start:stop], np.arange(start, stop), {"x": payload[start:stop]})
    for j in range(p):
        ref = sorted(range(s), key=lambda i: (-scores[i, j], i))[:k]
        assert tracker.indices[j].tolist() == ref
        np.testing.assert_array_equal(tracker.payload["x"][j], payload[ref, j])
    assert tracker.valid.all()


def test_topk_shapes_pads_when_fewer_shapes_are_seen() -> None:
    tracker = TopKShapes(2, 4)
    tracker.update(np.array([[1.0, 2.0], [3.0, 0.5]]), np.array([0, 1]), {})
    assert tracker.valid.sum(axis=1).tolist() == [2, 2]
    assert tracker.indices[0].tolist() == [1, 0]


# --- specificity -------------------------------------------------------------------------------


def test_class_specificity_of_hand_built_weights() -> None:
    w = np.array(
        [[2.0, -1.0, 0.5, 0.0], [-1.0, 3.0, 1.5, 0.0], [1.0, 0.0, -2.0, 0.0]]
    )  # (C=3, P=4)
    out = class_specificity(w, np.array([0, 0, -1, 1]))
    assert out["specificity"][0] == pytest.approx(2.0 / 4.0)
    assert out["specificity"][1] == pytest.approx(-1.0 / 4.0)  # votes against its own class
    assert out["weight_argmax_ok"][0] is True and out["weight_argmax_ok"][1] is False
    assert out["assigned_class"][2] == 1  # shared: the largest weight
    assert out["specificity"][2] == pytest.approx(1.5 / 4.0)
    assert out["weight_argmax_ok"][2] is None
    assert math.isnan(out["specificity"][3])  # an all-zero column


# --- consistency and stability -----------------------------------------------------------------


def test_consistency_counts_eligible_shapes_only() -> None:
    ind = np.array([[1, 0], [1, 1], [0, 1], [1, 1], [1, 0]], dtype=bool)  # (S=5, P=2)
    elig = np.array([[1, 1], [1, 1], [0, 1], [1, 0], [1, 0]], dtype=bool)
    score, flag = consistency_scores(ind, elig)
    assert score.tolist() == [1.0, pytest.approx(2 / 3)]
    assert flag.tolist() == [True, False]
    score, flag = consistency_scores(ind[:, :1], np.zeros((5, 1), bool))
    assert math.isnan(score[0]) and not flag[0]


def test_eligible_needs_half_a_support_of_positive_points() -> None:
    assert eligible(np.array([2, 3, 4]), 6).tolist() == [False, True, True]


def test_jaccard_of_hand_built_masks() -> None:
    a = torch.tensor([[1, 1, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    b = torch.tensor([[0, 1, 1, 0], [0, 0, 0, 0]], dtype=torch.bool)
    assert jaccard(a, b).tolist() == [pytest.approx(1 / 3), 1.0]


def test_perturbations_are_seeded_and_index_matched() -> None:
    pts = np.random.default_rng(3).normal(size=(200, 3)).astype(np.float32)
    moved, idx = jitter(pts, np.random.default_rng(0))
    assert np.abs(moved - pts).max() <= 0.05 + 1e-6 and (idx == np.arange(200)).all()
    again, _ = jitter(pts, np.random.default_rng(0))
    np.testing.assert_array_equal(moved, again)
    rot, _ = rotation(pts, np.random.default_rng(0))
    np.testing.assert_allclose(rot[:, 1], pts[:, 1], atol=1e-6)  # about the up axis y
    cos = (rot[:, [0, 2]] * pts[:, [0, 2]]).sum(1) / (np.linalg.norm(pts[:, [0, 2]], axis=1) ** 2)
    np.testing.assert_allclose(cos, math.cos(math.radians(10)), atol=1e-5)
    sub, pick = resample(pts, np.random.default_rng(0))
    assert sub.shape == (150, 3) and len(set(pick.tolist())) == 150
    np.testing.assert_array_equal(sub, pts[pick])


# --- duplicates and dead prototypes ------------------------------------------------------------


def test_anchor_duplicates_need_close_anchor_mu_and_sigma() -> None:
    anchors = np.array([[1.0, 0.0], [0.999, 0.02], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    mu = np.array([0.95, 0.96, 0.5, 0.95, 0.95])
    sigma = np.array([0.1, 0.105, 0.1, 0.1, 0.2])
    # 0~1: all close; 0~2: mu differs; 3: other direction; 4: sigma differs (log 2 > 0.1)
    assert anchor_duplicate_pairs(anchors, mu, sigma) == [(0, 1)]
    assert anchor_duplicate_pairs(anchors, mu, sigma, mu_tol=0.5) == [(0, 1), (0, 2), (1, 2)]
    assert (
        anchor_duplicate_pairs(
            anchors, mu, sigma, prototype_class=np.array([0, 1, 0, 0, 0]), within_class=True
        )
        == []
    )


def test_source_duplicates_from_a_projection_record() -> None:
    projection = {
        "prototypes": [
            {"prototype": 0, "shape_id": "mug_1", "point_index": 7},
            {"prototype": 1, "shape_id": "mug_2", "point_index": 7},
            {"prototype": 2, "shape_id": "mug_1", "point_index": 7},
            {"prototype": 3, "shape_id": "mug_1", "point_index": 7},
        ]
    }
    assert source_duplicate_pairs(projection) == [(0, 2), (0, 3), (2, 3)]
    assert source_duplicate_pairs(None) == []


def test_duplicate_clusters_are_connected_components() -> None:
    duplicate_of, clusters = duplicate_clusters(6, [(1, 4), (4, 5), (2, 3)])
    assert clusters == [[1, 4, 5], [2, 3]]
    assert duplicate_of.tolist() == [-1, -1, -1, 2, 1, 1]


def test_win_counts_find_dead_prototypes() -> None:
    act = torch.tensor(
        [[[0.9, 0.1, 0.0], [0.2, 0.8, 0.0]], [[0.5, 0.5, 0.4], [0.1, 0.3, 0.2]]]
    )  # (B=2, N=2, P=3); tie -> lower j
    assert win_counts(act).tolist() == [2, 2, 0]


# --- faithfulness ------------------------------------------------------------------------------


class _Out(NamedTuple):
    logits: torch.Tensor
    activations: torch.Tensor


class _Head(nn.Module):
    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias)


class PointwiseModel(nn.Module):
    """A multi-label model with known evidence: prototype 0 fires 1 + x and prototype 1 fires
    1 - x of each point's own x coordinate (no context; `swap` exchanges them), and a fixed
    linear head."""

    task = "multilabel"
    class_names = AFFORDANCES

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, swap: bool = False) -> None:
        super().__init__()
        self.head = _Head(weight, bias)
        self.sign = -1.0 if swap else 1.0
        self.sizes: list[int] = []

    def activations(self, xyz: torch.Tensor) -> torch.Tensor:
        x = self.sign * xyz[..., 0:1]
        return torch.cat([1.0 + x, 1.0 - x], dim=-1)

    def forward(self, xyz: torch.Tensor) -> _Out:
        self.sizes.append(int(xyz.shape[1]))
        act = self.activations(xyz)
        return _Out(act @ self.head.weight.T + self.head.bias, act)

    def affordance_probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(logits)


def _head(w00: float, w01: float, b0: float) -> tuple[torch.Tensor, torch.Tensor]:
    weight = torch.zeros(18, 2, dtype=torch.float64)
    weight[0, 0], weight[0, 1] = w00, w01
    bias = torch.zeros(18, dtype=torch.float64)
    bias[0] = b0
    return weight, bias


def _line(n: int = 40) -> torch.Tensor:
    x = torch.linspace(-1, 1, n, dtype=torch.float64)
    zero = torch.zeros(n, dtype=torch.float64)
    return torch.stack([x, zero, zero], dim=-1)


def test_deletion_curve_of_a_model_with_known_evidence() -> None:
    weight, bias = _head(4.0, 0.0, -4.0)  # logit_grasp = 4 x: prob rises with x = evidence
    model = PointwiseModel(weight, bias)
    points = _line()
    x = points[:, 0].numpy()
    covered = x >= 0
    ev = evidence_scores(model.activations(points), weight, np.array([0, 1]), 0).numpy()
    np.testing.assert_allclose(ev, 4 * (1 + x))
    curves = deletion_insertion(model, points, covered, ev, 0, np.random.default_rng(5))
    # oracle: pointwise model, so deleting points changes no other point's probability
    u = np.nonzero(covered)[0]
    prob = 1 / (1 + np.exp(-4 * x))
    by_evidence = u[np.argsort(-ev[u], kind="stable")]
    rnd = u[np.random.default_rng(5).permutation(u.size)]
    for ti, t in enumerate([i / 10 for i in range(10)]):
        cut = int(math.floor(t * u.size + 1e-9))
        assert curves["deletion"]["evidence"][ti] == pytest.approx(prob[by_evidence[cut:]].mean())
        assert curves["deletion"]["random"][ti] == pytest.approx(prob[rnd[cut:]].mean())
    for ti, t in enumerate([i / 10 for i in range(1, 11)]):
        cut = int(math.ceil(t * u.size - 1e-9))
        assert curves["insertion"]["evidence"][ti] == pytest.approx(prob[by_evidence[:cut]].mean())
    # the model was re-run on the remaining points only, N - floor(t |U|) of them; deletion at t
    # and insertion at 1 - t keep as many points and share a forward pass: 10 passes in all
    assert sorted(model.sizes) == sorted(40 - (i * u.size) // 10 for i in range(10))
    summary = summarise_curves([curves])
    assert summary["deletion"]["area"] > 0.05 and summary["insertion"]["area"] > 0.05


def test_deletion_area_is_negative_when_the_evidence_points_the_wrong_way() -> None:
    # prototype 0 (grasp) = 1 - x, prototype 1 (lift) = 1 + x; logit_grasp = 1 (1 - x) +
    # 3 (1 + x) - 4 = 2 x, so grasp's own evidence is highest where its probability is lowest.
    weight, bias = _head(1.0, 3.0, -4.0)
    model = PointwiseModel(weight, bias, swap=True)
    points = _line()
    covered = points[:, 0].numpy() >= 0
    ev = evidence_scores(model.activations(points), weight, np.array([0, 1]), 0).numpy()
    curves = deletion_insertion(
        model, points, covered, ev, 0, np.random.default_rng(0), num_random=4
    )
    summary = summarise_curves([curves])
    assert summary["deletion"]["area"] < -0.05 and summary["insertion"]["area"] < -0.05


def test_evidence_by_activation_takes_the_top_prototype_of_the_class() -> None:
    act = torch.tensor([[0.2, 0.9, 0.5], [0.7, 0.1, 0.3]])
    w = torch.ones(2, 3)
    ev = evidence_scores(act, w, np.array([0, 0, 1]), 0, mode="activation")
    assert ev.tolist() == [pytest.approx(0.9), pytest.approx(0.7)]
    assert evidence_scores(act, w, np.array([1, 1, 1]), 0).eq(0).all()


def test_curve_area_is_the_mean_height() -> None:
    assert curve_area([0.0, 0.5, 1.0], np.array([1.0, 1.0, 1.0])) == pytest.approx(1.0)
    assert curve_area([0.0, 1.0], np.array([0.0, 1.0])) == pytest.approx(0.5)
    assert math.isnan(curve_area([0.0, 1.0], np.array([np.nan, 1.0])))


def test_suppression_matches_rerunning_the_head_with_a_zeroed_column() -> None:
    gen = torch.Generator().manual_seed(4)
    s, n, p = 3, 30, 4
    act = torch.rand(s, n, p, generator=gen, dtype=torch.float64)
    weight = torch.randn(18, p, generator=gen, dtype=torch.float64)
    weight[:, 3] = 0.0  # a prototype with no say: suppressing it changes nothing
    bias = torch.randn(18, generator=gen, dtype=torch.float64)
    logits = act @ weight.T + bias
    labels = (torch.rand(s, n, 18, generator=gen) > 0.7).float()
    seen: list[np.ndarray] = []

    def metrics(scores: np.ndarray, targets: np.ndarray) -> dict:
        seen.append(scores)
        mean = float(scores[..., 0].mean())
        return {
            "mIoU": mean,
            "mAP": 2 * mean,
            "per_class": {a: {"aIoU": mean, "AP": mean} for a in AFFORDANCES},
        }

    out = suppression_drops(
        act, logits, weight, labels, np.array([0, 1, 2, 18]), torch.sigmoid, metrics
    )
    for j in range(p):
        w_j = weight.clone()
        w_j[:, j] = 0
        ref = torch.sigmoid(act @ w_j.T + bias).numpy()
        np.testing.assert_allclose(seen[j + 1], ref, rtol=1e-12)
        expected = float(seen[0][..., 0].mean() - ref[..., 0].mean())
        assert out["drop_mIoU"][j] == pytest.approx(expected)
    assert out["drop_mIoU"][3] == 0.0 and math.isnan(out["drop_class_aIoU"][3])  # No Label


def test_suppression_with_the_benchmark_metrics_drops_for_a_useful_prototype() -> None:
    # grasp is exactly where prototype 0 fires: removing it must hurt grasp's IoU
    n = 50
    x = torch.linspace(-1, 1, n, dtype=torch.float64)
    act = torch.stack([(x > 0).double(), torch.full_like(x, 0.5)], -1)[None]  # (1, N, 2)
    weight = torch.zeros(18, 2, dtype=torch.float64)
    weight[0, 0] = 8.0
    bias = torch.full((18,), -4.0, dtype=torch.float64)
    labels = torch.zeros(1, n, 18)
    labels[0, :, 0] = (x > 0).float()
    out = suppression_drops(
        act, act @ weight.T + bias, weight, labels, np.array([0, 1]), torch.sigmoid
    )
    assert out["drop_class_aIoU"][0] > 0.3
    assert out["drop_mIoU"][1] == pytest.approx(0.0)


@pytest.mark.parametrize("k", [1, 3, 26, 63, 64])
def test_support_indices_equal_the_stable_sort(k: int) -> None:
    gen = torch.Generator().manual_seed(k)
    act = torch.randint(0, 6, (4, 64, 9), generator=gen).to(torch.float32)  # many ties
    act[1] = torch.rand(64, 9, generator=gen)
    act[2, :, 3] = 0.0  # all tied
    act[2, ::2, 4] = -0.0  # equal to 0.0
    act[3, :5, 0] = float("nan")  # first, as torch's sort puts them
    act[3, :, 1] = -torch.rand(64, generator=gen)
    ref = torch.sort(act.transpose(-1, -2), dim=-1, descending=True, stable=True).indices[..., :k]
    assert torch.equal(support_indices(act, k), ref)
    assert torch.equal(support_indices(act[0], k), ref[0])  # unbatched (N, P)
    ref64 = support_indices(act.to(torch.float64), k)  # float64: torch's sort itself
    assert torch.equal(ref64, ref)


def test_own_class_wins_count_only_wins_on_the_winners_class() -> None:
    gen = torch.Generator().manual_seed(0)
    act = torch.rand(3, 40, 5, generator=gen)
    masks = torch.nn.functional.one_hot(torch.randint(0, 4, (3, 40), generator=gen), 4).bool()
    classes = torch.tensor([0, 0, 1, 2, 3])
    wins, points = own_class_wins(act, masks, classes)
    slow = [0] * 5
    for b in range(3):
        for n in range(40):
            j = int(act[b, n].argmax())
            slow[j] += int(masks[b, n, int(classes[j])])
    assert wins.tolist() == slow
    assert points.tolist() == masks.sum((0, 1)).tolist()


def test_dead_is_a_share_of_the_class_so_more_shapes_do_not_revive_it() -> None:
    classes = np.array([0, 0, 1])
    # prototype 1 wins 5 of its class's 1000 points (0.5 %): dead at any audit size
    share, dead = dead_prototypes(np.array([995, 5, 0]), np.array([1000, 0]), classes)
    assert dead.tolist() == [False, True, False]  # class 1 absent: not called dead
    assert math.isnan(share[2]) and share[1] == 0.005
    share10, dead10 = dead_prototypes(np.array([9950, 50, 0]), np.array([10000, 0]), classes)
    assert dead10.tolist() == dead.tolist() and np.allclose(share10[:2], share[:2])
