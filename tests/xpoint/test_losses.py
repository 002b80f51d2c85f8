"""Losses against hand-computed values and explicit-loop references."""

from __future__ import annotations

import math

import pytest
import torch

from xpoint.config import LossConfig, ModelConfig
from xpoint.losses import (
    _dice_terms,
    affordancenet_loss,
    cluster_loss,
    dice_terms,
    diversity_loss,
    multiclass_ce_dice,
    off_class_l1,
    per_point_cluster_loss,
    per_point_separation_loss,
    per_prototype_cluster_loss,
    resolve_dice_form,
    separation_loss,
    stable_dice_terms,
    total_loss,
)
from xpoint.models.tiny import TinyBackbone
from xpoint.models.xpointnet import XPointNet

EPS = 1e-6


def _loop_benchmark_loss(p: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    """3D-AffordanceNet's EstimationLoss written out with Python loops over (b, n, c)."""
    b_size, n_size, c_size = p.shape
    bce = 0.0
    dice = 0.0
    for c in range(c_size):
        total = 0.0
        for b in range(b_size):
            for n in range(n_size):
                pv, yv = float(p[b, n, c]), float(y[b, n, c])
                total += -yv * math.log(pv + EPS) - (1 - yv) * math.log(1 - pv + EPS)
        bce += total / (b_size * n_size)
        per_batch = 0.0
        for b in range(b_size):
            inter = sum(float(p[b, n, c] * y[b, n, c]) for n in range(n_size))
            union = sum(abs(float(p[b, n, c])) + abs(float(y[b, n, c])) for n in range(n_size))
            inter_neg = sum(float((1 - p[b, n, c]) * (1 - y[b, n, c])) for n in range(n_size))
            union_neg = sum(
                2 - abs(float(p[b, n, c])) - abs(float(y[b, n, c])) for n in range(n_size)
            )
            per_batch += 1.5 - (inter + EPS) / (union + EPS) - (inter_neg + EPS) / (union_neg + EPS)
        dice += per_batch / b_size
    return bce, dice


def test_affordancenet_loss_by_hand() -> None:
    p = torch.tensor([[[0.8], [0.3]]], dtype=torch.float64)
    y = torch.tensor([[[1.0], [0.0]]], dtype=torch.float64)
    bce, dice = affordancenet_loss(p, y)
    expected_bce = (-math.log(0.8 + EPS) - math.log(1 - 0.3 + EPS)) / 2
    d_pos = (0.8 + EPS) / (0.8 + 0.3 + 1.0 + EPS)  # no factor 2
    d_neg = (0.7 + EPS) / ((2 - 0.8 - 1.0) + (2 - 0.3) + EPS)
    assert bce.item() == pytest.approx(expected_bce, rel=1e-12)
    assert dice.item() == pytest.approx(1.5 - d_pos - d_neg, rel=1e-12)


def test_affordancenet_loss_matches_loop() -> None:
    gen = torch.Generator().manual_seed(0)
    p = torch.rand(2, 5, 3, generator=gen, dtype=torch.float64)
    y = torch.rand(2, 5, 3, generator=gen, dtype=torch.float64) ** 2
    y[0, :, 1] = 0.0  # a class absent from one shape
    bce, dice = affordancenet_loss(p, y)
    ref_bce, ref_dice = _loop_benchmark_loss(p, y)
    assert bce.item() == pytest.approx(ref_bce, rel=1e-12)
    assert dice.item() == pytest.approx(ref_dice, rel=1e-12)


def test_multiclass_ce_dice_matches_loop() -> None:
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 4, 3, generator=gen, dtype=torch.float64)
    target = torch.tensor([[0, 2, 2, 1], [1, 1, 0, 2]])
    ce, dice = multiclass_ce_dice(logits, target, "benchmark")
    expected_ce = 0.0
    for b in range(2):
        for n in range(4):
            row = logits[b, n]
            expected_ce -= float(row[target[b, n]] - torch.logsumexp(row, 0))
    assert ce.item() == pytest.approx(expected_ce / 8, rel=1e-12)
    one_hot = torch.zeros_like(logits)
    for b in range(2):
        for n in range(4):
            one_hot[b, n, target[b, n]] = 1.0
    _, ref_dice = _loop_benchmark_loss(logits.softmax(-1), one_hot)
    assert dice.item() == pytest.approx(ref_dice, rel=1e-12)


