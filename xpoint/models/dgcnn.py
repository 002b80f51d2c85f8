"""DGCNN segmentation backbone: the benchmark's layout with a configurable k.

Layout at ``width=1`` (3D-AffordanceNet's ``DGCNN_Estimation``,
`../shared/reference/affordancenet.md` §4.2; edge features ``[x_j - x_i, x_i]``, kNN on the
current features, including the point itself):

==============  ===================================================================  =====
block           layers                                                               out
==============  ===================================================================  =====
transform net   EdgeConv 6 -> 64 -> 128, max over k; 128 -> 1024, max over points;
                FC 1024 -> 512 -> 256 -> 9 (starts at the identity); xyz @ T        3
EdgeConv1       kNN on transformed xyz, 6 -> 64 -> 64, max over k                    64
EdgeConv2       kNN on x1, 128 -> 64 -> 64, max over k                               64
EdgeConv3       kNN on x2, 128 -> 64, max over k                                     64
global          cat(x1, x2, x3) 192 -> 1024, max over points                         1024
fusion          cat(global, x1, x2, x3) 1216 -> 256                                  256
output          256 -> D                                                             D
==============  ===================================================================  =====

Every layer is a linear map without bias, BatchNorm and LeakyReLU(0.2) (`PointwiseLayer`).
The *output* layer is ours: the benchmark puts its 18 heads (256 -> 128 -> 1) directly on the
fusion features, while an xpoint backbone must emit D features, so one more linear + BN +
LeakyReLU maps 256 -> D (256 -> 128 at the paper's D = 128, the first layer of each benchmark
head).

Fast by construction, with the same function as the layout above:

* The first layer of each EdgeConv is linear in ``[x_j - x_i, x_i]``, so it is applied per
  point: ``W [x_j - x_i, x_i] = W_1 x_j + (W_2 - W_1) x_i``, then gathered over the kNN index;
  the (B, N, k, 2C) edge tensor is never built.
* The fusion layer's global part ``W_g g`` is computed once per shape instead of on N copies
  of the 1024-channel global feature.
* kNN is a blocked ``topk`` on distance matrices (`xpoint.ops.knn`).

The transform net's FC layers normalise over the batch (as in the benchmark), so training needs
at least 2 shapes per batch; eval mode works at any batch size.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from xpoint.config import ModelConfig
from xpoint.models.pointnet2 import (
    Layers,
    PointwiseLayer,
    run_layers,
    scale_channels,
)
from xpoint.models.registry import register_backbone
from xpoint.ops.sampling import gather, knn

__all__ = ["DGCNN", "EdgeConv"]


class EdgeConv(nn.Module):
    """Edge convolution: MLP on ``[x_j - x_i, x_i]`` over the kNN of each point, max over k.

    Args:
        in_channels: C of the point features.
        channels: channel list; the first layer reads ``2 C``.
    """

    def __init__(self, in_channels: int, channels: Sequence[int]) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.layers: Layers[PointwiseLayer] = Layers()
        c = 2 * in_channels
        for out_channels in channels:
            self.layers.append(PointwiseLayer(c, out_channels, "leaky_relu"))
            c = out_channels
        self.out_channels = c

    def forward(self, x: Tensor, idx: Tensor) -> Tensor:
        """x (B, N, C), neighbour indices idx (B, N, k) -> (B, N, C_out)."""
        first = self.layers[0]
        weight, bias = first.affine()
        c = self.in_channels
        w_neighbour = weight[:, :c]
        w_centre = weight[:, c:] - w_neighbour
        per_neighbour = F.linear(x, w_neighbour)  # W_1 x_j
        per_centre = F.linear(x, w_centre, bias)  # (W_2 - W_1) x_i (+ b)
        pre = gather(per_neighbour, idx).add_(per_centre.unsqueeze(2))  # (B, N, k, C1)
        if len(self.layers) == 1:
            return first.pool(pre, 2)
        return run_layers(self.layers[1:], first.finish(pre), 2)


class _TransformNet(nn.Module):
    """DGCNN's spatial transform: xyz (B, N, 3) and its kNN -> a 3x3 matrix per shape."""

    def __init__(self, width: float) -> None:
        super().__init__()
        c = [scale_channels(ch, width) for ch in (64, 128, 1024, 512, 256)]
        self.edge = EdgeConv(3, c[:2])
        self.conv = PointwiseLayer(c[1], c[2], "leaky_relu")
        self.fc1 = PointwiseLayer(c[2], c[3], "leaky_relu")
        self.fc2 = PointwiseLayer(c[3], c[4], "leaky_relu")
        self.transform = nn.Linear(c[4], 9)
        nn.init.zeros_(self.transform.weight)
        if not self.transform.bias.is_meta:  # the meta device (the checkpoint loader's sizing)
            with torch.no_grad():  # has no values; a copy there imports torch's compiler (~1.5 s)
                self.transform.bias.copy_(torch.eye(3).flatten())

    def forward(self, xyz: Tensor, idx: Tensor) -> Tensor:
        """xyz (B, N, 3), idx (B, N, k) -> (B, 3, 3)."""
        h = run_layers([self.conv], self.edge(xyz, idx), 1)  # (B, 1024)
        return self.transform(self.fc2(self.fc1(h))).view(-1, 3, 3)


