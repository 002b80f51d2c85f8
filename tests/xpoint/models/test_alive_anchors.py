"""The alive push: prototypes dead after the pure push moved onto points they win."""

from __future__ import annotations

import math

import torch

from xpoint.health import DEAD_SHARE
from xpoint.models.alive_anchors import REVIVE_SHARE, revive_dead, win_shares
from xpoint.models.class_kmeans import DISTINCT_COSINE, ClassBank
from xpoint.models.prototypes import HyperPGPrototypes
from xpoint.testing import pushed_toy_health


def _unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


def test_win_shares_match_a_loop_over_points() -> None:
    gen = torch.Generator().manual_seed(0)
    table = torch.randn(500, 7, generator=gen)
    target = torch.randint(0, 3, (500,), generator=gen)
    owners = torch.tensor([0, 0, 1, 1, 2, -1, 2])
    got = win_shares(table, target, owners)
    for j in range(7):
        c = int(owners[j])
        if c < 0:
            assert math.isnan(float(got[j]))
            continue
        rows = [i for i in range(500) if int(target[i]) == c]
        wins = sum(1 for i in rows if int(table[i].argmax()) == j)
        assert float(got[j]) == wins / len(rows)


def _two_cluster_case() -> tuple[HyperPGPrototypes, dict[int, ClassBank], torch.Tensor, ...]:
    """Class 0 lives in two clusters (around e0 and e1), class 1 around e2. Class 0's two
    anchors both sit in the e0 cluster, one a little off it: that one wins nothing."""
    gen = torch.Generator().manual_seed(1)
    d, s, n = 4, 6, 60
    centres = torch.eye(d)[:3]
    which = torch.randint(0, 3, (s, n), generator=gen)
    feats = _unit(centres[which] + 0.05 * torch.randn(s, n, d, generator=gen))
    regions = torch.zeros(s, n, 2, dtype=torch.bool)
    regions[..., 0] = which < 2
    regions[..., 1] = which == 2
    shape = torch.arange(s)
    protos = HyperPGPrototypes(3, d, torch.tensor([0, 0, 1]), learn_mu=False)  # mu = 1
    near_e0 = _unit(torch.tensor([1.0, 0.0, 0.0, 0.0]))
    off_e0 = _unit(torch.tensor([1.0, -0.2, 0.0, 0.3]))  # cosine 0.94 to near_e0
    for j, v in enumerate([near_e0, off_e0, _unit(centres[2])]):
        protos.set_anchor(j, v)
    banks = {}
    for c in (0, 1):
        mask = regions[..., c]
        idx = mask.nonzero()
        banks[c] = ClassBank(feats[mask], idx[:, 0], idx[:, 1], torch.rand(len(idx), generator=gen))
    return protos, banks, feats, regions, shape


def _shares(protos, feats, regions):
    flat = feats.reshape(-1, feats.shape[-1])
    with torch.no_grad():
        table = protos.log_density((flat @ protos.anchors.T).clamp(-1, 1))
    return win_shares(
        table, regions.reshape(-1, regions.shape[-1]).float().argmax(-1), protos.prototype_class
    )


def test_a_dead_prototype_is_moved_onto_the_points_it_can_win() -> None:
    protos, banks, feats, regions, shape = _two_cluster_case()
    before = _shares(protos, feats, regions)
    assert float(before[1]) < DEAD_SHARE
    moved = revive_dead(protos, banks, feats, regions, shape)
    assert list(moved) == [1]
    after = _shares(protos, feats, regions)
    assert float(after.nan_to_num(1.0).min()) >= REVIVE_SHARE
    anchor = protos.anchors.detach()[1]
    assert torch.allclose(anchor, _unit(banks[0].features[moved[1]]), atol=1e-6)
    assert float(anchor @ torch.eye(4)[1]) > 0.9  # the uncovered e1 cluster
    others = torch.cat([protos.anchors.detach()[:1], protos.anchors.detach()[2:]])
    assert float((others @ anchor).max()) <= DISTINCT_COSINE


def test_nothing_moves_when_every_prototype_is_alive() -> None:
    protos, banks, feats, regions, shape = _two_cluster_case()
    protos.set_anchor(1, _unit(torch.tensor([0.0, 1.0, 0.0, 0.0])))
    before = protos.anchors.detach().clone()
    assert revive_dead(protos, banks, feats, regions, shape) == {}
    assert torch.equal(protos.anchors.detach(), before)


def test_alive_push_keeps_anchors_on_sources_and_leaves_no_more_dead_than_pure() -> None:
    dead = {select: len(pushed_toy_health(select)["dead"]) for select in ("pure", "alive")}
    assert dead["alive"] <= dead["pure"]
