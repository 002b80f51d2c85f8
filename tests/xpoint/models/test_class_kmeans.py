"""The distinct push: class-wise spherical k-means and distinct anchor points."""

from __future__ import annotations

import copy

import torch

from xpoint.models.class_kmeans import (
    DISTINCT_COSINE,
    ClassBank,
    FeatureBank,
    distinct_anchors,
    spherical_kmeans,
)
from xpoint.models.push import push_prototypes
from xpoint.models.xpointnet import build_model
from xpoint.testing import assert_anchors_on_sources, tiny_config, toy_samples


def _clusters(per: int = 50, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Three tight clusters around orthogonal directions in 8 dimensions: (150, 8), (150,)."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.eye(8)[:3]
    label = torch.arange(3).repeat_interleave(per)
    x = centres[label] + 0.1 * torch.randn(3 * per, 8, generator=gen)
    return torch.nn.functional.normalize(x, dim=-1), label


def _bank(x: torch.Tensor) -> ClassBank:
    n = len(x)
    return ClassBank(x, torch.arange(n) // 10, torch.arange(n) % 10)


def test_spherical_kmeans_finds_the_clusters_from_a_poor_start() -> None:
    x, label = _clusters()
    start = torch.nn.functional.normalize(x[:3] + 1e-3 * torch.randn(3, 8), dim=-1)  # all in 0
    centres = spherical_kmeans(x, start)
    assign = (x @ centres.T).argmax(1)
    # each found cluster is one true cluster
    groups = {tuple(sorted(set(label[assign == k].tolist()))) for k in range(3)}
    assert groups == {(0,), (1,), (2,)}


def test_spherical_kmeans_keeps_fixed_centres() -> None:
    x, _ = _clusters()
    start = torch.eye(8)[[0, 5, 6]]
    centres = spherical_kmeans(x, start, fixed=torch.tensor([True, False, False]))
    assert torch.equal(centres[0], start[0])
    assert not torch.equal(centres[1], start[1])


def test_distinct_anchors_leaves_distinct_anchors_alone() -> None:
    x, _ = _clusters()
    moved, rows = distinct_anchors(_bank(x), torch.eye(8)[[2, 0, 1]])
    assert not bool(moved.any()) and rows.tolist() == [-1, -1, -1]


def test_duplicate_anchors_are_moved_onto_the_regions_the_kept_one_leaves() -> None:
    x, label = _clusters()
    moved, rows = distinct_anchors(_bank(x), torch.eye(8)[[0, 0, 0]])
    assert moved.tolist() == [False, True, True]  # the first one is kept
    assert sorted(label[rows[1:]].tolist()) == [1, 2]
    chosen = torch.cat([torch.eye(8)[:1], x[rows[1:]]])
    cos = chosen @ chosen.T
    assert float(cos[torch.triu_indices(3, 3, 1).unbind()].max()) <= DISTINCT_COSINE


def test_a_tight_class_still_gets_distinct_points() -> None:
    gen = torch.Generator().manual_seed(1)
    x = torch.nn.functional.normalize(
        torch.eye(8)[0] + 0.01 * torch.randn(40, 8, generator=gen), dim=-1
    )  # every pair within cosine 0.95: duplicates cannot be avoided, repeats can
    anchors = x[[0, 0, 0]]
    moved, rows = distinct_anchors(_bank(x), anchors)
    assert moved.tolist() == [False, True, True]
    assert len({0, *rows[1:].tolist()}) == 3


def test_feature_bank_is_bounded_and_seeded() -> None:
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(4, 30, 5, generator=gen)
    cand = torch.zeros(4, 30, 2, dtype=torch.bool)
    cand[..., 0] = True
    cand[:, :3, 1] = True  # class 7: 3 points per shape
    classes = torch.tensor([3, 3, 7])

    def filled() -> FeatureBank:
        bank = FeatureBank.for_prototypes(classes, shapes=4, cap=20)
        bank.add(torch.arange(4), feats, cand)
        return bank

    bank = filled()
    assert bank.per_shape == 5
    a = bank.of_class(3)
    assert a is not None and len(a.features) == 20
    assert torch.allclose(a.features.norm(dim=-1), torch.ones(20))
    b = bank.of_class(7)
    assert b is not None and len(b.features) == 12 and set(b.point.tolist()) == {0, 1, 2}
    again = filled().of_class(3)
    assert again is not None and torch.equal(again.point, a.point)
    # each kept row is the feature of the (shape, point) it names
    expect = torch.nn.functional.normalize(feats[a.shape, a.point], dim=-1)
    assert torch.allclose(a.features, expect)


def test_distinct_push_puts_every_anchor_on_its_own_training_point_of_its_class() -> None:
    torch.manual_seed(0)
    model = build_model(tiny_config().model)
    protos = model.prototypes
    assert protos is not None
    data = toy_samples()
    with torch.no_grad():  # start every class's anchors as duplicates
        for c in protos.prototype_class.unique().tolist():
            members = (protos.prototype_class == c).nonzero().flatten().tolist()
            for j in members[1:]:
                protos.set_anchor(j, protos.anchors[members[0]].clone())
    nearest = copy.deepcopy(model)
    plain = push_prototypes(nearest, data, refit="keep", select="nearest", batch_size=4)
    assert plain["duplicates"]  # the duplicates land on one point with the nearest push
    sources = push_prototypes(model, data, refit="keep", select="distinct", batch_size=4)
    assert sources["duplicates"] == []
    anchors = protos.anchors.detach()
    for c in protos.prototype_class.unique().tolist():
        members = (protos.prototype_class == c).nonzero().flatten()
        if bool(sources["has_candidates"][members[0]]):
            # the first of each class is kept where the nearest push put it
            j = int(members[0])
            assert int(sources["shape"][j]) == int(plain["shape"][j])
            assert torch.allclose(anchors[j], nearest.prototypes.anchors.detach()[j])
            cos = anchors[members] @ anchors[members].T
            off = cos[torch.triu_indices(len(members), len(members), 1).unbind()]
            assert float(off.max()) < 1 - 1e-5
    assert_anchors_on_sources(model, data, sources)


def test_a_moved_anchor_goes_where_the_model_is_surest_of_the_class_in_its_cluster() -> None:
    x, label = _clusters()
    confidence = torch.rand(len(x), generator=torch.Generator().manual_seed(3))
    bank = ClassBank(x, torch.arange(len(x)) // 10, torch.arange(len(x)) % 10, confidence)
    moved, rows = distinct_anchors(bank, torch.eye(8)[[0, 0, 0]])
    assert moved.tolist() == [False, True, True]
    for r in rows[1:].tolist():
        same = label == label[r]
        assert float(confidence[r]) == float(confidence[same].max())