def test_stable_dice_gives_no_reward_for_an_absent_class() -> None:
    # one shape, a class absent from it (y = 0): the benchmark's form pays up to ~1 for pushing
    # its probability to 0, the stable form's Dpos term is 0 whatever p is
    y = torch.zeros(1, 64, 1)
    high, low = torch.full((1, 64, 1), 0.05), torch.full((1, 64, 1), 1e-12)
    bench_gain = float(_dice_terms(high, y) - _dice_terms(low, y))
    stable_gain = float(stable_dice_terms(high, y) - stable_dice_terms(low, y))
    assert bench_gain > 0.9  # the reward of the collapse
    assert abs(stable_gain) < 0.03  # only Dneg moves, by (1 - p) / (2 - p) at most
    # on a present class both forms agree up to 1e-6 / sum
    y_on = (torch.rand(2, 64, 3, generator=torch.Generator().manual_seed(0)) > 0.5).double()
    p = torch.rand(2, 64, 3, generator=torch.Generator().manual_seed(1)).double()
    assert float(stable_dice_terms(p, y_on)) == pytest.approx(float(_dice_terms(p, y_on)), abs=1e-6)


def _rare_class_probability(form: str, steps: int = 100) -> float:
    """A linear head over random features, 19 classes, class 3 on 16 points of one shape of
    eight, its logit bias started low (p ~ 4e-8 per point, where the benchmark's Dice rewards
    the absent shapes). Returns the mean p(class 3) on its own points after training."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(8, 32, 8, generator=g)
    target = torch.randint(0, 19, (8, 32), generator=g)
    target[target == 3] = 18
    target[0, :16] = 3
    x[0, :16, 0] += 1.0  # a weak signal that tells the rare points apart
    weight = torch.zeros(8, 19, requires_grad=True)
    bias0 = torch.zeros(19)
    bias0[3] = -14.0
    bias = bias0.requires_grad_(True)
    opt = torch.optim.Adam([weight, bias], lr=0.05)
    for _ in range(steps):
        ce, dice = multiclass_ce_dice(x @ weight + bias, target, form)
        opt.zero_grad()
        (ce + dice).backward()
        opt.step()
    with torch.no_grad():
        return float((x @ weight + bias).softmax(-1)[0, :16, 3].mean())


@pytest.mark.slow
def test_the_benchmark_dice_collapses_a_rare_class_and_the_stable_one_does_not() -> None:
    # the mechanism of the shipped model's aIoU ~ 0 classes, on a tiny model: once a rare class's
    # total probability nears 1e-6 the benchmark's Dice holds it there (the reward of the absent
    # shapes outweighs CE on the few present points); the stable form lets CE bring it back
    collapsed = _rare_class_probability("benchmark")
    recovered = _rare_class_probability("stable")
    assert collapsed < 1e-6
    assert recovered > 1 / 19  # above the first aIoU threshold


def test_auto_dice_form_is_stable_for_multiclass_and_benchmark_for_multilabel() -> None:
    assert resolve_dice_form("auto", "multiclass") == "stable"
    assert resolve_dice_form("auto", "multilabel") == "benchmark"
    assert LossConfig().dice_form == "auto"
    with pytest.raises(ValueError):
        dice_terms(torch.rand(1, 2, 3), torch.rand(1, 2, 3), "other")


def test_diversity_and_off_class_l1() -> None:
    anchors = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0.0], [1.0, 0.1], [0.0, 1.0]]), dim=1
    )
    cls = torch.tensor([0, 0, 1])
    cos01 = float(anchors[0] @ anchors[1])
    assert float(diversity_loss(anchors, cls)) == pytest.approx(cos01**2)
    assert float(diversity_loss(anchors, torch.tensor([0, 1, 2]))) == 0.0
    weight = torch.tensor([[1.0, 2.0, -3.0], [-0.5, 4.0, 5.0]])  # (C=2, P=3)
    # off-class entries: w[1, 0], w[1, 1], w[0, 2]
    assert float(off_class_l1(weight, cls)) == pytest.approx(0.5 + 4.0 + 3.0)


def test_loss_shape_errors() -> None:
    with pytest.raises(ValueError):
        affordancenet_loss(torch.rand(2, 3, 4), torch.rand(2, 3, 5))
    with pytest.raises(ValueError):
        multiclass_ce_dice(torch.rand(2, 3, 4), torch.zeros(2, 4, dtype=torch.long))


# -- cluster / separation -------------------------------------------------------------------------


def test_cluster_and_separation_by_hand() -> None:
    # one shape, 3 points, prototype 0 of class 0 and prototype 1 of class 1
    phi = torch.tensor([[[1.0, 5.0], [2.0, 3.0], [4.0, 0.5]]], requires_grad=True)
    target = torch.tensor([[0, 0, 1]])
    owners = torch.tensor([0, 1])
    clst = cluster_loss(phi, target, owners, 2)
    sep = separation_loss(phi, target, owners, 2)
    # class 0: max phi[{0,1}, 0] = 2; class 1: phi[2, 1] = 0.5  -> -(2 + 0.5) / 2
    assert clst.item() == pytest.approx(-1.25)
    # class 0: max phi[{0,1}, 1] = 5; class 1: phi[2, 0] = 4  -> (5 + 4) / 2
    assert sep.item() == pytest.approx(4.5)
    clst.backward()
    expected = torch.zeros(1, 3, 2)
    expected[0, 1, 0] = -0.5
    expected[0, 2, 1] = -0.5
    assert torch.equal(phi.grad, expected)


def _loop_prototype_terms(
    phi: torch.Tensor, member: torch.Tensor, owners: torch.Tensor, own: bool
) -> float:
    """Equations 1 / 2 with explicit loops: shapes, classes, prototypes, points."""
    per_shape = []
    for i in range(phi.shape[0]):
        values = []
        for a in range(member.shape[-1]):
            points = [n for n in range(phi.shape[1]) if member[i, n, a]]
            protos = [j for j in range(phi.shape[2]) if (owners[j] == a) == own]
            if not points or not protos or not (owners == a).any():
                continue
            values.append(max(float(phi[i, n, j]) for n in points for j in protos))
        if values:
            per_shape.append(sum(values) / len(values))
    return sum(per_shape) / len(per_shape) if per_shape else 0.0


@pytest.mark.parametrize("seed", range(4))
def test_cluster_and_separation_match_loops(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    classes = 5
    owners = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, -1])  # class 4 owns none; one shared prototype
    phi = torch.rand(3, 12, 9, generator=gen, dtype=torch.float64) * 4
    target = torch.randint(0, classes, (3, 12), generator=gen)
    target[1] = torch.where(target[1] == 2, 0, target[1])  # class 2 absent from shape 1
    target[2] = 4  # shape 2 holds only the class without prototypes: left out
    member = torch.nn.functional.one_hot(target, classes).bool()
    clst = cluster_loss(phi, target, owners, classes).item()
    sep = separation_loss(phi, target, owners, classes).item()
    assert clst == pytest.approx(-_loop_prototype_terms(phi, member, owners, True), rel=1e-12)
    assert sep == pytest.approx(_loop_prototype_terms(phi, member, owners, False), rel=1e-12)
    # multi-label membership: a point may belong to several classes
    multi = torch.rand(3, 12, classes, generator=gen) < 0.35
    clst = cluster_loss(phi, multi, owners, classes).item()
    sep = separation_loss(phi, multi, owners, classes).item()
    assert clst == pytest.approx(-_loop_prototype_terms(phi, multi, owners, True), rel=1e-12)
    assert sep == pytest.approx(_loop_prototype_terms(phi, multi, owners, False), rel=1e-12)


def _loop_per_prototype(phi: torch.Tensor, member: torch.Tensor, owners: torch.Tensor) -> float:
    """The per-prototype cluster loss with explicit loops: shapes, prototypes, points."""
    per_shape = []
    for i in range(phi.shape[0]):
        values = []
        for j in range(phi.shape[2]):
            a = int(owners[j])
            points = [n for n in range(phi.shape[1]) if a >= 0 and member[i, n, a]]
            if points:
                values.append(max(float(phi[i, n, j]) for n in points))
        if values:
            per_shape.append(sum(values) / len(values))
    return -sum(per_shape) / len(per_shape) if per_shape else 0.0


@pytest.mark.parametrize("seed", range(3))
def test_per_prototype_cluster_matches_loops_and_reaches_every_prototype(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    classes = 5
    owners = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, -1])
    phi = (torch.rand(3, 12, 9, generator=gen, dtype=torch.float64) * 4).requires_grad_()
    target = torch.randint(0, classes, (3, 12), generator=gen)
    target[0, :classes] = torch.arange(classes)  # every class present in shape 0
    target[2] = 4  # only the class without prototypes: left out
    member = torch.nn.functional.one_hot(target, classes).bool()
    value = per_prototype_cluster_loss(phi, target, owners, classes)
    expected = _loop_per_prototype(phi.detach(), member, owners)
    assert value.item() == pytest.approx(expected, rel=1e-12)
    multi = torch.rand(3, 12, classes, generator=gen) < 0.35
    multi_value = per_prototype_cluster_loss(phi, multi, owners, classes).item()
    assert multi_value == pytest.approx(_loop_per_prototype(phi.detach(), multi, owners), rel=1e-12)
    value.backward()
    # every class-specific prototype whose class is present gets a gradient; the paper's loss
    # reaches only one prototype per class
    assert phi.grad is not None
    reached = (phi.grad != 0).any(dim=1).any(dim=0)
    assert reached[:8].all() and not reached[8]
    paper = phi.detach().clone().requires_grad_()
    cluster_loss(paper, target, owners, classes).backward()
    assert paper.grad is not None
    assert int((paper.grad[0] != 0).any(dim=0).sum()) <= 4


def test_total_loss_uses_the_configured_cluster_form() -> None:
    model = _model("multiclass", True)
    labels = torch.zeros(2, 16, 18)
    labels[:, :8, 0] = 1.0
    output = model(torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(0)))
    assert output.activations is not None
    target = torch.where(labels.amax(-1) >= 0.5, 0, 18)
    owners = model.prototypes.prototype_class  # type: ignore[union-attr]
    for form, loss in (
        ("paper", cluster_loss),
        ("per_prototype", per_prototype_cluster_loss),
        ("per_point", per_point_cluster_loss),
    ):
        value = total_loss(output, labels, model, LossConfig(cluster_form=form))["cluster"]
        torch.testing.assert_close(value, loss(output.activations, target, owners, 19))


def _loop_per_point(phi: torch.Tensor, member: torch.Tensor, owners: torch.Tensor) -> float:
    """The per-point cluster loss with explicit loops: shapes, points, classes, prototypes."""
    per_shape = []
    for i in range(phi.shape[0]):
        values = []
        for n in range(phi.shape[1]):
            for a in range(member.shape[-1]):
                protos = [j for j in range(phi.shape[2]) if owners[j] == a]
                if member[i, n, a] and protos:
                    values.append(max(float(phi[i, n, j]) for j in protos))
        if values:
            per_shape.append(sum(values) / len(values))
    return -sum(per_shape) / len(per_shape) if per_shape else 0.0


@pytest.mark.parametrize("seed", range(3))
def test_per_point_cluster_matches_loops(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    classes = 5
    owners = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, -1])  # class 4 owns none
    phi = torch.rand(3, 12, 9, generator=gen, dtype=torch.float64) * 4
    target = torch.randint(0, classes, (3, 12), generator=gen)
    target[2] = 4  # only the class without prototypes: left out
    member = torch.nn.functional.one_hot(target, classes).bool()
    value = per_point_cluster_loss(phi, target, owners, classes).item()
    assert value == pytest.approx(_loop_per_point(phi, member, owners), rel=1e-12)
    multi = torch.rand(3, 12, classes, generator=gen) < 0.35
    value = per_point_cluster_loss(phi, multi, owners, classes).item()
    assert value == pytest.approx(_loop_per_point(phi, multi, owners), rel=1e-12)


def _loop_per_point_separation(
    phi: torch.Tensor, member: torch.Tensor, owners: torch.Tensor
) -> float:
    """The per-point separation loss with explicit loops: shapes, points, classes, prototypes."""
    per_shape = []
    for i in range(phi.shape[0]):
        values = []
        for n in range(phi.shape[1]):
            for a in range(member.shape[-1]):
                owns = any(int(o) == a for o in owners)
                others = [j for j in range(phi.shape[2]) if owners[j] != a]
                if member[i, n, a] and owns and others:
                    values.append(max(float(phi[i, n, j]) for j in others))
        if values:
            per_shape.append(sum(values) / len(values))
    return sum(per_shape) / len(per_shape) if per_shape else 0.0


@pytest.mark.parametrize("seed", range(3))
def test_per_point_separation_matches_loops(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    classes = 5
    owners = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, -1])  # class 4 owns none
    phi = torch.rand(3, 12, 9, generator=gen, dtype=torch.float64) * 4
    target = torch.randint(0, classes, (3, 12), generator=gen)
    target[2] = 4
    member = torch.nn.functional.one_hot(target, classes).bool()
    value = per_point_separation_loss(phi, target, owners, classes).item()
    assert value == pytest.approx(_loop_per_point_separation(phi, member, owners), rel=1e-12)
    multi = torch.rand(3, 12, classes, generator=gen) < 0.35
    value = per_point_separation_loss(phi, multi, owners, classes).item()
    assert value == pytest.approx(_loop_per_point_separation(phi, multi, owners), rel=1e-12)


def test_prototype_losses_zero_in_shared_mode() -> None:
    phi = torch.rand(2, 6, 4, requires_grad=True)
    target = torch.randint(0, 3, (2, 6))
    owners = torch.full((4,), -1)
    for loss in (cluster_loss, separation_loss):
        value = loss(phi, target, owners, 3)
        assert value.item() == 0.0 and value.requires_grad


# -- total loss --------------------------------------------------------------------------------


def _model(task: str, prototypes: bool) -> XPointNet:
    torch.manual_seed(0)
    cfg = ModelConfig(
        backbone="tiny",
        feature_dim=8,
        task=task,
        prototypes=prototypes,  # type: ignore[arg-type]
        prototypes_per_class=1,
    )
    return XPointNet(cfg, TinyBackbone(8, 8))


def test_total_loss_multiclass_weighted_sum() -> None:
    model = _model("multiclass", True)
    labels = torch.zeros(2, 16, 18)
    labels[:, :5, 3] = 0.9  # openable
    labels[:, 5:8, 0] = 0.6  # grasp; the rest is No Label
    out = model(torch.randn(2, 16, 3))
    terms = total_loss(out, labels, model, LossConfig())
    assert set(terms) == {"loss", "ce", "dice", "cluster", "separation"}
    target = torch.full((2, 16), 18)
    target[:, :5] = 3
    target[:, 5:8] = 0
    ce, dice = multiclass_ce_dice(out.logits, target)
    owners = model.prototypes.prototype_class
    torch.testing.assert_close(terms["ce"], ce)
    torch.testing.assert_close(terms["dice"], dice)
    torch.testing.assert_close(  # the default form: ProtoPNet's per-point cluster loss
        terms["cluster"], per_point_cluster_loss(out.activations, target, owners, 19)
    )
    torch.testing.assert_close(
        terms["separation"], separation_loss(out.activations, target, owners, 19)
    )
    torch.testing.assert_close(terms["loss"], ce + dice + terms["cluster"] + terms["separation"])
    weighted = total_loss(
        out, labels, model, LossConfig(ce=2.0, dice=0.5, cluster=0.0, separation=3.0)
    )
    torch.testing.assert_close(weighted["loss"], 2 * ce + 0.5 * dice + 3 * terms["separation"])
    from xpoint.losses import support_purity_loss

    pure = total_loss(out, labels, model, LossConfig(purity=2.0))
    want = support_purity_loss(out.cosine, target, owners)
    torch.testing.assert_close(pure["purity"], want)
    torch.testing.assert_close(pure["loss"], terms["loss"] + 2 * want)


def test_total_loss_multilabel_and_baselines() -> None:
    labels = torch.rand(2, 16, 18) ** 3
    shared = _model("multilabel", True)
    out = shared(torch.randn(2, 16, 3))
    terms = total_loss(out, labels, shared, LossConfig())
    bce, dice = affordancenet_loss(torch.sigmoid(out.logits), labels)
    torch.testing.assert_close(terms["ce"], bce)
    torch.testing.assert_close(terms["dice"], dice)
    assert terms["cluster"].item() == 0.0 and terms["separation"].item() == 0.0
    torch.testing.assert_close(terms["loss"], bce + dice)
    for task in ("multiclass", "multilabel"):
        baseline = _model(task, False)
        terms = total_loss(baseline(torch.randn(2, 16, 3)), labels, baseline, LossConfig())
        assert set(terms) == {"loss", "ce", "dice"}
        torch.testing.assert_close(terms["loss"], terms["ce"] + terms["dice"])
    with pytest.raises(ValueError):
        total_loss(out, labels[..., :17], shared, LossConfig())


def test_support_purity_loss_matches_a_loop_over_shapes_and_prototypes() -> None:
    from xpoint.losses import support_purity_loss

    gen = torch.Generator().manual_seed(3)
    cos = torch.rand(4, 30, 5, generator=gen) * 2 - 1
    target = torch.randint(0, 3, (4, 30), generator=gen)
    owners = torch.tensor([0, 1, 2, -1, 0])
    t = 0.05
    per_prototype = []
    for j in range(5):
        if int(owners[j]) < 0:
            continue
        peaks = torch.tensor([float(cos[b, :, j].max()) / t for b in range(4)])
        shape_w = torch.softmax(peaks, 0)
        total = 0.0
        for b in range(4):
            w = torch.softmax(cos[b, :, j] / t, 0)
            total += float(shape_w[b]) * float((w * (target[b] == owners[j])).sum())
        per_prototype.append(total)
    want = 1.0 - sum(per_prototype) / len(per_prototype)
    got = float(support_purity_loss(cos, target, owners, temperature=t))
    assert abs(got - want) < 1e-5
    pure = torch.where((target == 0).unsqueeze(-1), 1.0, -1.0).expand(-1, -1, 5)
    assert float(support_purity_loss(pure, target, torch.zeros(5, dtype=torch.long))) < 1e-6


def test_support_consistency_loss_against_a_loop() -> None:
    """Every eligible (shape, prototype) pair counts alike: a loop oracle."""
    import math

    import torch

    from xpoint.losses import support_consistency_loss

    g = torch.Generator().manual_seed(3)
    cos = torch.rand(3, 60, 4, generator=g) * 2 - 1
    target = torch.randint(0, 3, (3, 60), generator=g)
    target[1] = 0  # class 1 and 2 absent from shape 1
    owners = torch.tensor([0, 1, 2, -1])
    k = max(1, round(0.05 * 60))
    total, count = 0.0, 0
    for b in range(3):
        for j, c in enumerate(owners.tolist()):
            if c < 0 or int((target[b] == c).sum()) < math.ceil(k / 2):
                continue
            w = torch.softmax(cos[b, :, j] / 0.05, dim=0)
            total += float(w[target[b] == c].sum())
            count += 1
    assert count < 9  # some pairs are not eligible
    got = support_consistency_loss(cos, target, owners)
    assert abs(float(got) - (1.0 - total / count)) < 1e-6
    # no eligible pair: zero, with a gradient path
    none = support_consistency_loss(cos, torch.full((3, 60), 5), owners)
    assert float(none) == 0.0
    # supports on the own class score better than supports elsewhere
    on = torch.where(target.unsqueeze(-1) == owners.view(1, 1, -1), 1.0, -1.0)
    assert float(support_consistency_loss(on, target, owners)) < 1e-6
    # (shape 1 is all class 0: there prototype 0's support cannot miss)
    assert float(support_consistency_loss(-on, target, owners)) > 0.8
