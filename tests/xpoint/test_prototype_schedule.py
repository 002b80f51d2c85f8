"""The prototype schedule's phases on a tiny model: anchor initialisation and the last layer."""

from __future__ import annotations

import pytest
import torch

from xpoint.config import replace
from xpoint.data.transforms import multiclass_targets
from xpoint.models.xpointnet import build_model
from xpoint.prototype_schedule import init_anchors_from_data, last_layer
from xpoint.testing import tiny_config, toy_samples


def _model(**train: object):
    cfg = tiny_config(train={"last_layer_epochs": 3, "last_layer_lr": 0.05, **train})
    torch.manual_seed(0)
    return build_model(cfg.model), cfg


def test_init_anchors_puts_every_anchor_on_a_point_of_its_class() -> None:
    model, cfg = _model()
    data = toy_samples()
    info = init_anchors_from_data(model, data, cfg, device=torch.device("cpu"))
    protos = model.prototypes
    assert protos is not None
    with torch.no_grad():
        feats = torch.nn.functional.normalize(
            torch.cat([model(d["points"][None]).features for d in data]), dim=-1
        )  # (S, N, D)
    target = multiclass_targets(torch.stack([d["labels"] for d in data]))
    present = set(target.unique().tolist())
    for j, c in enumerate(protos.prototype_class.tolist()):
        if c not in present:
            assert j in info["unprojected"]
            continue
        best = (feats[target == c] @ protos.anchors[j].detach()).max()
        assert float(best) > 1 - 1e-5  # the anchor is the feature of a point of its class
    for c in present:  # a class's anchors start on different points
        anchors = protos.anchors.detach()[protos.prototype_class == c]
        if len(anchors) > 1:
            assert float((anchors[0] @ anchors[1:].T).max()) < 1 - 1e-5


def test_last_layer_trains_sigma_only_when_asked_and_keeps_the_anchors() -> None:
    data = toy_samples()
    for with_sigma in (False, True):
        model, cfg = _model(last_layer_sigma=with_sigma)
        protos = model.prototypes
        assert protos is not None
        anchors, sigma = protos.anchors.detach().clone(), protos.sigma.detach().clone()
        weight = model.head.weight.detach().clone()
        history = last_layer(model, data, cfg, device=torch.device("cpu"), epoch=1)
        assert len(history) == 3 and history[-1]["task"] < history[0]["task"]
        assert torch.equal(protos.anchors, anchors)
        assert not torch.equal(model.head.weight, weight)
        assert torch.equal(protos.sigma, sigma) != with_sigma


@pytest.mark.parametrize("purity", [0.0, 1.0])
def test_a_tied_add_on_trains_and_every_anchor_stays_on_its_source_point(purity: float) -> None:
    from xpoint.health import DUPLICATE_COSINE, anchor_duplicate_clusters
    from xpoint.models.push import push_prototypes
    from xpoint.prototype_schedule import TIE_MARGIN
    from xpoint.testing import assert_anchors_on_sources

    data = toy_samples()
    model, cfg = _model(last_layer_add_on=True, last_layer_purity=purity)
    sources = push_prototypes(model, data, refit="keep", select="alive", batch_size=4)
    protos = model.prototypes
    pushed = anchor_duplicate_clusters(protos.anchors.detach(), protos.prototype_class)
    add_on = model.add_on.weight.detach().clone()
    history = last_layer(model, data, cfg, device=torch.device("cpu"), epoch=1)
    assert len(history) == 3 and history[-1]["task"] < history[0]["task"]
    assert not torch.equal(model.add_on.weight, add_on)  # the latent space moved ...
    assert_anchors_on_sources(model, data, sources)  # ... and the anchors with their points
    assert TIE_MARGIN < DUPLICATE_COSINE  # the spread term keeps duplicates from forming
    after = anchor_duplicate_clusters(protos.anchors.detach(), protos.prototype_class)
    assert len(after) <= len(pushed), (pushed, after)


def test_a_tied_residual_add_on_trains_and_keeps_every_anchor_on_its_source_point() -> None:
    from xpoint.models.push import push_prototypes
    from xpoint.testing import assert_anchors_on_sources

    data = toy_samples()
    cfg = tiny_config(
        model={"add_on_hidden": 16},
        train={"last_layer_epochs": 3, "last_layer_lr": 0.05, "last_layer_add_on": True},
    )
    torch.manual_seed(0)
    model = build_model(cfg.model)
    sources = push_prototypes(model, data, refit="keep", select="alive", batch_size=4)
    out = model.add_on.residual[2].weight.detach().clone()
    assert not out.any()  # the block starts switched off
    last_layer(model, data, cfg, device=torch.device("cpu"), epoch=1)
    assert model.add_on.residual[2].weight.detach().abs().sum() > 0  # ... and trains
    assert_anchors_on_sources(model, data, sources)


