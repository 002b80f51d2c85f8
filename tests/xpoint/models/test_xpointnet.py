"""Heads and the XPointNet assembly (with the tiny backbone, so it runs in seconds)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from xpoint.affordances import AFFORDANCES, CLASS_NAMES, NO_LABEL_INDEX
from xpoint.config import LossConfig, ModelConfig
from xpoint.losses import total_loss
from xpoint.models import (
    HyperPGPrototypes,
    ModelOutput,
    PlainHead,
    PrototypeHead,
    XPointNet,
    available_backbones,
    build_model,
)

# -- heads ----------------------------------------------------------------------------------------


def test_prototype_head_class_specific_init() -> None:
    owners = torch.tensor([0, 0, 1, 1, 2, 2])
    head = PrototypeHead(6, 3, owners)
    expected = torch.tensor(
        [
            [1.0, 1.0, -0.5, -0.5, -0.5, -0.5],
            [-0.5, -0.5, 1.0, 1.0, -0.5, -0.5],
            [-0.5, -0.5, -0.5, -0.5, 1.0, 1.0],
        ]
    )
    assert torch.equal(head.weight.detach(), expected)
    assert torch.equal(head.bias.detach(), torch.zeros(3))


def test_prototype_head_init_scale_multiplies_the_class_pattern() -> None:
    owners = torch.tensor([0, 0, 1, 1, 2, 2])
    unit, scaled = PrototypeHead(6, 3, owners), PrototypeHead(6, 3, owners, init_scale=8.0)
    torch.testing.assert_close(scaled.weight.detach(), 8.0 * unit.weight.detach())
    assert torch.equal(scaled.bias.detach(), torch.zeros(3))
    with pytest.raises(ValueError, match="init_scale"):
        PrototypeHead(6, 3, owners, init_scale=0.0)


def test_prototype_head_shared_init_is_small_random() -> None:
    torch.manual_seed(0)
    head = PrototypeHead(54, 18, torch.full((54,), -1))
    weight = head.weight.detach()
    assert weight.abs().max() <= 1 / 54**0.5
    assert weight.std() > 0.01  # random, not constant
    assert not torch.isin(weight, torch.tensor([1.0, -0.5])).any()


def test_prototype_head_logits_decompose_into_contributions() -> None:
    torch.manual_seed(0)
    head = PrototypeHead(6, 3, torch.tensor([0, 0, 1, 1, 2, 2]))
    with torch.no_grad():
        head.weight.normal_()
        head.bias.normal_()
    activations = torch.rand(2, 7, 6) * 10
    logits = head(activations)
    assert torch.equal(logits, activations @ head.weight.T + head.bias)
    contributions = head.contributions(activations)
    assert contributions.shape == (2, 7, 3, 6)
    torch.testing.assert_close(contributions.sum(-1) + head.bias, logits)
    torch.testing.assert_close(contributions[1, 3, 2, 4], activations[1, 3, 4] * head.weight[2, 4])


def test_plain_head_equals_separate_benchmark_heads() -> None:
    """The batched head is the benchmark's C separate Conv1d -> BN -> Conv1d heads."""
    torch.manual_seed(0)
    dim, classes, hidden = 5, 4, 8
    head = PlainHead(dim, classes, hidden=hidden)
    separate = []
    for c in range(classes):
        block = nn.Sequential(
            nn.Conv1d(dim, hidden, 1), nn.BatchNorm1d(hidden), nn.Conv1d(hidden, 1, 1)
        )
        rows = slice(c * hidden, (c + 1) * hidden)
        with torch.no_grad():
            block[0].weight.copy_(head.hidden_layer.weight[rows, :, None])
            block[0].bias.copy_(head.hidden_layer.bias[rows])
            block[2].weight.copy_(head.out_weight[c][None, :, None])
            block[2].bias.copy_(head.out_bias[c : c + 1])
        separate.append(block)
    features = torch.randn(3, 11, dim)
    for mode in ("train", "eval"):
        head.train(mode == "train")
        for block in separate:
            block.train(mode == "train")
        ours = head(features)
        theirs = torch.cat([block(features.transpose(1, 2)) for block in separate], dim=1)
        torch.testing.assert_close(ours, theirs.transpose(1, 2), rtol=1e-5, atol=1e-5)
    for c, block in enumerate(separate):  # running statistics were updated identically
        rows = slice(c * hidden, (c + 1) * hidden)
        torch.testing.assert_close(head.norm.running_mean[rows], block[1].running_mean)
        torch.testing.assert_close(head.norm.running_var[rows], block[1].running_var)


