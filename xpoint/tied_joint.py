"""The tied joint phase: the whole network trains after a push while every pushed anchor stays
on its source training point (`train.tied_epochs`).

After a push each anchor is the feature of one training point (its *source*: a shape of the
push set and a point of it). `xpoint train` runs this phase between the push's last-layer
phase and a second one. The last-layer phase (`xpoint.prototype_schedule.last_layer`) can
only move the head and the add-on on frozen backbone features. This phase moves the backbone
too, and keeps the model projected by construction: at every step the source shapes run through
the network beside the batch (one forward pass over both, so BatchNorm sees them as training
shapes), and each tied anchor *is* the normalised feature of its source point in that pass, so
the gradient reaches the backbone from both sides of every cosine. At the end the anchors are
set to their source points' features in eval mode, so the model that is saved explains with
exactly those training points.

    sources = TiedSources.from_push(push_set, info)   # info: prototype_schedule.push's result
    history = tied_joint(model, train_set, sources, cfg, device="cpu", epoch=16)

Cost: a step runs B + S shapes instead of B, with S the distinct source shapes (at most the
prototype count).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor


class TiedSources:
    """The source shapes of a push and where each prototype's source point lies among them.

    Attributes:
        points: (S, N, 3) the distinct source shapes, as the push set gives them.
        slot: (P,) int64 row of `points` of each prototype's source (0 where untied).
        point: (P,) int64 its point index in that shape.
        tied: (P,) bool, prototypes that have a source (a push with candidates).
    """

    def __init__(self, push_set: Any, shape: Tensor, point: Tensor, tied: Tensor) -> None:
        shape, point, tied = shape.long().cpu(), point.long().cpu(), tied.bool().cpu()
        distinct = sorted({int(s) for s, t in zip(shape.tolist(), tied.tolist()) if t})
        row = {s: i for i, s in enumerate(distinct)}
        self.points = torch.stack([torch.as_tensor(push_set[s]["points"]) for s in distinct])
        self.slot = torch.tensor([row.get(int(s), 0) for s in shape.tolist()], dtype=torch.long)
        self.point = torch.where(tied, point, torch.zeros_like(point))
        self.tied = tied

    @classmethod
    def from_push(cls, push_set: Any, info: dict[str, Any]) -> TiedSources:
        """From `xpoint.prototype_schedule.push`'s result: every prototype with candidates."""
        shape = torch.tensor(info["sources"]["shape"], dtype=torch.long)
        point = torch.tensor(info["sources"]["point"], dtype=torch.long)
        tied = torch.ones(len(shape), dtype=torch.bool)
        tied[list(info["unprojected"])] = False
        return cls(push_set, shape, point, tied)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def anchors(self, features: Tensor, fixed: Tensor) -> Tensor:
        """(P, D) unit anchors: each tied prototype's source-point feature in `features`
        (S, N, D), the untied ones `fixed` (P, D)."""
        picked = features[self.slot.to(features.device), self.point.to(features.device)]
        moving = F.normalize(picked, dim=-1)
        return torch.where(self.tied.to(features.device).unsqueeze(1), moving, fixed)


def _tied_output(model: Any, xyz: Tensor, sources: TiedSources) -> tuple[Any, Tensor]:
    """The model's output on `xyz` (B, N, 3) with the tied anchors, and those anchors (P, D)."""
    from xpoint.models.xpointnet import ModelOutput

    protos = model.prototypes
    b = xyz.shape[0]
    both = torch.cat([xyz, sources.points.to(xyz.device, xyz.dtype)])
    z = model.point_features(both).float()
    anchors = sources.anchors(z[b:], protos.anchors.detach().float())
    feats = z[:b]
    cos = (F.normalize(feats, dim=-1) @ anchors.T).clamp(-1.0, 1.0)
    log_density = protos.log_density(cos)
    act = torch.exp(log_density)
    return ModelOutput(model.head(act), feats, act, cos, log_density), anchors


def tied_joint(
    model: Any,
    train_set: Any,
    sources: TiedSources,
    cfg: Any,
    *,
    device: Any,
    epoch: int,
) -> list[dict[str, float]]:
    """`cfg.train.tied_epochs` epochs of every parameter but the anchors (module docstring),
    on the augmented `train_set` (its augmentation epochs follow the training's), at
    `train.tied_lr`; the loss is the training's plus `TIE_SPREAD` times the same-class spread
    term of the tied last layer and `train.tied_purity` times its soft support purity. Leaves
    the model in eval mode with every tied anchor on its source point's eval-mode feature.

    Returns:
        Per epoch the mean `loss` and `task` over the shapes.
    """
    from torch.utils.data import DataLoader

    from xpoint.data.transforms import multiclass_targets
    from xpoint.losses import diversity_loss, support_purity_loss, total_loss
    from xpoint.prototype_schedule import TIE_MARGIN, TIE_SPREAD, same_class_pairs

    epochs = int(cfg.train.tied_epochs)
    protos = model.prototypes
    if epochs <= 0 or protos is None:
        return []
    owners = protos.prototype_class
    pairs = same_class_pairs(owners)
    purity = float(cfg.train.tied_purity)
    params = [
        p
        for name, p in model.named_parameters()
        if p.requires_grad and not name.startswith("prototypes.anchor")
    ]
    for p in model.parameters():
        p.grad = None
    optimiser = torch.optim.AdamW(params, lr=float(cfg.train.tied_lr),
                                  weight_decay=cfg.train.weight_decay)  # fmt: skip
    generator = torch.Generator().manual_seed(cfg.seed * 1_000 + 500 + epoch)
    base = getattr(train_set, "dataset", train_set)
    history = []
    for e in range(epochs):
        if hasattr(base, "set_epoch"):
            base.set_epoch(cfg.train.epochs + e)
        loader = DataLoader(train_set, batch_size=cfg.train.batch_size, shuffle=True,
                            generator=generator, num_workers=0, drop_last=True)  # fmt: skip
        model.train()
        sums, shapes = {"loss": 0.0, "task": 0.0}, 0
        for batch in loader:
            xyz = batch["points"].to(device)
            labels = batch["labels"].to(device)
            out, anchors = _tied_output(model, xyz, sources)
            task = total_loss(out, labels, model, cfg.loss)["loss"]
            penalty = diversity_loss(anchors, owners, TIE_MARGIN) * pairs
            if purity:
                target = multiclass_targets(labels)
                penalty = penalty + purity * support_purity_loss(out.cosine, target, owners)
            loss = task + TIE_SPREAD * penalty
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            b = int(xyz.shape[0])
            shapes += b
            sums["loss"] += float(loss.detach()) * b
            sums["task"] += float(task.detach()) * b
        history.append({k: round(v / max(shapes, 1), 6) for k, v in sums.items()})
    retie(model, sources, device)
    return history


@torch.no_grad()
def retie(model: Any, sources: TiedSources, device: Any) -> None:
    """Every tied anchor onto its source point's feature in eval mode (the model as saved)."""
    model.eval()
    protos = model.prototypes
    z = model.point_features(sources.points.to(device)).float()
    anchors = sources.anchors(z, protos.anchors.detach().float())
    for j in torch.nonzero(sources.tied).flatten().tolist():
        protos.set_anchor(j, anchors[j].to(protos.anchor_param.dtype))
    for p in model.parameters():
        p.grad = None


__all__ = ["TiedSources", "retie", "tied_joint"]
