"""The pure push: candidates scored by the audit's purity on whole training shapes."""

from __future__ import annotations

import math

import numpy as np
import torch

from xpoint.models.class_kmeans import DISTINCT_COSINE, ClassBank
from xpoint.models.pure_anchors import PuritySample, candidate_scores, pure_anchors
from xpoint.testing import pushed_toy_health


def _unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


def _slow_scores(cand, own, feats, region, shape, top=10, frac=0.05):
    """The definitions, one candidate and one shape at a time (NumPy, stable sorts): purity
    over the top shapes, and consistency over the shapes with >= ceil(k / 2) region points."""
    f, reg = feats.double().numpy(), region.numpy()
    s, n, _ = f.shape
    k = max(1, math.ceil(frac * n))
    purity, consistency = [], []
    for a, o in zip(cand.double().numpy(), own.tolist(), strict=True):
        rows, hits = [], []
        for i in range(s):
            if int(shape[i]) == o:
                continue
            cos = f[i] @ a
            support = np.argsort(-cos, kind="stable")[:k]
            rows.append((cos.max(), reg[i][support].mean()))
            if reg[i].sum() >= math.ceil(k / 2):
                hits.append(reg[i][support].mean() >= 0.5)
        rows.sort(key=lambda r: -r[0])
        purity.append(float(np.mean([p for _, p in rows[:top]])) if rows else math.nan)
        consistency.append(float(np.mean(hits)) if hits else math.nan)
    return purity, consistency


def test_candidate_scores_match_the_definitions() -> None:
    gen = torch.Generator().manual_seed(0)
    feats = _unit(torch.randn(23, 40, 6, generator=gen, dtype=torch.float64))
    region = torch.rand(23, 40, generator=gen) < 0.3
    shape = torch.arange(23) * 2
    cand = _unit(torch.randn(300, 6, generator=gen, dtype=torch.float64))  # > one chunk
    own = torch.randint(0, 23, (300,), generator=gen) * 2
    own[:5] = -1
    fast, fast_consistency = candidate_scores(cand, own, feats, region, shape)
    slow, slow_consistency = _slow_scores(cand, own, feats, region, shape)
    assert np.allclose(fast.numpy(), slow, atol=1e-12)
    assert np.allclose(fast_consistency.numpy(), slow_consistency, atol=1e-12, equal_nan=True)


def test_a_candidates_own_shape_does_not_count() -> None:
    # one shape only, the candidate's own: no other shape says anything
    feats = _unit(torch.randn(1, 20, 4))
    everywhere = torch.ones(1, 20, dtype=torch.bool)
    score, _ = candidate_scores(
        feats[0, :1], torch.tensor([7]), feats, everywhere, torch.tensor([7])
    )
    assert math.isnan(float(score[0]))


def _two_regions(seed: int = 0):
    """Class points in four clusters: three pure (class only), one mixed half with other points.

    kind: 0-2 the pure clusters, 3 the class in the mixed one, 4 other points in the mixed one."""
    gen = torch.Generator().manual_seed(seed)
    s, n, d = 30, 40, 8
    kind = torch.randint(0, 5, (s, n), generator=gen)
    base = torch.eye(d)[torch.tensor([0, 1, 2, 3, 3])][kind]
    feats = _unit(base + 0.05 * torch.randn(s, n, d, generator=gen))
    region = kind < 4
    return feats, region, torch.arange(s), kind


def test_pure_anchors_prefer_the_pure_region_and_stay_distinct() -> None:
    feats, region, shape, kind = _two_regions()
    rows_s, rows_n = torch.nonzero(region, as_tuple=True)
    bank = ClassBank(feats[rows_s, rows_n], rows_s, rows_n, torch.rand(len(rows_s)))
    rows, scores = pure_anchors(bank, feats, region, shape, 3)
    assert len(set(rows.tolist())) == 3
    chosen = bank.features[rows]
    kinds = {int(kind[bank.shape[r], bank.point[r]]) for r in rows.tolist()}
    assert kinds == {0, 1, 2}  # one on each pure cluster, none on the mixed one
    assert float(scores.min()) > 0.95  # the pure cluster: its support is all class points
    cos = chosen @ chosen.T
    assert float(cos[torch.triu_indices(3, 3, 1).unbind()].max()) <= DISTINCT_COSINE


def test_pure_anchors_keep_away_from_anchors_other_classes_hold() -> None:
    feats, region, shape, kind = _two_regions()
    rows_s, rows_n = torch.nonzero(region, as_tuple=True)
    bank = ClassBank(feats[rows_s, rows_n], rows_s, rows_n)
    rows, _ = pure_anchors(bank, feats, region, shape, 2, taken=torch.eye(8)[:1])
    kinds = {int(kind[bank.shape[r], bank.point[r]]) for r in rows.tolist()}
    assert kinds == {1, 2}  # the pure cluster around e0 is another class's


def test_a_tight_class_still_gets_as_many_anchors_as_prototypes() -> None:
    feats = _unit(torch.ones(5, 10, 4) + 1e-4 * torch.randn(5, 10, 4))
    region = torch.ones(5, 10, dtype=torch.bool)
    s, n = torch.nonzero(region, as_tuple=True)
    bank = ClassBank(feats[s, n], s, n)
    rows, _ = pure_anchors(bank, feats, region, torch.arange(5), 3)
    assert len(set(rows.tolist())) == 3


def test_the_sample_keeps_spread_shapes_and_their_regions() -> None:
    sample = PuritySample.for_dataset(10, num_points=4, max_points=12)  # 3 shapes: 0, 4, 8
    assert (sample.stride, sample.limit) == (4, 3)
    labels = torch.zeros(10, 4, 18)
    labels[:, 0, 5] = 1.0
    feats = torch.randn(10, 4, 6)
    sample.add(torch.arange(6), feats[:6], labels[:6], "multiclass")
    sample.add(torch.arange(6, 10), feats[6:], labels[6:], "multiclass")
    f, regions, shape = sample.tensors()
    assert shape.tolist() == [0, 4, 8]
    assert torch.allclose(f, _unit(feats[[0, 4, 8]]))
    assert regions.shape == (3, 4, 19)
    assert regions[:, 0, 5].all() and regions[:, 1:, 18].all() and int(regions.sum()) == 12


def test_pure_push_puts_anchors_on_class_points_and_does_not_lower_purity() -> None:
    scores = {select: pushed_toy_health(select)["purity"] for select in ("nearest", "pure")}
    assert scores["pure"] >= scores["nearest"] - 1e-9