# -- the model ---------------------------------------------------------------------------------

CASES = [
    # (task, prototypes, extra cfg, C, P, shared)
    ("multiclass", True, {}, 19, 19 * 2, False),
    ("multiclass", True, {"no_label_prototypes": False}, 19, 18 * 2, False),
    ("multiclass", False, {}, 19, None, False),
    ("multilabel", True, {}, 18, 18 * 2, True),
    ("multilabel", True, {"shared_prototypes": False}, 18, 18 * 2, False),
    ("multilabel", False, {}, 18, None, False),
]


def _cfg(task: str, prototypes: bool, **extra: object) -> ModelConfig:
    return ModelConfig(
        backbone="tiny",
        feature_dim=16,
        task=task,
        prototypes=prototypes,  # type: ignore[arg-type]
        prototypes_per_class=2,
        **extra,
    )  # type: ignore[arg-type]


def test_tiny_backbone_is_registered() -> None:
    assert "tiny" in available_backbones()


@pytest.mark.parametrize(("task", "prototypes", "extra", "classes", "num_protos", "shared"), CASES)
def test_model_shapes_and_gradients(
    task: str, prototypes: bool, extra: dict, classes: int, num_protos: int | None, shared: bool
) -> None:
    torch.manual_seed(0)
    model = build_model(_cfg(task, prototypes, **extra))
    assert isinstance(model, XPointNet)
    assert model.task == task and model.num_classes == classes
    assert model.class_names == (CLASS_NAMES if task == "multiclass" else AFFORDANCES)
    xyz = torch.randn(2, 64, 3)
    out = model(xyz)
    assert isinstance(out, ModelOutput)
    assert out.logits.shape == (2, 64, classes)
    assert out.features.shape == (2, 64, 16)
    if num_protos is None:
        assert model.prototypes is None and isinstance(model.head, PlainHead)
        assert out.activations is None and out.cosine is None and out.log_density is None
    else:
        assert isinstance(model.prototypes, HyperPGPrototypes)
        assert isinstance(model.head, PrototypeHead)
        assert out.activations.shape == out.cosine.shape == (2, 64, num_protos)
        owners = model.prototypes.prototype_class
        assert bool((owners == -1).all()) == shared
        if not shared:
            assert owners.tolist() == sorted(owners.tolist())  # grouped by class
            assert torch.bincount(owners).tolist() == [2] * (num_protos // 2)
        assert model.head.weight.shape == (classes, num_protos)
        torch.testing.assert_close(
            out.logits, out.activations @ model.head.weight.T + model.head.bias
        )
    labels = torch.rand(2, 64, 18) ** 4
    terms = total_loss(out, labels, model, LossConfig())
    terms["loss"].backward()
    for name, param in model.named_parameters():
        if not param.requires_grad:  # mu, when it is fixed at 1 (model.learn_mu false)
            assert name.endswith("mu_param") and param.grad is None
            continue
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
    assert model.backbone.local[0].weight.grad.abs().sum() > 0  # reaches the backbone


def test_affordance_probabilities_and_predictions() -> None:
    multiclass = build_model(_cfg("multiclass", True))
    logits = torch.randn(2, 5, 19)
    probs = multiclass.affordance_probabilities(logits)
    torch.testing.assert_close(probs, logits.softmax(-1)[..., :18])
    assert (probs.sum(-1) < 1).all()
    assert torch.equal(multiclass.predict_classes(logits), logits.argmax(-1))

    multilabel = build_model(_cfg("multilabel", True))
    logits = torch.full((1, 3, 18), -5.0)
    logits[0, 0, 4] = 2.0  # sigmoid 0.88 -> class 4
    logits[0, 1, 7] = 0.1  # sigmoid 0.52 -> class 7
    logits[0, 1, 2] = 0.05
    logits[0, 2, 9] = -0.1  # sigmoid 0.48 -> No Label
    torch.testing.assert_close(multilabel.affordance_probabilities(logits), torch.sigmoid(logits))
    assert multilabel.predict_classes(logits).tolist() == [[4, 7, NO_LABEL_INDEX]]


def test_model_trains_with_the_untruncated_kernel() -> None:
    model = build_model(_cfg("multiclass", True, truncated=False))
    out = model(torch.randn(1, 32, 3))
    assert torch.isfinite(out.logits).all()
    assert not model.prototypes.truncated


def test_add_on_layer_maps_backbone_features_into_the_prototype_space() -> None:
    torch.manual_seed(0)
    model = build_model(_cfg("multiclass", True, add_on=True))
    assert isinstance(model.add_on, nn.Linear) and model.add_on.norm is None
    xyz = torch.randn(1, 32, 3)
    out = model(xyz)
    torch.testing.assert_close(out.features, model.add_on(model.backbone(xyz)))
    torch.testing.assert_close(out.cosine, model.prototypes.cosine(out.features))
    assert build_model(_cfg("multiclass", True, add_on=False)).add_on is None
    assert build_model(_cfg("multiclass", False, add_on=True)).add_on is None  # baselines: none


def test_centred_add_on_normalises_before_the_linear_map() -> None:
    torch.manual_seed(0)
    model = build_model(_cfg("multiclass", True, add_on=True, add_on_centre=True)).eval()
    assert model.add_on is not None and isinstance(model.add_on.norm, nn.BatchNorm1d)
    assert {"add_on.weight", "add_on.bias", "add_on.norm.running_mean"} <= set(model.state_dict())
    with torch.no_grad():
        model.add_on.norm.running_mean.fill_(0.5)
        xyz = torch.randn(2, 32, 3)
        z = model.backbone(xyz)
        expected = torch.nn.functional.linear(
            model.add_on.norm(z.reshape(-1, 16)).view(2, 32, 16),
            model.add_on.weight,
            model.add_on.bias,
        )
        torch.testing.assert_close(model(xyz).features, expected)


def test_residual_add_on_starts_as_its_linear_map_and_adds_its_block() -> None:
    torch.manual_seed(0)
    model = build_model(_cfg("multiclass", True, add_on=True, add_on_hidden=8)).eval()
    add_on = model.add_on
    assert add_on is not None and add_on.residual is not None
    keys = {"add_on.weight", "add_on.residual.0.weight", "add_on.residual.2.bias"}
    assert keys <= set(model.state_dict())
    xyz = torch.randn(2, 32, 3)
    with torch.no_grad():
        z = model.backbone(xyz)
        linear = torch.nn.functional.linear(z, add_on.weight, add_on.bias)
        torch.testing.assert_close(model(xyz).features, linear)  # W2 = 0 at the start
        add_on.residual[2].weight.normal_()
        hidden = torch.relu(linear @ add_on.residual[0].weight.T + add_on.residual[0].bias)
        expected = linear + hidden @ add_on.residual[2].weight.T + add_on.residual[2].bias
        torch.testing.assert_close(model(xyz).features, expected)
    assert build_model(_cfg("multiclass", True, add_on=True)).add_on.residual is None
    with pytest.raises(ValueError, match="hidden"):
        build_model(_cfg("multiclass", True, add_on=True, add_on_hidden=-1))


def test_model_rejects_bad_points() -> None:
    model = build_model(_cfg("multiclass", False))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        model(torch.randn(2, 10))


@pytest.mark.parametrize(
    ("task", "prototypes"), [("multiclass", True), ("multilabel", True), ("multiclass", False)]
)
def test_a_few_steps_lower_the_loss(task: str, prototypes: bool) -> None:
    """Points above the equator afford grasp, the rest nothing: learnable by the tiny model."""
    torch.manual_seed(0)
    model = build_model(_cfg(task, prototypes))
    xyz = torch.nn.functional.normalize(torch.randn(2, 64, 3), dim=-1)
    labels = torch.zeros(2, 64, 18)
    labels[..., 0] = (xyz[..., 1] > 0).float()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-2)
    history = []
    for _ in range(25):
        terms = total_loss(model(xyz), labels, model, LossConfig())
        optimiser.zero_grad()
        terms["loss"].backward()
        optimiser.step()
        history.append({k: v.item() for k, v in terms.items()})
    assert all(torch.isfinite(torch.tensor(list(h.values()))).all() for h in history)
    # the Dice of the benchmark has a floor of ~0.5 per absent class, so judge the CE and the total
    assert history[-1]["ce"] < 0.5 * history[0]["ce"]
    assert history[-1]["loss"] < history[0]["loss"]
