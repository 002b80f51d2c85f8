"""`UpScorer`: how upright one view of a shape stands, a small point network.

Each point enters as (x, y, z, r) with r = sqrt(x^2 + z^2), its distance from the vertical axis
(yaw-invariant, so profiles of turned shapes look alike). With `edge_k` > 0 an EdgeConv layer
(Wang et al., DGCNN) first gives every point a local descriptor: max over its `edge_k` nearest
points j of ReLU(A (p_i, r_i) + W (p_j - p_i)), which is ReLU(A (p_i, r_i) - W p_i + max_j W p_j)
(ReLU is monotone), so only W p_j is gathered: per channel, how far the neighbourhood reaches
in one learnt direction. The network so sees local surface directions (a seat's underside, a
base, legs) and not only the global profile. The neighbours are found once per shape: the six
candidate views are rotations of the same normalised points, so their distances agree. A shared
MLP then lifts each point to `widths[-1]` features, max and mean pooling over the points give
the view's descriptor, and a small MLP turns that into one logit. A shape's six candidate views
go through the same weights, so the softmax over them is the probability of each candidate being
up (no normalisation layers: batch size 1 behaves as in training).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

MAX_WIDTH = 1024
"""Largest layer width a model file may ask for (checked before building)."""
MAX_EDGE_K = 64
"""Largest EdgeConv neighbourhood a model file may ask for."""


def _mlp(sizes: Sequence[int], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def neighbour_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) indices of each point's k nearest other points; points (B, N, 3)."""
    k = min(k, points.shape[-2] - 1)
    dist = torch.cdist(points, points)
    dist.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
    return dist.topk(k, dim=-1, largest=False).indices


def neighbour_max(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, V, N, E): for each point the maximum of `values` (B, V, N, E) over its neighbours
    idx (B, N, k), the same neighbours in every view. The maximum is found without autograd and
    then gathered once, so the backward scatters N E gradients, not N k E (at ties the gradient
    goes to one of the tied neighbours)."""
    b, v, n, e = values.shape
    k = idx.shape[-1]
    if not (torch.is_grad_enabled() and values.requires_grad):  # inference: one gather
        flat = idx.reshape(b, 1, n * k, 1).expand(b, v, n * k, e)
        return values.gather(2, flat).view(b, v, n, k, e).amax(dim=3)
    with torch.no_grad():
        flat = idx.reshape(b, 1, n * k, 1).expand(b, v, n * k, e)
        which = values.gather(2, flat).view(b, v, n, k, e).argmax(dim=3)  # (B, V, N, E) in [0, k)
        rows = idx.unsqueeze(1).expand(b, v, n, k)
        source = torch.gather(rows, 3, which)  # (B, V, N, E): the neighbour's point index
    return values.gather(2, source)


class UpScorer(nn.Module):
    """Score views: (B, V, N, 3) points, each view normalised to the unit sphere -> (B, V) logits.

    Args:
        widths: the shared per-point MLP's widths (the input's features first, excluded).
        hidden: the width of the scoring MLP's hidden layer.
        edge_k: neighbours of the EdgeConv layer (0: none, the plain PointNet of format 1).
        edge_width: the EdgeConv layer's output width.
    """

    def __init__(
        self,
        widths: Sequence[int] = (32, 64, 128),
        hidden: int = 64,
        edge_k: int = 0,
        edge_width: int = 64,
    ) -> None:
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        self.hidden = int(hidden)
        self.edge_k = int(edge_k)
        self.edge_width = int(edge_width) if self.edge_k > 0 else 0
        if self.edge_k > 0:  # the edge layer, factorised (module docstring)
            self.edge_centre = nn.Linear(4, self.edge_width)
            self.edge_offset = nn.Linear(3, self.edge_width, bias=False)
        self.point_mlp = _mlp((4 + self.edge_width, *self.widths), last_relu=False)
        self.score_mlp = _mlp((2 * self.widths[-1], self.hidden, 1), last_relu=False)

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        radial = torch.linalg.vector_norm(views[..., [0, 2]], dim=-1, keepdim=True)
        x = torch.cat([views, radial], dim=-1)  # (B, V, N, 4)
        if self.edge_k > 0:
            idx = neighbour_indices(views[:, 0], self.edge_k)  # the same for every view
            w = self.edge_offset(views)  # W p_j, (B, V, N, E)
            local = torch.relu(self.edge_centre(x) + neighbour_max(w, idx) - w)
            x = torch.cat([x, local], dim=-1)
        h = self.point_mlp(x)  # (B, V, N, C)
        pooled = torch.cat([h.amax(dim=-2), h.mean(dim=-2)], dim=-1)  # (B, V, 2C)
        return self.score_mlp(torch.relu(pooled)).squeeze(-1)


__all__ = ["MAX_EDGE_K", "MAX_WIDTH", "UpScorer", "neighbour_indices", "neighbour_max"]
