"""The tied joint phase on a tiny model: the whole network trains, the anchors stay on their
source training points."""

from __future__ import annotations

import torch

from xpoint.config import replace
from xpoint.models.push import push_prototypes
from xpoint.models.xpointnet import build_model
from xpoint.testing import assert_anchors_on_sources, tiny_config, toy_samples
from xpoint.tied_joint import TiedSources, retie, tied_joint

CPU = torch.device("cpu")


def _pushed(**train: object):
    cfg = tiny_config(train={"tied_epochs": 2, "tied_lr": 1e-2, "batch_size": 2, **train})
    torch.manual_seed(0)
    model = build_model(cfg.model)
    data = toy_samples()
    sources = push_prototypes(model, data, refit="keep", select="alive", batch_size=4)
    info = {
        "sources": {"shape": sources["shape"].tolist(), "point": sources["point"].tolist()},
        "unprojected": [j for j, h in enumerate(sources["has_candidates"].tolist()) if not h],
    }
    return model, cfg, data, sources, TiedSources.from_push(data, info)


def test_sources_hold_each_distinct_shape_once_and_point_at_every_source() -> None:
    model, _, data, sources, tied = _pushed()
    shapes = sorted({int(s) for s in sources["shape"][sources["has_candidates"]].tolist()})
    assert len(tied) == len(shapes)
    for j in torch.nonzero(tied.tied).flatten().tolist():
        s = int(sources["shape"][j])
        assert torch.equal(tied.points[tied.slot[j]], data[s]["points"])
        assert int(tied.point[j]) == int(sources["point"][j])
    feats = torch.randn(len(tied), data[0]["points"].shape[0], model.feature_dim)
    fixed = torch.nn.functional.normalize(torch.randn(len(tied.tied), model.feature_dim), dim=-1)
    anchors = tied.anchors(feats, fixed)
    for j in range(len(tied.tied)):
        want = feats[tied.slot[j], tied.point[j]] if tied.tied[j] else fixed[j]
        assert torch.allclose(anchors[j], torch.nn.functional.normalize(want, dim=0))


def test_the_phase_trains_the_backbone_and_keeps_every_anchor_on_its_source_point() -> None:
    model, cfg, data, sources, tied = _pushed()
    backbone = [p.detach().clone() for p in model.backbone.parameters()]
    head = model.head.weight.detach().clone()
    history = tied_joint(model, data, tied, cfg, device=CPU, epoch=1)
    assert len(history) == 2 and all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    moved = [not torch.equal(a, b) for a, b in zip(backbone, model.backbone.parameters())]
    assert any(moved)  # the backbone trained ...
    assert not torch.equal(model.head.weight, head)
    assert not model.training
    assert_anchors_on_sources(model, data, sources)  # ... and the anchors moved with their points


def test_the_purity_term_changes_what_the_phase_learns() -> None:
    results = []
    for purity in (0.0, 1.0):
        model, cfg, data, _, tied = _pushed(tied_purity=purity)
        history = tied_joint(model, data, tied, cfg, device=CPU, epoch=1)
        results.append((history[-1]["loss"] - history[-1]["task"], model.add_on.weight.clone()))
    assert results[1][0] > results[0][0]  # the penalty holds the purity term
    assert not torch.equal(results[0][1], results[1][1])


def test_the_phase_off_is_a_no_op_and_retie_is_idempotent() -> None:
    model, cfg, data, sources, tied = _pushed()
    off = replace(cfg, train=replace(cfg.train, tied_epochs=0))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert tied_joint(model, data, tied, off, device=CPU, epoch=1) == []
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    retie(model, tied, CPU)  # a freshly pushed model is already tied
    unit = torch.nn.functional.normalize(before["prototypes.anchor_param"], dim=-1)
    assert torch.allclose(model.prototypes.anchors, unit, atol=1e-6)
    assert_anchors_on_sources(model, data, sources)
