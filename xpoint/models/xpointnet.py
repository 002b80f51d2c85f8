"""XPointNet: a point-cloud backbone, HyperPG prototypes and a prototype head (or a plain head).

    xyz (B, N, 3) --backbone--> features z (B, N, D)
        --HyperPGPrototypes--> cosine s, log density, activations phi (B, N, P)
        --PrototypeHead--> logits (B, N, C)            (baseline: features --PlainHead--> logits)

Tasks (`ModelConfig.task`):
- multiclass (the paper): C = 19 classes (18 affordances + No Label), softmax; class-specific
  prototypes, P_a per affordance, plus P_a for No Label when `no_label_prototypes`.
- multilabel (the benchmark, CSC): C = 18 independent sigmoids; shared prototypes (class -1,
  P = 18 P_a) unless `shared_prototypes=False`, then class-specific 18 P_a.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from xpoint.affordances import AFFORDANCES, CLASS_NAMES, NO_LABEL_INDEX, NUM_AFFORDANCES
from xpoint.config import ModelConfig
from xpoint.models.heads import PlainHead, PrototypeHead
from xpoint.models.prototypes import HyperPGPrototypes
from xpoint.models.registry import create_backbone
from xpoint.precision import backbone_autocast, fp32_region


class ModelOutput(NamedTuple):
    """What `XPointNet.forward` returns. The prototype fields are None for baselines."""

    logits: Tensor
    """(B, N, C) class logits."""
    features: Tensor
    """(B, N, D) backbone point features z."""
    activations: Tensor | None = None
    """(B, N, P) prototype activations phi (the densities): the heatmaps."""
    cosine: Tensor | None = None
    """(B, N, P) cosine similarity of each point feature to each anchor."""
    log_density: Tensor | None = None
    """(B, N, P) log phi."""


def prototype_classes(cfg: ModelConfig) -> Tensor:
    """(P,) int64 class of each prototype for `cfg` (-1 for shared prototypes).

    Class-specific prototypes are grouped by class in class order, P_a consecutive per class.
    """
    per_class = int(cfg.prototypes_per_class)
    if per_class < 1:
        raise ValueError(f"model.prototypes_per_class must be >= 1, got {per_class}")
    if cfg.uses_shared_prototypes():
        return torch.full((NUM_AFFORDANCES * per_class,), -1, dtype=torch.long)
    owners = NUM_AFFORDANCES
    if cfg.task == "multiclass" and cfg.no_label_prototypes:
        owners += 1
    return torch.arange(owners).repeat_interleave(per_class)


class AddOn(nn.Linear):
    """ProtoPNet's add-on layer, channels-last: (optionally) BatchNorm, then Linear(D, D), then
    (optionally) a residual block.

    Backbone features of ReLU networks are >= 0 and, untrained, nearly parallel (cosine ~1
    between any two points), so anchors started on them start as duplicates; centring them per
    channel first (BatchNorm, running statistics in eval mode) spreads them over the sphere.
    The linear map's parameters are this module's own `weight` and `bias` (checkpoint keys
    `add_on.weight`, `add_on.bias`; the norm's under `add_on.norm.`). With `hidden` H > 0 the
    output is y + W2 relu(W1 y + b1) + b2 for the linear map's y (keys `add_on.residual.0.*`,
    `add_on.residual.2.*`); W2 and b2 start at zero, so the module starts as the linear map.

    Args:
        dim: D.
        centre: put a BatchNorm1d(D) before the linear map.
        hidden: H, the residual block's width (0: none).
    """

    def __init__(self, dim: int, centre: bool = False, hidden: int = 0) -> None:
        super().__init__(dim, dim)
        if hidden < 0:
            raise ValueError(f"AddOn: hidden must be >= 0, got {hidden}")
        self.norm = nn.BatchNorm1d(dim) if centre else None
        self.residual: nn.Sequential | None = None
        if hidden:
            first, out = nn.Linear(dim, hidden), nn.Linear(hidden, dim)  # the studies' RNG order
            nn.init.zeros_(out.weight)
            nn.init.zeros_(out.bias)
            self.residual = nn.Sequential(first, nn.ReLU(inplace=False), out)

    def forward(self, features: Tensor) -> Tensor:
        """(B, N, D) -> (B, N, D); any leading shape (..., D) alike."""
        if self.norm is not None:
            lead = features.shape[:-1]
            features = self.norm(features.reshape(-1, features.shape[-1])).view(*lead, -1)
        out = super().forward(features)
        if self.residual is not None:
            out = out + self.residual(out)
        return out


class XPointNet(nn.Module):
    """The prototypical point-cloud affordance model (or its baseline with `cfg.prototypes=False`).

    Attributes:
        cfg: the `ModelConfig` it was built from.
        task: "multiclass" or "multilabel".
        num_classes: C (19 or 18).
        class_names: the C class names (`CLASS_NAMES` or `AFFORDANCES`).
        backbone: module mapping xyz (B, N, 3) to features (B, N, D), with `out_dim` = D.
        prototypes: `HyperPGPrototypes` or None (baseline).
        head: `PrototypeHead` or `PlainHead`.
        precision: "fp32", "bf16" or "fp16": the autocast dtype of the backbone
            (`xpoint.precision.set_precision`); prototypes and head always run in fp32.
    """

    precision: str = "fp32"

    def __init__(self, cfg: ModelConfig, backbone: nn.Module) -> None:
        super().__init__()
        if cfg.task not in ("multiclass", "multilabel"):
            raise ValueError(f"model.task must be multiclass or multilabel, got {cfg.task!r}")
        self.cfg = cfg
        self.task = cfg.task
        self.class_names: tuple[str, ...] = CLASS_NAMES if cfg.task == "multiclass" else AFFORDANCES
        self.num_classes = len(self.class_names)
        self.backbone = backbone
        dim = int(getattr(backbone, "out_dim", cfg.feature_dim))
        self.feature_dim = dim
        self.prototypes: HyperPGPrototypes | None
        self.head: PrototypeHead | PlainHead
        self.add_on: AddOn | None = (
            AddOn(dim, centre=cfg.add_on_centre, hidden=cfg.add_on_hidden)
            if cfg.prototypes and cfg.add_on
            else None
        )
        if cfg.prototypes:
            owners = prototype_classes(cfg)
            self.prototypes = HyperPGPrototypes(
                len(owners),
                dim,
                owners,
                sigma_min=cfg.sigma_min,
                truncated=cfg.truncated,
                learn_mu=cfg.learn_mu,
                sigma_init=cfg.sigma_init,
            )
            self.head = PrototypeHead(
                len(owners), self.num_classes, owners, init_scale=cfg.head_init
            )
        else:
            self.prototypes = None
            self.head = PlainHead(dim, self.num_classes)

    def forward(self, xyz: Tensor) -> ModelOutput:
        """Run the model.

        Args:
            xyz: (B, N, 3) point coordinates.

        Returns:
            `ModelOutput` with logits (B, N, C), features (B, N, D) and, for prototype models,
            activations, cosine and log_density (B, N, P).
        """
        return self.from_features(self.point_features(xyz))

    def point_features(self, xyz: Tensor) -> Tensor:
        """(B, N, 3) points -> (B, N, D) `ModelOutput.features`: the backbone's features after
        the add-on layer (the prototypes' input), computed exactly as `forward` computes them."""
        features = self.backbone_features(xyz)
        if self.add_on is None:
            return features
        with fp32_region(xyz.device):
            return self.add_on(features)

    def backbone_features(self, xyz: Tensor) -> Tensor:
        """(B, N, 3) points -> (B, N, D) float32 backbone features (before the add-on layer),
        computed exactly as `forward` computes them."""
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"XPointNet: points have shape {tuple(xyz.shape)}, expected (B, N, 3)")
        with backbone_autocast(self.precision, xyz.device):
            features = self.backbone(xyz)
        if features.dtype in (torch.float16, torch.bfloat16):
            features = features.float()  # prototypes, densities, head (and so losses) stay fp32
        return features

    def from_features(self, features: Tensor) -> ModelOutput:
        """The model after its backbone and add-on layer: `ModelOutput.features` (B, N, D) of a
        forward pass -> the same `ModelOutput` with the model's current prototypes and head
        (the same operations as `forward`, so the same numbers for unchanged weights)."""
        with fp32_region(features.device):
            if self.prototypes is None:
                return ModelOutput(self.head(features), features)
            cosine, log_density, activations = self.prototypes(features)
            return ModelOutput(self.head(activations), features, activations, cosine, log_density)

    def affordance_probabilities(self, logits: Tensor) -> Tensor:
        """(B, N, 18) per-affordance probabilities from logits (B, N, C).

        Multi-class: the affordance columns of the 19-way softmax (they sum to 1 - p(No Label)).
        Multi-label: the 18 sigmoids.
        """
        if self.task == "multiclass":
            return logits.softmax(-1)[..., :NUM_AFFORDANCES]
        return torch.sigmoid(logits)

    def predict_classes(self, logits: Tensor) -> Tensor:
        """(B, N) int64 predicted class per point, in [0, 18] (18 = No Label).

        Multi-class: the argmax over the 19 classes. Multi-label: the most probable affordance when
        its probability is >= 0.5, else No Label.
        """
        if self.task == "multiclass":
            return logits.argmax(-1)
        best, arg = torch.sigmoid(logits).max(-1)
        return torch.where(best >= 0.5, arg, torch.full_like(arg, NO_LABEL_INDEX))

    def extra_repr(self) -> str:
        return f"task={self.task}, C={self.num_classes}, D={self.feature_dim}"


def build_model(cfg: ModelConfig) -> XPointNet:
    """Build the model `cfg` describes (its backbone from `xpoint.models.create_backbone`)."""
    return XPointNet(cfg, create_backbone(cfg))
