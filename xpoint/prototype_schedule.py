"""The prototype training schedule of ProtoPNet-family models, as `xpoint train` runs it.

    warm-up (head frozen) -> joint (everything) -> push -> last layer (head only) -> joint -> ...

- **anchor initialisation** (`train.init_anchors: data`, fresh runs only): before epoch 1 every
  anchor is put on a training point of its class (`init_anchors_from_data`).
- **warm-up** (`train.warmup_epochs`): backbone and prototypes train, the head stays at its
  initialisation (+s own class, -s/2 others, s = `model.head_init`), so prototypes first learn
  to fire on their class.
- **joint**: every parameter trains on the full loss.
- **push** (after each epoch in `train.push_epochs`, and after the last one when
  `train.push_at_end`): every prototype is projected onto its max-cosine training point of its
  class and (mu, sigma) are refitted (`xpoint.models.push.push_prototypes`); prototypes dead on the
  selection holdout can be re-seeded first (`train.reseed_dead`, `reseed_prototypes`).
- **last layer** (`train.last_layer_epochs` after each push): the head (and, with
  `train.last_layer_sigma`, each prototype's sigma) trains on CE + Dice plus
  `loss.last_layer_l1` times the L1 of the weights from a prototype to classes other than its
  own (`xpoint.losses.off_class_l1`), on cosines computed once with the frozen model (no
  augmentation: backbone and anchors do not change in this phase, so every anchor stays on its
  training point and the model stays projected). With `train.last_layer_add_on` the add-on
  layer trains too, on backbone features computed once; every anchor is then *tied* to its
  source point (the add-on's output at that point's backbone feature, recomputed each step and
  written back at the end), so the model still explains with exactly its training points.
- **head only** (`train.head_epochs`, after the other phases of a push): the head alone again,
  on the final activations (`head_only`).

Everything is seeded by (seed, epoch), so a resumed run repeats it exactly.
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch
from torch import Tensor

from xpoint.models.push import candidate_mask, push_prototypes


def phase(epoch: int, cfg: Any) -> str:
    """`warmup` or `joint` for a training epoch (1-based)."""
    return "warmup" if epoch <= cfg.train.warmup_epochs else "joint"


def pushes_after(epoch: int, cfg: Any) -> bool:
    """Whether a push (and a last-layer phase) follows epoch `epoch`."""
    return epoch in set(cfg.train.push_epochs) or (
        cfg.train.push_at_end and epoch == cfg.train.epochs
    )


def has_pushes(cfg: Any) -> bool:
    """Whether the schedule pushes at all (then best.pt is chosen among the pushed states)."""
    return bool(cfg.model.prototypes) and (
        bool(cfg.train.push_at_end) or bool(cfg.train.push_epochs)
    )


def set_head_trainable(model: Any, trainable: bool) -> None:
    """Freeze (warm-up) or release the prototype head."""
    for p in model.head.parameters():
        p.requires_grad_(trainable)


@torch.no_grad()
def reseed_prototypes(
    model: Any, dataset: Any, dead: list[int], *, batch_size: int, device: Any
) -> list[int]:
    """Move each dead prototype's anchor onto the candidate point of its class that its class's
    prototypes cover worst (lowest max cosine), from distinct shapes per class.

    Returns:
        The prototypes moved.
    """
    from torch.utils.data import DataLoader

    from xpoint.models.topk import RunningTopK

    protos = model.prototypes
    if not dead:
        return []
    cls = protos.prototype_class.to(device)
    k = int(max(torch.bincount(cls[cls >= 0]).max().item(), 1))
    worst = RunningTopK(protos.num_prototypes, k, vector_dim=protos.dim, device=device)
    same = cls.unsqueeze(0) == cls.unsqueeze(1)  # (P, P)
    start = 0
    model.eval()
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        xyz = batch["points"].to(device)
        out = model(xyz)
        # per point and prototype j: the best cosine among j's class's prototypes
        cover = (out.cosine.unsqueeze(-1) + torch.where(same, 0.0, -math.inf)).amax(-2)
        mask = candidate_mask(batch["labels"].to(device), protos.prototype_class, model.task)
        index = torch.arange(start, start + xyz.shape[0], device=device)
        start += xyz.shape[0]
        worst.update((-cover.double()).masked_fill(~mask, -math.inf), index, vectors=out.features)
    moved: list[int] = []
    used: dict[int, int] = {}
    vectors = worst.vectors
    assert vectors is not None  # kept: update() was given vectors
    for j in dead:
        c = int(protos.prototype_class[j])
        r = used.get(c, 0)
        if c < 0 or r >= k or int(worst.shape[j, r]) < 0:
            continue
        protos.set_anchor(j, vectors[j, r].to(protos.anchor_param.dtype))
        used[c] = r + 1
        moved.append(j)
    return moved


INIT_SHAPES = 64
"""How many training shapes (the first ones) `init_anchors_from_data` picks its points from."""


@torch.no_grad()
def _start_add_on_statistics(
    model: Any, subset: Any, batch_size: int, device: Any, standardise: bool = False
) -> None:
    """Give the add-on layer's BatchNorm (when it has one) the per-channel mean and variance of
    the backbone's features over `subset`, so that the anchors chosen next are chosen among
    centred features (untrained ReLU features are nearly parallel: anchors picked among them
    start as near-duplicates, cosine > 0.95). Without a BatchNorm and with `standardise`
    (`train.init_add_on: standardise`), the linear map itself is rescaled and shifted once so
    that it sees standardised features: x -> W (x - mean) / std + b."""
    from torch.utils.data import DataLoader

    add_on = getattr(model, "add_on", None)
    norm = getattr(add_on, "norm", None)
    stats = (norm.running_mean, norm.running_var) if norm is not None else (None, None)
    has_norm = stats[0] is not None and stats[1] is not None
    if add_on is None or not (has_norm or standardise):
        return
    feats = [
        model.backbone(batch["points"].to(device)).float().flatten(0, 1)
        for batch in DataLoader(subset, batch_size=batch_size, shuffle=False)
    ]
    z = torch.cat(feats)
    running_mean, running_var = stats
    if running_mean is not None and running_var is not None:
        running_mean.copy_(z.mean(0))
        running_var.copy_(z.var(0))
        return
    # no BatchNorm: fold the standardisation into the linear map once (data-dependent init)
    mean, std = z.mean(0), z.std(0).clamp(min=1e-6)
    weight = add_on.weight / std.to(add_on.weight)
    add_on.bias.sub_(weight @ mean.to(weight))
    add_on.weight.copy_(weight)


@torch.no_grad()
def init_anchors_from_data(model: Any, dataset: Any, cfg: Any, *, device: Any) -> dict[str, Any]:
    """`train.init_anchors: data`: before the first epoch, put every anchor on a training point of
    its class, the P_a anchors of a class on points as different as the class offers.

    Backbone features are often confined to a cone (PointNet++'s are ReLU outputs, >= 0), where
    randomly initialised anchors are not; starting on real features lets the cluster loss pull
    a class's points onto its anchors from the first step, so the pushes later move them little.
    Per class, among its points in the first `INIT_SHAPES` training shapes: the first anchor is
    the point nearest (cosine) the class's mean direction, each next one the point least similar
    to the anchors chosen so far (farthest-point sampling on the sphere), so that same-class
    prototypes do not start as duplicates (identical prototypes get identical gradients except
    where one is the max, and stay duplicates). mu and sigma are kept.

    Returns:
        JSON-able: `unprojected` (prototypes whose class has no point in those shapes).
    """
    from torch.utils.data import DataLoader, Subset

    protos = model.prototypes
    model.eval()
    subset = Subset(dataset, range(min(INIT_SHAPES, len(dataset))))
    standardise = getattr(cfg.train, "init_add_on", "keep") == "standardise"
    _start_add_on_statistics(model, subset, cfg.train.eval_batch_size, device, standardise)
    feats, targets = [], []
    for batch in DataLoader(subset, batch_size=cfg.train.eval_batch_size, shuffle=False):
        out = model(batch["points"].to(device))
        feats.append(torch.nn.functional.normalize(out.features.float(), dim=-1).flatten(0, 1))
        cls = candidate_mask(batch["labels"].to(device), protos.prototype_class, model.task)
        targets.append(cls.flatten(0, 1))  # (B*N, P): point n is a candidate of prototype j
    z, candidates = torch.cat(feats), torch.cat(targets)
    unprojected = []
    for c in protos.prototype_class.unique().tolist():
        members = (protos.prototype_class == c).nonzero().flatten().tolist()
        pool = z[candidates[:, members[0]]]
        if len(pool) == 0:
            unprojected.extend(members)
            continue
        mean = torch.nn.functional.normalize(pool.mean(0), dim=0)
        chosen = [int((pool @ mean).argmax())]
        nearest = pool @ pool[chosen[0]]  # each point's max cosine to the chosen anchors
        for _ in members[1:]:
            chosen.append(int(nearest.argmin()))
            nearest = torch.maximum(nearest, pool @ pool[chosen[-1]])
        for j, i in zip(members, chosen, strict=True):
            protos.set_anchor(j, pool[i].to(protos.anchor_param.dtype))
    model.train()
    return {"unprojected": sorted(unprojected)}


def push(model: Any, dataset: Any, cfg: Any, *, device: Any, dead: list[int]) -> dict[str, Any]:
    """Re-seed the dead (when configured), then push every prototype (in place).

    Returns:
        JSON-able: `reseeded`, `duplicate_sources` (groups sharing a source point),
        `unprojected` (prototypes without candidates), `sources` (`shape` and `point`: each
        prototype's source, a push-set shape index and a point index of it).
    """
    bs = cfg.train.eval_batch_size
    reseeded = (
        reseed_prototypes(model, dataset, dead, batch_size=bs, device=device)
        if cfg.train.reseed_dead
        else []
    )
    sources = push_prototypes(
        model,
        dataset,
        refit=cfg.train.push_refit,
        select=cfg.train.push_select,
        batch_size=bs,
        device=device,
    )
    has = sources["has_candidates"]
    return {
        "reseeded": reseeded,
        "duplicate_sources": sources["duplicates"],
        "unprojected": [j for j in range(len(has)) if not bool(has[j])],
        "sources": {
            "shape": [int(v) for v in sources["shape"].tolist()],
            "point": [int(v) for v in sources["point"].tolist()],
        },
    }


@torch.no_grad()
def _cached_backbone(model: Any, dataset: Any, batch_size: int, device: Any) -> tuple:
    """(backbone features (S, N, D), labels (S, N, 18)) of the frozen model over `dataset`."""
    from torch.utils.data import DataLoader

    model.eval()
    feats, labels = [], []
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        feats.append(model.backbone_features(batch["points"].to(device)))
        labels.append(batch["labels"].to(device))
    return torch.cat(feats), torch.cat(labels)


TIE_TOLERANCE = 1e-4
"""How far below 1 a pushed anchor's cosine to its source point's feature may fall (float32
rounding of a batched pass) and still count as on it."""


@torch.no_grad()
def tied_sources(model: Any, features: Tensor) -> tuple[Tensor, Tensor]:
    """Each prototype's source among the cached backbone features: (P, D) the backbone feature
    of the point whose add-on output is most similar to the anchor, and (P,) bool, whether that
    similarity is 1 up to float rounding (the anchor was pushed onto a point of this set)."""
    protos = model.prototypes
    flat = features.reshape(-1, features.shape[-1])
    anchors = protos.anchors.detach().float()
    best = torch.full((len(anchors),), -2.0, device=flat.device)
    where = torch.zeros(len(anchors), dtype=torch.long, device=flat.device)
    for lo in range(0, len(flat), 1 << 16):
        z = torch.nn.functional.normalize(model.add_on(flat[lo : lo + (1 << 16)]), dim=-1)
        value, idx = (z @ anchors.T).max(0)
        better = value > best
        best = torch.where(better, value, best)
        where = torch.where(better, idx + lo, where)
    return flat[where], best >= 1.0 - TIE_TOLERANCE


TIE_MARGIN = 0.85
TIE_SPREAD = 100.0
"""With tied anchors the add-on could fold a class's anchors onto one direction (duplicates,
`xpoint.health`: cosine > 0.95); the phase adds `TIE_SPREAD` times the sum over same-class
pairs of relu(cosine - `TIE_MARGIN`)^2 (`xpoint.losses.diversity_loss` times the pair count;
zero while a class's anchors keep cosine <= 0.85 to each other)."""


def same_class_pairs(owners: Tensor) -> int:
    """How many ordered pairs (j != k) of class-specific prototypes share a class: the tie's
    spread term is `xpoint.losses.diversity_loss` (their mean) times this, their sum."""
    same = (owners.unsqueeze(0) == owners.unsqueeze(1)) & (owners >= 0)
    return int(same.sum()) - int((owners >= 0).sum())


def _tied_anchors(model: Any, sources: Tensor, tied: Tensor) -> Tensor:
    """(P, D) unit anchors: the add-on's outputs at the tied sources, the others as they are."""
    fixed = model.prototypes.anchors.detach().float()
    moving = torch.nn.functional.normalize(model.add_on(sources), dim=-1)
    return torch.where(tied.unsqueeze(1), moving, fixed)


@torch.no_grad()
def _cached_cosines(model: Any, dataset: Any, batch_size: int, device: Any) -> tuple:
    """(cosines (S, N, P), labels (S, N, 18)) of the frozen model over `dataset`."""
    from torch.utils.data import DataLoader

    model.eval()
    cosines, labels = [], []
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        out = model(batch["points"].to(device))
        cosines.append(out.cosine.float())
        labels.append(batch["labels"].to(device))
    return torch.cat(cosines), torch.cat(labels)


class _TiedAddOn:
    """The tied add-on of the last-layer phase (`train.last_layer_add_on`, module docstring):
    the push set's backbone features (S, N, D), each prototype's source feature (P, D), and per
    batch the activations and the penalty that `last_layer` adds times `TIE_SPREAD`: the
    same-class spread (`TIE_MARGIN`) plus `train.last_layer_purity` times
    `xpoint.losses.support_purity_loss` and `train.last_layer_consistency` times
    `xpoint.losses.support_consistency_loss`."""

    def __init__(self, model: Any, dataset: Any, cfg: Any, device: Any) -> None:
        self.model = model
        self.features, self.labels = _cached_backbone(
            model, dataset, cfg.train.eval_batch_size, device
        )
        self.sources, self.tied = tied_sources(model, self.features)
        self.pairs = same_class_pairs(model.prototypes.prototype_class)
        self.purity = float(cfg.train.last_layer_purity)
        self.consistency = float(cfg.train.last_layer_consistency)
        self.lr = cfg.train.last_layer_add_on_lr

    def param_group(self) -> dict[str, Any]:
        group: dict[str, Any] = {"params": list(self.model.add_on.parameters())}
        if self.lr is not None:
            group["lr"] = float(self.lr)
        return group

    def activations(self, idx: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, P) activations of shapes `idx` and the penalty (a scalar)."""
        from xpoint.data.transforms import multiclass_targets
        from xpoint.losses import (
            diversity_loss,
            support_consistency_loss,
            support_purity_loss,
        )

        model, protos = self.model, self.model.prototypes
        z = torch.nn.functional.normalize(model.add_on(self.features[idx]), dim=-1)
        anchors = _tied_anchors(model, self.sources, self.tied)
        cos = (z @ anchors.T).clamp(-1.0, 1.0)
        spread = diversity_loss(anchors, protos.prototype_class, TIE_MARGIN) * self.pairs
        if self.purity or self.consistency:
            target = multiclass_targets(self.labels[idx])
            owners = protos.prototype_class
            if self.purity:
                spread = spread + self.purity * support_purity_loss(cos, target, owners)
            if self.consistency:
                spread = spread + self.consistency * support_consistency_loss(cos, target, owners)
        return torch.exp(protos.log_density(cos)), spread

    @torch.no_grad()
    def logits(self, snapshot: tuple[Any, Any], batch_size: int) -> Tensor:
        """(S, N, C) logits over the push set of `snapshot`'s prototype layer and head
        (`prediction_snapshot`) on this add-on."""
        protos, head = snapshot
        anchors = protos.anchors.detach().float()
        out = []
        for lo in range(0, len(self.features), batch_size):
            z = self.model.add_on(self.features[lo : lo + batch_size])
            cos = (torch.nn.functional.normalize(z, dim=-1) @ anchors.T).clamp(-1.0, 1.0)
            out.append(head(torch.exp(protos.log_density(cos))).float())
        return torch.cat(out)

    @torch.no_grad()
    def finish(self) -> None:
        """Every tied anchor onto its source point's feature under the trained add-on."""
        protos = self.model.prototypes
        anchors = _tied_anchors(self.model, self.sources, self.tied)
        for j in torch.nonzero(self.tied).flatten().tolist():
            protos.set_anchor(j, anchors[j].to(protos.anchor_param.dtype))
        for p in self.model.add_on.parameters():
            p.grad = None


def _last_layer_weights(cfg: Any, model: Any, moving: bool) -> tuple[Any, Any]:
    """The loss weights of the phase and what `total_loss` reads as the model: cluster and
    separation only where the activations can change (`moving`) and are asked for."""
    from xpoint.config import replace

    terms = {
        "cluster": float(cfg.train.last_layer_cluster),
        "separation": float(cfg.train.last_layer_separation),
    }
    if not moving:  # the activations are constants here
        terms = {"cluster": 0.0, "separation": 0.0}
    weights = replace(cfg.loss, diversity=0.0, **terms)
    return weights, model if any(terms.values()) else cast(Any, _HeadOnly(model))


def prediction_snapshot(model: Any) -> tuple[Any, Any]:
    """Copies of the model's prototype layer and head, taken before a push: the teacher of
    `train.last_layer_distill` (the joint-trained model's predictions, which the push changes)."""
    import copy

    return copy.deepcopy(model.prototypes), copy.deepcopy(model.head)


def last_layer(
    model: Any,
    dataset: Any,
    cfg: Any,
    *,
    device: Any,
    epoch: int,
    teacher: tuple[Any, Any] | None = None,
) -> list[dict[str, float]]:
    """`cfg.train.last_layer_epochs` epochs of the head (and sigma, and the tied add-on) alone
    (module docstring). `teacher`: `prediction_snapshot` before the push, which
    `train.last_layer_distill` needs (with the tied add-on).

    Returns:
        Per epoch the mean `loss`, `task` (CE + Dice) and `l1` over the shapes.
    """
    from xpoint.losses import off_class_l1, total_loss
    from xpoint.models.xpointnet import ModelOutput

    epochs = int(cfg.train.last_layer_epochs)
    if epochs <= 0:
        return []
    head, protos = model.head, model.prototypes
    tie = None
    if cfg.train.last_layer_add_on and model.add_on is not None:
        tie = _TiedAddOn(model, dataset, cfg, device)
        cached_in, labels = tie.features, tie.labels
    else:
        cached_in, labels = _cached_cosines(model, dataset, cfg.train.eval_batch_size, device)
    train_sigma = bool(cfg.train.last_layer_sigma)
    weights, scored = _last_layer_weights(cfg, model, tie is not None or train_sigma)
    set_head_trainable(model, True)
    params = list(head.parameters())
    if train_sigma:
        params.append(protos.sigma_param)
    groups: list[dict[str, Any]] = [{"params": params}]
    if tie is not None:
        groups.append(tie.param_group())
    elif not train_sigma:  # the densities do not change in this phase: compute them once
        with torch.no_grad():
            cached = torch.exp(protos.log_density(cached_in))
    targets = None  # the teacher's logits (`train.last_layer_distill`, with the tied add-on)
    distill = float(cfg.train.last_layer_distill) if tie is not None else 0.0
    if tie is not None and distill:
        if teacher is None:
            raise ValueError(
                "train.last_layer_distill: pass the prediction_snapshot from before the push"
            )
        targets = tie.logits(teacher, cfg.train.eval_batch_size)
    optimiser = torch.optim.Adam(groups, lr=cfg.train.last_layer_lr)
    generator = torch.Generator().manual_seed(cfg.seed * 1_000 + epoch)
    history = []
    for _ in range(epochs):
        order = torch.randperm(len(cached_in), generator=generator)
        sums = {"loss": 0.0, "task": 0.0, "l1": 0.0}
        for start in range(0, len(order), cfg.train.batch_size):
            idx = order[start : start + cfg.train.batch_size].to(cached_in.device)
            spread = None
            if tie is not None:
                a, spread = tie.activations(idx)
            elif train_sigma:
                a = torch.exp(protos.log_density(cached_in[idx]))
            else:
                a = cached[idx]
            out = ModelOutput(head(a), a, a)
            task = total_loss(out, labels[idx], scored, weights)["loss"]
            l1 = off_class_l1(head.weight, head.prototype_class)
            loss = task + cfg.loss.last_layer_l1 * l1
            if spread is not None:
                loss = loss + TIE_SPREAD * spread
            if targets is not None:
                loss = loss + distill * self_distillation(out.logits, targets[idx], model.task)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            b = len(idx)
            sums["loss"] += float(loss.detach()) * b
            sums["task"] += float(task.detach()) * b
            sums["l1"] += float(l1.detach()) * b
        history.append({k: round(v / len(order), 6) for k, v in sums.items()})
    if tie is not None:
        tie.finish()
    for p in protos.parameters():  # mu's gradient when sigma trained: not this phase's to keep
        p.grad = None
    model.eval()
    return history


def head_only(
    model: Any, dataset: Any, cfg: Any, *, device: Any, epoch: int
) -> list[dict[str, float]]:
    """`cfg.train.head_epochs` epochs of `last_layer` with the head alone (no tied add-on, no
    sigma, no distillation), after the push's other phases: the head fitted to the final
    activations, which this phase cannot move (so neither the model's projection nor its
    prototypes' purity, consistency or health change).

    Returns:
        Per epoch the mean `loss`, `task` and `l1`, as `last_layer`.
    """
    from xpoint.config import replace

    train = replace(
        cfg.train,
        last_layer_epochs=int(cfg.train.head_epochs),
        last_layer_add_on=False,
        last_layer_sigma=False,
        last_layer_distill=0.0,
    )
    return last_layer(model, dataset, replace(cfg, train=train), device=device, epoch=epoch)


def self_distillation(logits: Tensor, teacher: Tensor, task: str) -> Tensor:
    """Mean over points of KL(softmax(teacher) || softmax(logits)) (multi-class), or of the
    binary cross-entropy of sigmoid(logits) to sigmoid(teacher) (multi-label).

    Args:
        logits: (B, N, C) the model's logits now.
        teacher: (B, N, C) its logits at the phase's start (no gradient).
    """
    f = torch.nn.functional
    if task == "multiclass":
        target = f.log_softmax(teacher.float(), -1)
        return f.kl_div(f.log_softmax(logits.float(), -1), target, log_target=True,
                        reduction="none").sum(-1).mean()  # fmt: skip
    return f.binary_cross_entropy_with_logits(logits.float(), torch.sigmoid(teacher.float()))


class _HeadOnly:
    """What `total_loss` reads of a model, without prototypes (the prototype terms are off)."""

    def __init__(self, model: Any) -> None:
        self.task = model.task
        self.num_classes = model.num_classes
        self.prototypes = None


__all__ = [
    "has_pushes",
    "head_only",
    "init_anchors_from_data",
    "last_layer",
    "phase",
    "prediction_snapshot",
    "push",
    "pushes_after",
    "reseed_prototypes",
    "same_class_pairs",
    "self_distillation",
    "set_head_trainable",
]