class DGCNN(nn.Module):
    """DGCNN segmentation backbone: xyz (B, N, 3) -> per-point features (B, N, D).

    Args:
        out_dim: D.
        k: neighbours of the dynamic graph (the benchmark uses 40; 20 is DGCNN's default).
        width: multiplier on every hidden channel count (`scale_channels`).
        knn_block_size: query rows per kNN block (None: automatic, about 4M distances).
    """

    def __init__(
        self, out_dim: int = 128, k: int = 20, width: float = 1.0, knn_block_size: int | None = None
    ) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be positive, got {k}")
        if out_dim < 1:
            raise ValueError(f"out_dim must be positive, got {out_dim}")
        self.out_dim = int(out_dim)
        self.k = int(k)
        self.width = float(width)
        self.knn_block_size = knn_block_size
        c64, emb, fused = (scale_channels(ch, width) for ch in (64, 1024, 256))
        self.transform_net = _TransformNet(width)
        self.edge1 = EdgeConv(3, [c64, c64])
        self.edge2 = EdgeConv(c64, [c64, c64])
        self.edge3 = EdgeConv(c64, [c64])
        local = 3 * c64
        self.global_conv = PointwiseLayer(local, emb, "leaky_relu")
        self.fusion = PointwiseLayer(emb + local, fused, "leaky_relu")  # [global, x1, x2, x3]
        self.output = PointwiseLayer(fused, self.out_dim, "leaky_relu")
        self.global_channels = emb

    def _knn(self, x: Tensor) -> Tensor:
        return knn(x, min(self.k, x.shape[1]), block_size=self.knn_block_size)

    def forward(self, xyz: Tensor) -> Tensor:
        """Per-point features (B, N, D) of unit-sphere-normalised points xyz (B, N, 3)."""
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected shape (B, N, 3), got {tuple(xyz.shape)}")
        if self.training and xyz.shape[0] < 2:
            raise ValueError(
                "DGCNN's transform net normalises over the batch: training needs "
                f"at least 2 shapes per batch, got {xyz.shape[0]}"
            )
        transform = self.transform_net(xyz, self._knn(xyz))
        x0 = torch.bmm(xyz, transform)  # (B, N, 3)
        x1 = self.edge1(x0, self._knn(x0))
        x2 = self.edge2(x1, self._knn(x1))
        x3 = self.edge3(x2, self._knn(x2))
        local = torch.cat([x1, x2, x3], dim=-1)  # (B, N, 192)
        g = run_layers([self.global_conv], local, 1)  # (B, 1024)
        weight, bias = self.fusion.affine()
        emb = self.global_channels
        pre = F.linear(local, weight[:, emb:], bias)  # W_x [x1, x2, x3] (+ b)
        pre = pre.add_(F.linear(g, weight[:, :emb]).unsqueeze(1))  # + W_g g, once per shape
        return self.output(self.fusion.finish(pre))


@register_backbone("dgcnn")
def dgcnn(cfg: ModelConfig) -> DGCNN:
    """DGCNN with k = ``cfg.knn``, D = ``cfg.feature_dim``, hidden channels scaled by width."""
    return DGCNN(cfg.feature_dim, cfg.knn, cfg.width)
