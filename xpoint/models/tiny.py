"""A tiny registered backbone ("tiny") so tests and examples run in seconds.

Per-point MLP on xyz, a global max-pooled context vector concatenated back to every point, and a
linear map to D features: shape-aware enough to learn something, a few thousand parameters.
Not a model to report numbers with.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from xpoint.config import ModelConfig
from xpoint.models.registry import register_backbone


class TinyBackbone(nn.Module):
    """xyz (B, N, 3) -> features (B, N, D) with a per-point MLP plus global max-pooled context.

    Args:
        out_dim: D.
        hidden: width of the per-point MLP.
    """

    def __init__(self, out_dim: int = 32, hidden: int = 32) -> None:
        super().__init__()
        self.out_dim = int(out_dim)
        self.local = nn.Sequential(
            nn.Linear(3, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.context = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU())
        self.out = nn.Linear(2 * hidden, out_dim)

    def forward(self, xyz: Tensor) -> Tensor:
        """Features (B, N, D) of points xyz (B, N, 3)."""
        local = self.local(xyz)  # (B, N, H)
        context = self.context(local.amax(dim=1, keepdim=True))  # (B, 1, H)
        return self.out(torch.cat([local, context.expand_as(local)], dim=-1))


@register_backbone("tiny")
def tiny_backbone(cfg: ModelConfig) -> TinyBackbone:
    """The "tiny" backbone: D = cfg.feature_dim, hidden width 32 * cfg.width (at least 8)."""
    return TinyBackbone(cfg.feature_dim, max(8, round(32 * cfg.width)))
