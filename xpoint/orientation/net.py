"""`UpScorer`: how upright one view of a shape stands, a tiny PointNet (shared MLP + pooling).

Each point enters as (x, y, z, r) with r = sqrt(x^2 + z^2), its distance from the vertical axis
(yaw-invariant, so profiles of turned shapes look alike); a shared MLP lifts it to `widths[-1]`
features, max and mean pooling over the points give the view's descriptor, and a small MLP turns
that into one logit. A shape's six candidate views go through the same weights, so the softmax
over them is the probability of each candidate being up (no normalisation layers: batch size 1
behaves as in training).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

MAX_WIDTH = 1024
"""Largest layer width a model file may ask for (checked before building)."""


def _mlp(sizes: Sequence[int], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class UpScorer(nn.Module):
    """Score views: (B, V, N, 3) points, each view normalised to the unit sphere -> (B, V) logits.

    Args:
        widths: the shared per-point MLP's widths (the input's 4 features first, excluded).
        hidden: the width of the scoring MLP's hidden layer.
    """

    def __init__(self, widths: Sequence[int] = (32, 64, 128), hidden: int = 64) -> None:
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        self.hidden = int(hidden)
        self.point_mlp = _mlp((4, *self.widths), last_relu=False)
        self.score_mlp = _mlp((2 * self.widths[-1], self.hidden, 1), last_relu=False)

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        radial = torch.linalg.vector_norm(views[..., [0, 2]], dim=-1, keepdim=True)
        h = self.point_mlp(torch.cat([views, radial], dim=-1))  # (B, V, N, C)
        pooled = torch.cat([h.amax(dim=-2), h.mean(dim=-2)], dim=-1)  # (B, V, 2C)
        return self.score_mlp(torch.relu(pooled)).squeeze(-1)


__all__ = ["MAX_WIDTH", "UpScorer"]
