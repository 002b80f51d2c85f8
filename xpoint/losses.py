"""Training losses: the benchmark's BCE + Dice, multi-class CE + Dice, and the prototype losses.

- `affordancenet_loss`: 3D-AffordanceNet's `EstimationLoss` (reference notes section 3.1) on sigmoid
  outputs against soft targets, for the multi-label task.
- `multiclass_ce_dice`: cross-entropy over the 19 classes plus a Dice term on softmax
  probabilities against one-hot targets, for the paper's multi-class task: `stable` by default
  (`stable_dice_terms`), the benchmark's exact form on request.
- `diversity_loss`: penalises same-class anchors that point the same way (keeps prototypes
  distinct); `off_class_l1`: the last-layer phase's L1 on weights to other classes.
- `cluster_loss`, `separation_loss`: the paper's equations 1 and 2 on the prototype activations.
- `total_loss`: the weighted sum (all weights 1 = the paper's unweighted sum).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from xpoint.affordances import NUM_AFFORDANCES
from xpoint.data.transforms import multiclass_targets

if TYPE_CHECKING:
    from xpoint.config import LossConfig
    from xpoint.models.xpointnet import ModelOutput, XPointNet

_EPS = 1e-6
_DICE_CONSTANT = 1.5


def _check_same_shape(a: Tensor, b: Tensor, what: str) -> None:
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(
            f"{what}: expected two (B, N, A) tensors of the same shape, got "
            f"{tuple(a.shape)} and {tuple(b.shape)}"
        )


def _dice_terms(p: Tensor, y: Tensor) -> Tensor:
    """The benchmark's Dice term per class: sum_c mean_b (1.5 - Dpos[b, c] - Dneg[b, c]).

    Dpos[b, c] = (sum_n p y + 1e-6) / (sum_n (|p| + |y|) + 1e-6)       (no factor 2: Dpos <= 0.5)
    Dneg[b, c] = (sum_n (1-p)(1-y) + 1e-6) / (sum_n (2 - |p| - |y|) + 1e-6)

    Args:
        p, y: (B, N, C) probabilities and targets in [0, 1].
    """
    d_pos = ((p * y).sum(1) + _EPS) / ((p.abs() + y.abs()).sum(1) + _EPS)
    d_neg = (((1 - p) * (1 - y)).sum(1) + _EPS) / ((2 - p.abs() - y.abs()).sum(1) + _EPS)
    return (_DICE_CONSTANT - d_pos - d_neg).mean(0).sum()


def stable_dice_terms(p: Tensor, y: Tensor) -> Tensor:
    """The Dice term with 1e-6 in the denominators only: sum_c mean_b (1.5 - Dpos - Dneg).

    Dpos[b, c] = sum_n p y / (sum_n (|p| + |y|) + 1e-6)
    Dneg[b, c] = sum_n (1-p)(1-y) / (sum_n (2 - |p| - |y|) + 1e-6)

    Why: in the benchmark's form (`_dice_terms`) a class absent from a shape (y = 0 everywhere)
    has Dpos = 1e-6 / (sum p + 1e-6), which approaches 1 as the class's total probability goes to
    0: the loss pays up to 1.0 per absent class for pushing that class below 1e-6 everywhere.
    Under a softmax the head collects this for rare classes by lowering their logits on every
    point, so their probability never reaches the aIoU thresholds (aIoU ~ 0) while the ranking (AP)
    survives. Here an absent class has Dpos = 0 whatever p is: nothing rewards the collapse.
    Present classes get the benchmark's values up to 1e-6 / sum. Same argument shapes as
    `_dice_terms`.
    """
    d_pos = (p * y).sum(1) / ((p.abs() + y.abs()).sum(1) + _EPS)
    d_neg = ((1 - p) * (1 - y)).sum(1) / ((2 - p.abs() - y.abs()).sum(1) + _EPS)
    return (_DICE_CONSTANT - d_pos - d_neg).mean(0).sum()


DICE_FORMS = ("benchmark", "stable")


def dice_terms(p: Tensor, y: Tensor, form: str = "benchmark") -> Tensor:
    """The Dice term in `form`: "benchmark" (`_dice_terms`) or "stable" (`stable_dice_terms`)."""
    if form == "benchmark":
        return _dice_terms(p, y)
    if form == "stable":
        return stable_dice_terms(p, y)
    raise ValueError(f"dice form must be one of {', '.join(DICE_FORMS)}, got {form!r}")


def affordancenet_loss(probs: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
    """3D-AffordanceNet's `EstimationLoss` (gamma = 0), exactly.

    BCE  = sum_c mean_{b,n} [-y log(p + 1e-6) - (1 - y) log(1 - p + 1e-6)]
    DICE = sum_c mean_b (1.5 - Dpos[b, c] - Dneg[b, c])   (see `_dice_terms`)

    The Dice has no factor 2 in its numerator (so Dpos lies in [0, 0.5]) and the constant 1.5
    (changed from 1.0 in the benchmark's commit 65c5c57) does not affect gradients; both are kept to
    reproduce the benchmark's loss values. The benchmark's loss is BCE + 1.0 DICE.

    Args:
        probs: (B, N, A) sigmoid outputs.
        targets: (B, N, A) soft targets in [0, 1].

    Returns:
        (bce, dice), two scalars.
    """
    _check_same_shape(probs, targets, "affordancenet_loss")
    y = targets.to(probs.dtype)
    bce = (-y * torch.log(probs + _EPS) - (1 - y) * torch.log(1 - probs + _EPS)).mean((0, 1)).sum()
    return bce, _dice_terms(probs, y)


def multiclass_ce_dice(
    logits: Tensor, target: Tensor, dice_form: str = "stable"
) -> tuple[Tensor, Tensor]:
    """Cross-entropy plus a Dice term for the multi-class task.

    CE   = mean over all B*N points of -log softmax(logits)[target]
    DICE = sum_c mean_b (1.5 - Dpos[b, c] - Dneg[b, c]) with p = softmax(logits) (B, N, C) and
           y = one_hot(target, C), summed over all C classes (No Label included), in `dice_form`:
           "stable" (default, `stable_dice_terms`) or "benchmark" (`_dice_terms`, which collapses
           rare classes under the softmax; see `stable_dice_terms`).

    Args:
        logits: (B, N, C).
        target: (B, N) int64 class indices in [0, C).
        dice_form: "stable" or "benchmark".

    Returns:
        (ce, dice), two scalars.
    """
    if logits.ndim != 3 or target.shape != logits.shape[:2]:
        raise ValueError(
            f"multiclass_ce_dice: logits {tuple(logits.shape)} (B, N, C) and target "
            f"{tuple(target.shape)} (B, N) disagree"
        )
    num_classes = logits.shape[-1]
    ce = F.cross_entropy(logits.reshape(-1, num_classes), target.reshape(-1))
    probs = logits.softmax(-1)
    one_hot = F.one_hot(target, num_classes).to(probs.dtype)
    return ce, dice_terms(probs, one_hot, dice_form)


# -- prototype losses ---------------------------------------------------------------------------


def _membership(class_target: Tensor, num_classes: int) -> Tensor:
    """(B, N, K) bool: which points belong to which class.

    `class_target` is either (B, N) int64 class indices (the multi-class target) or already a
    (B, N, K) bool mask (multi-label: a point may belong to several classes).
    """
    if class_target.dtype == torch.bool:
        if class_target.ndim != 3 or class_target.shape[-1] != num_classes:
            raise ValueError(
                f"class membership mask has shape {tuple(class_target.shape)}, "
                f"expected (B, N, {num_classes})"
            )
        return class_target
    if class_target.ndim != 2:
        raise ValueError(f"class_target has shape {tuple(class_target.shape)}, expected (B, N)")
    return F.one_hot(class_target.long(), num_classes).bool()


def _checked(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> tuple[Tensor, Tensor]:
    """The prototype losses' inputs checked: (prototype_class, (B, N, K) bool membership), both on
    the activations' device."""
    if activations.ndim != 3:
        raise ValueError(f"activations have shape {tuple(activations.shape)}, expected (B, N, P)")
    member = _membership(class_target, num_classes).to(activations.device)
    if member.shape[:2] != activations.shape[:2]:
        raise ValueError(
            f"activations {tuple(activations.shape)} and class target "
            f"{tuple(class_target.shape)} disagree on (B, N)"
        )
    return prototype_class.to(activations.device), member


def _owns_prototypes(prototype_class: Tensor, num_classes: int) -> Tensor:
    """(K,) bool: which of the K classes own at least one (class-specific) prototype."""
    owns = torch.zeros(num_classes, dtype=torch.bool, device=prototype_class.device)
    owns[prototype_class[(prototype_class >= 0) & (prototype_class < num_classes)]] = True
    return owns


def _group_max(activations: Tensor, prototype_class: Tensor, num_classes: int) -> Tensor:
    """(B, N, K + 1): per point, the max activation over the prototypes of each class.

    Column K collects the shared prototypes (class -1). Classes without prototypes hold -inf.
    """
    group = torch.where(prototype_class < 0, num_classes, prototype_class).to(activations.device)
    index = group.expand(*activations.shape[:-1], -1)
    init = activations.new_full((*activations.shape[:-1], num_classes + 1), -torch.inf)
    return init.scatter_reduce(-1, index, activations, reduce="amax", include_self=True)


def _prototype_terms(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int, own: bool
) -> Tensor:
    """The inner part of equations 1 (own=True) and 2 (own=False), averaged.

    For every shape i and class a that owns prototypes and is present in shape i:
    m[i, a] = max over points n of class a, max over prototypes j of class a (own) or not of class a
    (not own), of phi[i, n, j]; then the mean over those classes per shape, then over shapes.
    """
    prototype_class, member = _checked(activations, class_target, prototype_class, num_classes)
    groups = _group_max(activations, prototype_class, num_classes)  # (B, N, K + 1)
    if own:
        per_point = groups[..., :num_classes]
    else:
        # max over every group except a's own: the best group unless that is a, then the second
        top = groups.topk(2, dim=-1)
        classes = torch.arange(num_classes, device=activations.device)
        first_is_own = top.indices[..., :1] == classes
        per_point = torch.where(first_is_own, top.values[..., 1:2], top.values[..., :1])
    masked = torch.where(member, per_point, torch.full_like(per_point, -torch.inf))
    per_class = masked.amax(dim=1)  # (B, K)
    has_prototypes = _owns_prototypes(prototype_class, num_classes)
    valid = member.any(dim=1) & has_prototypes & torch.isfinite(per_class)
    values = torch.where(valid, per_class, torch.zeros_like(per_class))
    count = valid.sum(dim=1)
    shapes = count > 0
    if not bool(shapes.any()):
        return activations.sum() * 0.0
    per_shape = values.sum(dim=1)[shapes] / count[shapes]
    return per_shape.mean()


def cluster_loss(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> Tensor:
    """The paper's cluster loss (equation 1), vectorised.

    L_clst = -1/|I| sum_i 1/|A_i| sum_{a in A_i} max_{p in P_a} max_{n in Z_{i,a}} phi(z_{i,n}, p)

    where A_i are the classes that own prototypes and have points in shape i, and Z_{i,a} are
    those points. Shapes with no such class are left out of the mean (0 if none is left).
    In shared-prototype mode (every prototype_class == -1) no class owns a prototype, the loss is
    undefined and this returns 0.

    Args:
        activations: (B, N, P) prototype activations phi.
        class_target: (B, N) int64 class per point, or a (B, N, K) bool membership mask
            (multi-label, class-specific prototypes).
        prototype_class: (P,) int64 class of each prototype (-1 = shared).
        num_classes: K, the number of classes the targets index.

    Returns:
        A scalar, <= 0.
    """
    return -_prototype_terms(activations, class_target, prototype_class, num_classes, own=True)


def per_prototype_cluster_loss(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> Tensor:
    """A cluster loss that reaches every prototype, not only the best one of each class.

    L = -1/|I| sum_i 1/|P_i| sum_{p in P_i} max_{n in Z_{i,a(p)}} phi(z_{i,n}, p)

    where P_i are the class-specific prototypes whose class a(p) has points in shape i. The
    paper's loss (`cluster_loss`) takes the max over a class's prototypes too, so only the one
    prototype that already fires best on a class gets a gradient and the others of the class can
    stay dead; here each prototype is pulled towards its own best point of its class.
    Arguments as `cluster_loss`; returns 0 when no prototype has a class present.

    Returns:
        A scalar, <= 0.
    """
    prototype_class, member = _checked(activations, class_target, prototype_class, num_classes)
    owned = (prototype_class >= 0) & (prototype_class < num_classes)
    if not bool(owned.any()):
        return activations.sum() * 0.0
    acts = activations[..., owned]  # (B, N, P')
    own_member = member[..., prototype_class[owned]]  # (B, N, P'): point n is of p's class
    best = torch.where(own_member, acts, torch.full_like(acts, -torch.inf)).amax(dim=1)
    valid = own_member.any(dim=1)  # (B, P')
    values = torch.where(valid, best, torch.zeros_like(best))
    count = valid.sum(dim=1)
    shapes = count > 0
    if not bool(shapes.any()):
        return activations.sum() * 0.0
    return -(values.sum(dim=1)[shapes] / count[shapes]).mean()


def per_point_cluster_loss(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> Tensor:
    """ProtoPNet's form of the cluster loss: every point is pulled towards its best own prototype.

    L = -1/|I| sum_i 1/|Z_i| sum_{n in Z_i} max_{p in P_{a(n)}} phi(z_{i,n}, p)

    where Z_i are the points of shape i whose class owns prototypes (a multi-label point counts
    once per such class). The paper's loss (`cluster_loss`) pulls one point per class and shape;
    this one pulls all of them, so a class's points gather around its anchors and the push (which
    moves each anchor onto its nearest training point) changes little. Arguments as
    `cluster_loss`; 0 when no point has a class with prototypes.

    Returns:
        A scalar, <= 0.
    """
    prototype_class, member = _checked(activations, class_target, prototype_class, num_classes)
    has_prototypes = _owns_prototypes(prototype_class, num_classes)
    groups = _group_max(activations, prototype_class, num_classes)[..., :num_classes]
    valid = member & has_prototypes  # (B, N, K)
    values = torch.where(valid, groups, torch.zeros_like(groups)).sum(dim=(1, 2))
    count = valid.sum(dim=(1, 2))
    shapes = count > 0
    if not bool(shapes.any()):
        return activations.sum() * 0.0
    return -(values[shapes] / count[shapes]).mean()


def separation_loss(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> Tensor:
    """The paper's separation loss (equation 2), vectorised.

    L_sep = 1/|I| sum_i 1/|A_i| sum_{a in A_i} max_{p not in P_a} max_{n in Z_{i,a}} phi(z_{i,n}, p)

    with A_i and Z_{i,a} as in `cluster_loss`. Returns 0 in shared-prototype mode. Arguments as
    `cluster_loss`.

    Returns:
        A scalar, >= 0.
    """
    return _prototype_terms(activations, class_target, prototype_class, num_classes, own=False)


def per_point_separation_loss(
    activations: Tensor, class_target: Tensor, prototype_class: Tensor, num_classes: int
) -> Tensor:
    """The per-point form of the separation loss: every point is pushed away from its most
    active prototype of another class.

    L = 1/|I| sum_i 1/|Z_i| sum_{n in Z_i} max_{p not in P_{a(n)}} phi(z_{i,n}, p)

    with Z_i as in `per_point_cluster_loss` (the counterpart of that loss, as `separation_loss`
    is of `cluster_loss`). The paper's form pushes one point per class and shape; this pushes all,
    so a prototype's neighbourhood in feature space holds points of its own class (its purity).
    Arguments as `cluster_loss`; 0 when no point has a class with prototypes.

    Returns:
        A scalar, >= 0.
    """
    prototype_class, member = _checked(activations, class_target, prototype_class, num_classes)
    has_prototypes = _owns_prototypes(prototype_class, num_classes)
    groups = _group_max(activations, prototype_class, num_classes)  # (B, N, K + 1)
    top = groups.topk(2, dim=-1)
    classes = torch.arange(num_classes, device=activations.device)
    first_is_own = top.indices[..., :1] == classes  # (B, N, K)
    other = torch.where(first_is_own, top.values[..., 1:2], top.values[..., :1])
    valid = member & has_prototypes & torch.isfinite(other)
    values = torch.where(valid, other, torch.zeros_like(other)).sum(dim=(1, 2))
    count = valid.sum(dim=(1, 2))
    shapes = count > 0
    if not bool(shapes.any()):
        return activations.sum() * 0.0
    return (values[shapes] / count[shapes]).mean()


def diversity_loss(anchors: Tensor, prototype_class: Tensor, margin: float = 0.0) -> Tensor:
    """Mean over same-class pairs (j != k) of relu(cos(alpha_j, alpha_k) - margin)^2.

    Zero when every two anchors of a class are at least 90 degrees apart (margin 0); shared
    prototypes (class -1) are left out. Keeps a class's prototypes from collapsing onto one
    direction (the duplicates a push then turns into identical prototypes).

    Args:
        anchors: (P, D) unit anchors.
        prototype_class: (P,) int64.
    """
    cls = prototype_class.to(anchors.device)
    same = (cls.unsqueeze(0) == cls.unsqueeze(1)) & (cls >= 0).unsqueeze(0)
    same &= ~torch.eye(len(cls), dtype=torch.bool, device=anchors.device)
    if not bool(same.any()):
        return anchors.sum() * 0.0
    cos = anchors @ anchors.T
    return torch.relu(cos[same] - margin).pow(2).mean()


def off_class_l1(weight: Tensor, prototype_class: Tensor) -> Tensor:
    """Sum of |w[c, j]| over classes c other than prototype j's own (ProtoPNet's last layer).

    Args:
        weight: (C, P) head weights.
        prototype_class: (P,) int64 (-1 = shared: those columns are left out).
    """
    cls = prototype_class.to(weight.device)
    own = cls.unsqueeze(0) == torch.arange(weight.shape[0], device=weight.device).unsqueeze(1)
    off = ~own & (cls >= 0).unsqueeze(0)
    return (weight.abs() * off).sum()


def _soft_support(
    scaled: Tensor, class_target: Tensor, prototype_class: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """What both support terms share, from scaled = cos / temperature (B, N, P): the
    prototypes' classes (P,) on its device, the own-class mask (B, N, P) and each prototype's
    soft purity per shape (B, P), the weight softmax over the shape's points puts on points of
    its class."""
    cls = prototype_class.to(scaled.device)
    own = (class_target.unsqueeze(-1) == cls.view(1, 1, -1)).to(scaled.dtype)
    purity = (torch.softmax(scaled, dim=1) * own).sum(1)
    return cls, own, purity


def support_purity_loss(
    cosine: Tensor, class_target: Tensor, prototype_class: Tensor, temperature: float = 0.05
) -> Tensor:
    """1 - a soft form of the audit's purity, averaged over class-specific prototypes.

    For prototype j in shape b the support is soft: w = softmax over the shape's points of
    cos / temperature, and its purity the weight w puts on points of j's class; shapes are
    weighted by softmax over the batch of their peak cosine / temperature (the audit averages
    the shapes where the prototype peaks highest, `xpoint.explain.audit.purity`).

    Args:
        cosine: (B, N, P) cosines of points to anchors.
        class_target: (B, N) int64 multi-class target.
        prototype_class: (P,) int64 (-1 = shared: left out).

    Returns:
        A scalar in [0, 1]; 0 when no prototype has a class.
    """
    scaled = cosine / temperature
    cls, _, purity = _soft_support(scaled, class_target, prototype_class)
    keep = cls >= 0
    if not bool(keep.any()):
        return cosine.sum() * 0.0
    shape_weight = torch.softmax(scaled.amax(1), dim=0)  # (B, P)
    return 1.0 - (shape_weight * purity).sum(0)[keep].mean()


def support_consistency_loss(
    cosine: Tensor,
    class_target: Tensor,
    prototype_class: Tensor,
    support_fraction: float = 0.05,
    temperature: float = 0.05,
) -> Tensor:
    """1 - a soft form of the audit's consistency, averaged over (shape, prototype) pairs in
    which the prototype's class is present.

    The support is soft as in `support_purity_loss` (softmax over the shape's points of
    cos / temperature), but every eligible shape counts alike, as in the audit's consistency
    (`xpoint.explain.audit.stability`): a pair counts when the shape has at least
    ceil(k / 2) points of the class, k = max(1, round(support_fraction x N)).

    Args:
        cosine: (B, N, P) cosines of points to anchors.
        class_target: (B, N) int64 multi-class target.
        prototype_class: (P,) int64 (-1 = shared: left out).

    Returns:
        A scalar in [0, 1]; 0 when no pair is eligible.
    """
    cls, own, purity = _soft_support(cosine / temperature, class_target, prototype_class)
    k = max(1, round(support_fraction * cosine.shape[1]))
    eligible = (own.sum(1) >= math.ceil(k / 2)) & (cls >= 0).view(1, -1)  # (B, P)
    if not bool(eligible.any()):
        return cosine.sum() * 0.0
    return 1.0 - purity[eligible].mean()


CLUSTER_FORMS = {
    "paper": cluster_loss,
    "per_prototype": per_prototype_cluster_loss,
    "per_point": per_point_cluster_loss,
}
"""`loss.cluster_form` -> the cluster loss it names."""

SEPARATION_FORMS = {"paper": separation_loss, "per_point": per_point_separation_loss}
"""`loss.separation_form` -> the separation loss it names."""


def resolve_dice_form(form: str, task: str) -> str:
    """`auto` -> stable for the multi-class head, the benchmark's form for multi-label."""
    if form == "auto":
        return "stable" if task == "multiclass" else "benchmark"
    return form


def total_loss(
    output: ModelOutput, batch_labels: Tensor, model: XPointNet, weights: LossConfig
) -> dict[str, Tensor]:
    """The training objective of `model` on one batch.

    The Dice form is `weights.dice_form` (`auto`: stable for multi-class, the benchmark's for
    multi-label; `resolve_dice_form`); `weights.diversity` > 0 adds `diversity_loss`.
    Multi-class: CE + Dice (`multiclass_ce_dice`) against `multiclass_targets(labels)` (No Label
    when no affordance reaches 0.5), cluster and separation over the 19 classes.
    Multi-label: the benchmark's BCE + Dice (`affordancenet_loss`, reported as "ce") on
    sigmoid(logits) against the soft labels; with class-specific prototypes the prototype losses use
    the binarised labels (>= 0.5) as membership (a point may belong to several classes).
    Baselines (no prototypes) have only the task terms. With shared prototypes cluster and
    separation are undefined: they are reported as 0 and left out of the total.

    Args:
        output: the model's `ModelOutput` (logits (B, N, C), activations (B, N, P) or None).
        batch_labels: (B, N, 18) soft affordance labels.
        model: the `XPointNet` that produced `output`.
        weights: `LossConfig` weights of ce, dice, cluster, separation.

    Returns:
        {"loss", "ce", "dice"} plus {"cluster", "separation"} for prototype models; scalars.
    """
    logits = output.logits
    if batch_labels.shape != (*logits.shape[:2], NUM_AFFORDANCES):
        raise ValueError(
            f"total_loss: labels have shape {tuple(batch_labels.shape)}, expected "
            f"{(*logits.shape[:2], NUM_AFFORDANCES)}"
        )
    labels = batch_labels.to(device=logits.device, dtype=logits.dtype)
    if model.task == "multiclass":
        class_target = multiclass_targets(labels)
        form = resolve_dice_form(getattr(weights, "dice_form", "auto"), "multiclass")
        ce, dice = multiclass_ce_dice(logits, class_target, form)
    else:
        form = resolve_dice_form(getattr(weights, "dice_form", "auto"), "multilabel")
        probs = torch.sigmoid(logits)
        ce, _ = affordancenet_loss(probs, labels)
        dice = dice_terms(probs, labels.to(probs.dtype), form)
        class_target = labels >= 0.5
    terms = {"ce": ce, "dice": dice}
    total = weights.ce * ce + weights.dice * dice
    prototypes = model.prototypes
    if prototypes is not None:
        if output.activations is None:
            raise ValueError("total_loss: a prototype model's output must carry activations")
        if bool((prototypes.prototype_class >= 0).any()):
            args = (output.activations, class_target, prototypes.prototype_class, model.num_classes)
            cluster = CLUSTER_FORMS[getattr(weights, "cluster_form", "paper")]
            terms["cluster"] = cluster(*args)
            separation = SEPARATION_FORMS[getattr(weights, "separation_form", "paper")]
            terms["separation"] = separation(*args)
            total = (
                total
                + weights.cluster * terms["cluster"]
                + weights.separation * terms["separation"]
            )
        else:
            zero = logits.new_zeros(())
            terms["cluster"] = zero
            terms["separation"] = zero
        if getattr(weights, "diversity", 0.0) > 0:
            terms["diversity"] = diversity_loss(prototypes.anchors, prototypes.prototype_class)
            total = total + weights.diversity * terms["diversity"]
        if getattr(weights, "purity", 0.0) > 0 and output.cosine is not None:
            if model.task != "multiclass":
                raise ValueError("total_loss: loss.purity needs the multi-class head")
            terms["purity"] = support_purity_loss(
                output.cosine.float(), class_target, prototypes.prototype_class
            )
            total = total + weights.purity * terms["purity"]
    return {"loss": total, **terms}
