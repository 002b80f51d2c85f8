"""A pilot for issue 8: one add-on layer per class in the tied last layer, judged on training
shapes the run never saw.

    python studies/per_class_add_on.py RUN [--purity 1] [--unseen 400:800]

Every lever measured so far moves along one trade of audit purity against ranking
(docs/recipe-search.md), and the purity term buys purity by bending the one add-on layer that
every class's prototypes share. This pilot asks whether that sharing is the cause. RUN's
unprojected model is pushed (the run's push, `alive`), the tied last layer runs as the recipe's
(`train.last_layer_add_on`, purity term times `TIE_SPREAD`), and beside it the same phase with
the add-on copied once per class (19 copies, each started at the trained add-on, so the phase
starts from the same model): prototype j of class c scores a point by the cosine, in class c's
latent space, between the point and its source point. Both are scored as
`studies/push_variants.py` scores (the benchmark's metrics at the model's input points, the
health's purity and dead prototypes) on `--unseen`. Nothing reads val. A pilot: the per-class
model exists only in this script, so it is not a checkpoint xpoint can load.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from xpoint import prototype_schedule as schedule
from xpoint.config import replace
from xpoint.data.transforms import multiclass_targets
from xpoint.evaluate import evaluate_model
from xpoint.health import prototype_health
from xpoint.losses import diversity_loss, off_class_l1, support_purity_loss, total_loss
from xpoint.models.xpointnet import ModelOutput

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the other studies scripts
from push_variants import open_run  # noqa: E402


class PerClassModel(nn.Module):
    """A pushed `XPointNet` whose add-on is one copy per prototype class (the pilot's model).

    `sources` (P, D): each prototype's source point's backbone feature; the anchors are the
    class add-ons' outputs there, so the model stays projected by construction."""

    def __init__(self, model: Any, sources: Tensor) -> None:
        super().__init__()
        self.base = model
        self.task, self.num_classes = model.task, model.num_classes
        self.prototypes, self.head = model.prototypes, model.head
        owners = model.prototypes.prototype_class
        self.owners = sorted({int(c) for c in owners.tolist()})
        self.add_ons = nn.ModuleList(copy.deepcopy(model.add_on) for _ in self.owners)
        self.register_buffer("sources", sources.clone())

    def affordance_probabilities(self, logits: Tensor) -> Tensor:
        return self.base.affordance_probabilities(logits)

    def predict_classes(self, logits: Tensor) -> Tensor:
        return self.base.predict_classes(logits)

    def cosines(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, P) cosines from backbone features (B, N, D), and the (P, D) anchors."""
        owners = self.prototypes.prototype_class
        cos = features.new_zeros((*features.shape[:-1], len(owners)))
        anchors = features.new_zeros((len(owners), features.shape[-1]))
        for add_on, c in zip(self.add_ons, self.owners):
            mine = torch.nonzero(owners == c).flatten()
            z = F.normalize(add_on(features), dim=-1)
            a = F.normalize(add_on(self.sources[mine]), dim=-1)
            cos[..., mine] = (z @ a.T).clamp(-1.0, 1.0)
            anchors[mine] = a
        return cos, anchors

    def from_backbone(self, features: Tensor) -> ModelOutput:
        cos, _ = self.cosines(features)
        log_density = self.prototypes.log_density(cos)
        act = torch.exp(log_density)
        return ModelOutput(self.head(act), features, act, cos, log_density)

    def forward(self, xyz: Tensor) -> ModelOutput:
        return self.from_backbone(self.base.backbone_features(xyz))


def per_class_last_layer(model: PerClassModel, features: Tensor, labels: Tensor, cfg: Any) -> None:
    """The recipe's tied last layer (CE + Dice, L1, the spread and purity terms times
    `TIE_SPREAD`) on the per-class add-ons and the head."""
    owners = model.prototypes.prototype_class
    pairs = schedule.same_class_pairs(owners)
    purity = float(cfg.train.last_layer_purity)
    params = list(model.head.parameters()) + list(model.add_ons.parameters())
    optimiser = torch.optim.Adam(params, lr=cfg.train.last_layer_lr)
    generator = torch.Generator().manual_seed(cfg.seed * 1_000 + cfg.train.epochs)
    scored = schedule._HeadOnly(model.base)
    weights = replace(cfg.loss, diversity=0.0, cluster=0.0, separation=0.0)
    model.eval()  # as the recipe's phase: the add-on's BatchNorm (if any) on its running statistics
    for _ in range(int(cfg.train.last_layer_epochs)):
        order = torch.randperm(len(features), generator=generator)
        for start in range(0, len(order), cfg.train.batch_size):
            idx = order[start : start + cfg.train.batch_size]
            cos, anchors = model.cosines(features[idx])
            act = torch.exp(model.prototypes.log_density(cos))
            out = ModelOutput(model.head(act), act, act)
            task = total_loss(out, labels[idx], scored, weights)["loss"]
            penalty = diversity_loss(anchors, owners, schedule.TIE_MARGIN) * pairs
            if purity:
                target = multiclass_targets(labels[idx])
                penalty = penalty + purity * support_purity_loss(cos, target, owners)
            loss = task + cfg.loss.last_layer_l1 * off_class_l1(model.head.weight, owners)
            loss = loss + schedule.TIE_SPREAD * penalty
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    model.eval()
    with torch.no_grad():  # the anchors in their class spaces (what the health's duplicates read)
        _, anchors = model.cosines(features[:1])
        for j in range(len(anchors)):
            model.prototypes.set_anchor(j, anchors[j])


def _row(name: str, model: Any, unseen: Any) -> str:
    h = prototype_health(model, unseen, batch_size=32)
    m = evaluate_model(model, unseen, batch_size=32, progress=False)
    scores = " | ".join(f"{100 * m[k]:.1f}" for k in ("mIoU", "mAP", "mAUC"))
    return f"| {name} | {scores} | {h['purity']:.3f} | {h['dead']} | {h['duplicates']} |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--purity", type=float, default=1.0, help="train.last_layer_purity")
    ap.add_argument("--unseen", default="400:800", help="START:STOP shapes of the training file")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    cfg, base, pushed, _, unseen, (lo, hi) = open_run(
        args.run, args.data, args.unseen, args.threads
    )  # the sets read cfg.data and cfg.seed only, so the settings below leave them as they are
    cfg = replace(cfg, train=replace(cfg.train, push_select="alive", last_layer_add_on=True,
                                     last_layer_purity=args.purity))  # fmt: skip
    print(f"{args.run}: pushed onto {len(pushed)} shapes; scored on shapes {lo}-{hi - 1}\n")
    print("| last layer | mIoU | mAP | mAUC | purity | dead | duplicate clusters |")
    print("|---|---:|---:|---:|---:|---|---|")
    schedule.push(base, pushed, cfg, device="cpu", dead=[])
    shared = copy.deepcopy(base)
    schedule.last_layer(shared, pushed, cfg, device="cpu", epoch=cfg.train.epochs)
    print(_row(f"shared add-on (the recipe), purity {args.purity:g}", shared, unseen), flush=True)
    features, labels = schedule._cached_backbone(base, pushed, cfg.train.eval_batch_size, "cpu")
    sources, tied = schedule.tied_sources(base, features)
    if not bool(tied.all()):
        raise SystemExit(f"{int((~tied).sum())} prototypes are not on a push-set point")
    per_class = PerClassModel(base, sources)
    per_class_last_layer(per_class, features, labels, cfg)
    print(_row(f"one add-on per class, purity {args.purity:g}", per_class, unseen), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