def test_without_the_tie_the_last_layer_leaves_the_add_on_alone() -> None:
    model, cfg = _model()
    add_on = model.add_on.weight.detach().clone()
    last_layer(model, toy_samples(), cfg, device=torch.device("cpu"), epoch=1)
    assert torch.equal(model.add_on.weight, add_on)


def test_last_layer_off_is_a_no_op() -> None:
    model, cfg = _model()
    cfg = replace(cfg, train=replace(cfg.train, last_layer_epochs=0))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert last_layer(model, toy_samples(), cfg, device=torch.device("cpu"), epoch=1) == []
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_init_anchors_starts_a_centred_add_on_on_the_features_statistics() -> None:
    cfg = tiny_config(model={"add_on_centre": True})
    torch.manual_seed(0)
    model = build_model(cfg.model)
    data = toy_samples()
    init_anchors_from_data(model, data, cfg, device=torch.device("cpu"))
    norm = model.add_on.norm  # type: ignore[union-attr]
    with torch.no_grad():
        z = torch.cat([model.backbone(d["points"][None])[0] for d in data])
    torch.testing.assert_close(norm.running_mean, z.mean(0))
    torch.testing.assert_close(norm.running_var, z.var(0))
    anchors = model.prototypes.anchors.detach()  # type: ignore[union-attr]
    assert float((anchors @ anchors.T).median()) < 0.9  # centred: not all nearly parallel


def test_init_add_on_standardise_folds_the_features_statistics_into_the_linear_map() -> None:
    cfg = tiny_config(train={"init_add_on": "standardise"})
    torch.manual_seed(0)
    model = build_model(cfg.model)
    add_on = model.add_on
    assert add_on is not None and add_on.norm is None
    weight, bias = add_on.weight.detach().clone(), add_on.bias.detach().clone()
    data = toy_samples()
    model.eval()
    with torch.no_grad():
        z = torch.cat([model.backbone(d["points"][None])[0] for d in data])
    init_anchors_from_data(model, data, cfg, device=torch.device("cpu"))
    with torch.no_grad():
        expect = ((z - z.mean(0)) / z.std(0)) @ weight.T + bias
        torch.testing.assert_close(add_on(z[None])[0], expect, rtol=1e-4, atol=1e-4)
    anchors = model.prototypes.anchors.detach()  # type: ignore[union-attr]
    assert float((anchors @ anchors.T).median()) < 0.9  # not all nearly parallel


def test_init_add_on_keep_leaves_the_add_on_alone() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    model = build_model(cfg.model)
    assert model.add_on is not None
    before = [p.detach().clone() for p in model.add_on.parameters()]
    init_anchors_from_data(model, toy_samples(), cfg, device=torch.device("cpu"))
    assert all(torch.equal(a, b) for a, b in zip(before, model.add_on.parameters(), strict=True))


def test_self_distillation_is_zero_at_the_teacher_and_pulls_towards_it() -> None:
    from xpoint.prototype_schedule import self_distillation

    torch.manual_seed(0)
    teacher = torch.randn(2, 5, 4)
    for task in ("multiclass", "multilabel"):
        start = self_distillation(teacher.clone(), teacher, task)
        logits = torch.randn(2, 5, 4, requires_grad=True)
        loss = self_distillation(logits, teacher, task)
        assert float(loss.detach()) > float(start) - 1e-6
        loss.backward()
        step = logits.detach() - 0.5 * logits.grad
        assert float(self_distillation(step, teacher, task)) < float(loss.detach())
    assert float(self_distillation(teacher, teacher, "multiclass")) == pytest.approx(0.0, abs=1e-6)


def test_the_distilled_tied_last_layer_stays_nearer_the_model_before_the_push() -> None:
    """With `last_layer_distill` the phase ends with predictions on the push set nearer (KL)
    those of the model before the push than without, the purity term on in both."""
    from xpoint.models.push import push_prototypes
    from xpoint.prototype_schedule import _TiedAddOn, prediction_snapshot, self_distillation

    data = toy_samples()
    cpu = torch.device("cpu")
    moved = {}
    for distill in (0.0, 10.0):
        model, cfg = _model(
            last_layer_add_on=True, last_layer_purity=1.0, last_layer_distill=distill
        )
        snapshot = prediction_snapshot(model)
        push_prototypes(model, data, refit="keep", select="alive", batch_size=4)
        before = _TiedAddOn(model, data, cfg, cpu).logits(snapshot, 4)  # the add-on unchanged
        if distill:
            with pytest.raises(ValueError, match="prediction_snapshot"):
                last_layer(model, data, cfg, device=cpu, epoch=1)
        last_layer(model, data, cfg, device=cpu, epoch=1, teacher=snapshot)
        after = _TiedAddOn(model, data, cfg, cpu).logits(prediction_snapshot(model), 4)
        moved[distill] = float(self_distillation(after, before, model.task))
    assert moved[10.0] < moved[0.0], moved
