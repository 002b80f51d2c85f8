"""PointNet++ segmentation backbones: the benchmark's MSG layout and an SSG variant.

Layouts (at ``width=1`` and 2048 input points, exactly the channel counts of 3D-AffordanceNet's
``PointNet_Estimation``, `../shared/reference/affordancenet.md` §4.1):

=========  =======================================================================  ======
layer      MSG                                                                      out
=========  =======================================================================  ======
SA1        512 centres, r (0.1, 0.2, 0.4), K (32, 64, 128), in 3 + 3,
           MLPs [32, 32, 64], [64, 64, 128], [64, 96, 128]                          320
SA2        128 centres, r (0.4, 0.8), K (64, 128), in 320 + 3,
           MLPs [128, 128, 256], [128, 196, 256]                                    512
SA3        group all, in 3 + 512 (absolute xyz first), MLP [256, 512, 1024]         1024
FP3        1024 + 512 -> [256, 256] (one coarse point: a repeat)                    256
FP2        320 + 256 -> [256, 128]                                                  128
FP1        (3 + 3) + 128 -> [128, D]                                                D
=========  =======================================================================  ======

SSG (the PointNet++ paper's single-scale segmentation network): SA1 512 centres, r 0.2, K 32,
[64, 64, 128]; SA2 128 centres, r 0.4, K 64, [128, 128, 256]; SA3 [256, 512, 1024]; FP3
1024 + 256 -> [256, 256]; FP2 128 + 256 -> [256, 128]; FP1 6 + 128 -> [128, 128, D].

Every MLP layer is a pointwise linear map, BatchNorm and ReLU (the benchmark's 1x1 conv, BN,
ReLU; the conv bias is dropped because the BN that follows cancels it). Grouped features put
the point features first, then the xyz offset from the centre; FP layers put the skip features
first, then the interpolated ones. The centre counts scale with the number of input points N
(N/4 and N/16), so they are the benchmark's 512 and 128 at N = 2048.

What makes these fast (same function as the benchmark's layout, fewer operations):

* The first layer of every grouped MLP is linear in ``[f_j, p_j - c]``, so it is computed once
  per *source point* (``W [f_j, p_j]``) and per *centre* (``W_xyz c``) and then gathered:
  ``W [f_j, p_j - c] = W [f_j, p_j] - W_xyz c``. The grouped (B, S, K, C + 3) input tensor is
  never built.
* Likewise the first FP layer: ``W [skip, interp(f)] = W_skip skip + interp(W_f f)``
  (interpolation weights sum to 1), so the coarse features are projected before they are
  interpolated and the global feature of FP3 is never repeated over points.
* Tensors are channels-last ``(rows, C)``, so each layer is one GEMM; in eval mode BatchNorm is
  folded into the GEMM (`PointwiseLayer`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Generic, TypeVar, cast, overload

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from xpoint.config import ModelConfig
from xpoint.models.registry import register_backbone
from xpoint.ops.sampling import farthest_point_sample, gather, multi_ball_query, three_nn

__all__ = [
    "FeaturePropagation",
    "Layers",
    "PointNet2",
    "PointwiseLayer",
    "SetAbstraction",
    "batch_norm_max_pool",
    "max_pool",
    "pool_then_activate",
    "run_layers",
    "scale_channels",
]


def scale_channels(channels: int, width: float) -> int:
    """A hidden channel count scaled by `width`: unchanged at 1.0, else a multiple of 8 (>= 8)."""
    if width <= 0:
        raise ValueError(f"width must be positive, got {width}")
    if width == 1.0:
        return channels
    return max(8, int(round(channels * width / 8.0)) * 8)


def _xavier_normal(weight: Tensor) -> None:
    """xavier_normal_ init; skipped on the meta device, where values mean nothing (the checkpoint
    loader sizes models there, and normal_ on meta tensors would import torch's compiler, ~1 s)."""
    if not weight.is_meta:
        nn.init.xavier_normal_(weight)


class PointwiseLayer(nn.Module):
    """Linear (no bias) -> BatchNorm -> ReLU or LeakyReLU(0.2), on channels-last rows.

    In training mode this is ``act(bn(x @ W.T))`` with batch statistics. In eval mode the
    BatchNorm (running statistics) is folded into the linear map, so the layer is one
    ``addmm`` and an in-place activation.

    Layers whose linear part is computed elsewhere (the factorised first layers) use
    `affine` for the weights and `finish` for the rest.

    Args:
        in_channels: C_in.
        out_channels: C_out.
        activation: ``"relu"`` or ``"leaky_relu"`` (slope 0.2, DGCNN's).
    """

    def __init__(self, in_channels: int, out_channels: int, activation: str = "relu") -> None:
        super().__init__()
        if activation not in ("relu", "leaky_relu"):
            raise ValueError(f"activation must be relu or leaky_relu, got {activation!r}")
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)
        self.activation = activation

    @property
    def in_channels(self) -> int:
        return self.linear.in_features

    @property
    def out_channels(self) -> int:
        return self.linear.out_features

    def forward(self, x: Tensor, activate: bool = True) -> Tensor:
        """(..., C_in) -> (..., C_out); ``activate=False`` stops before the activation."""
        if self.training:
            return self.finish(self.linear(x), activate)
        weight, bias = self.folded()
        rows = torch.addmm(bias, x.reshape(-1, x.shape[-1]), weight.t())
        return (self.activate_(rows) if activate else rows).view(*x.shape[:-1], -1)

    def affine(self) -> tuple[Tensor, Tensor | None]:
        """The linear part to apply before `finish`: ``(W, None)`` in training, else folded."""
        if self.training:
            return self.linear.weight, None
        return self.folded()

    def finish(self, pre: Tensor, activate: bool = True) -> Tensor:
        """The rest of the layer after ``pre = x @ W.T + b`` with ``(W, b) = affine()``.

        Training: BatchNorm with batch statistics, then the activation; eval: the
        activation only (the BatchNorm is in `affine`). In place where possible.
        """
        if self.training:  # in-place ops on the 2-D base, not on a view (no CopySlices)
            rows = self.bn(pre.reshape(-1, pre.shape[-1]))
            return (self.activate_(rows) if activate else rows).view(pre.shape)
        return self.activate_(pre) if activate else pre

    def pool(self, pre: Tensor, dim: int) -> Tensor:
        """``act(max_dim finish(pre, False))``: the rest of the layer, max-pooled over `dim`
        (x (B, S, K, C) with dim 2, or (B, N, C) with dim 1), the activation after the pool.

        In training with a bf16/fp16 `pre` that needs gradients, BatchNorm and the max run as
        one autograd function (`batch_norm_max_pool`) whose backward never builds the dense
        gradient of the BatchNorm output; otherwise (fp32, eval) exactly `pool_then_activate`.
        """
        k = pre.shape[dim] if pre.dim() in (3, 4) else 0
        if (
            self.training
            and pre.element_size() == 2
            and pre.is_floating_point()
            and torch.is_grad_enabled()
            and pre.requires_grad
            and k > 1
            and (pre.dim(), dim) in ((4, 2), (3, 1))
        ):
            x = pre.unsqueeze(1) if pre.dim() == 3 else pre
            pooled = batch_norm_max_pool(self.bn, x)
            return self.activate_(pooled.squeeze(1) if pre.dim() == 3 else pooled)
        return pool_then_activate(self, self.finish(pre, False), dim)

    def activate_(self, x: Tensor) -> Tensor:
        """The activation, in place."""
        if self.activation == "relu":
            return F.relu_(x)
        return F.leaky_relu_(x, 0.2)

    def bn_scale_shift(self) -> tuple[Tensor, Tensor]:
        """(C_out,) scale a and shift b with ``bn(y) == a * y + b`` under running statistics."""
        bn = self.bn
        if bn.running_var is None or bn.running_mean is None:
            raise RuntimeError("PointwiseLayer needs BatchNorm running statistics in eval mode")
        scale = torch.rsqrt(bn.running_var + bn.eps)
        if bn.weight is not None:
            scale = scale * bn.weight
        shift = -bn.running_mean * scale
        if bn.bias is not None:
            shift = shift + bn.bias
        return scale, shift

    def folded(self) -> tuple[Tensor, Tensor]:
        """The eval-mode layer as one affine map: weight (C_out, C_in) and bias (C_out,)."""
        scale, shift = self.bn_scale_shift()
        return self.linear.weight * scale.unsqueeze(1), shift


class _MaxOverNeighbours(torch.autograd.Function):
    """Max over K of a channels-last (B, S, K, C) tensor, with a sparse backward.

    The forward is ``max_pool2d`` on the (B, C, S, K) channels-last view (vectorised over C);
    the backward scatters the gradient to the argmax only. ``Tensor.max(dim)`` is about 10x
    slower in the forward and ``amax``'s backward compares the whole input with the result.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        batch, s, k, c = x.shape
        values, idx = F.max_pool2d(x.permute(0, 3, 1, 2), (1, k), return_indices=True)
        ctx.save_for_backward(idx)  # (B, C, S, 1): s * K + argmax, in channels-last strides
        ctx.input_shape = (batch, s, k, c)
        return values.squeeze(-1).permute(0, 2, 1).clone()  # (B, S, C), not a view

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (idx,) = ctx.saved_tensors
        batch, s, k, c = ctx.input_shape
        grad_input = torch.zeros(batch, s * k, c, dtype=grad.dtype, device=grad.device)
        # bit moves only (int16 for bf16/fp16, 3-4x faster there): the same values
        _scatter_rows_(grad_input, idx.squeeze(-1).permute(0, 2, 1), grad)
        return grad_input.view(batch, s, k, c)


def max_pool(x: Tensor, dim: int) -> Tensor:
    """Max over the neighbour dimension of a channels-last tensor.

    Args:
        x: (B, S, K, C) with ``dim=2`` (max over K) or (B, N, C) with ``dim=1`` (over N).

    Returns:
        (B, S, C) or (B, C).
    """
    if x.dim() == 3 and dim == 1:
        return max_pool(x.unsqueeze(1), 2).squeeze(1)
    if x.dim() != 4 or dim != 2:
        raise ValueError(
            f"max_pool: expected (B, S, K, C) with dim 2, got {tuple(x.shape)} and dim {dim}"
        )
    if x.shape[2] == 1:
        return x.squeeze(2)
    x = x.contiguous()
    if torch.is_grad_enabled() and x.requires_grad:
        return _MaxOverNeighbours.apply(x)
    return F.max_pool2d(x.permute(0, 3, 1, 2), (1, x.shape[2])).squeeze(-1).permute(0, 2, 1)


def _scatter_rows_(target: Tensor, idx: Tensor, source: Tensor) -> Tensor:
    """``target.scatter_(1, idx, source)``; 2-byte floats on a CPU scatter their bits as int16
    (the CPU scatter_ of bf16/fp16 round-trips target through fp32: two full-size copies)."""
    if target.element_size() == 2 and target.device.type == "cpu":
        target.view(torch.int16).scatter_(1, idx, source.view(torch.int16))
    else:
        target.scatter_(1, idx, source)
    return target


class _BatchNormMaxPool(torch.autograd.Function):
    """``max_K bn(z)`` over K of a channels-last (B, S, K, C) z, BatchNorm in training mode.

    Forward: `torch.native_batch_norm` (batch statistics, running statistics updated), then
    `max_pool2d` as in `_MaxOverNeighbours`. Backward without the dense (B, S, K, C) gradient of
    the BatchNorm output, which is zero except at the argmax: with ``g`` the gradient of the
    pooled output, ``a = w / sigma``, ``M = B S K`` rows, ``m1 = sum(g) / M`` and
    ``m2 = sum(g * xhat[argmax]) / M`` (per channel),

        dz = a * (g_scattered - m1 - xhat * m2),

    that is one affine pass over z (an eval-mode `torch.batch_norm` call: fp32 arithmetic, one
    rounding to z's dtype) plus the argmax entries, computed in fp32 and written over it. It
    replaces a zero fill, a scatter and the BatchNorm backward (several passes) for the layers
    that end in a max pool. Any dtype works (tests check it against the unfused layers in
    float64); `PointwiseLayer.pool` uses it for bf16/fp16.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx,
        z: Tensor,
        weight: Tensor | None,
        bias: Tensor | None,
        running_mean: Tensor | None,
        running_var: Tensor | None,
        momentum: float,
        eps: float,
    ) -> Tensor:
        batch, s, k, c = z.shape
        rows = z.view(-1, c)
        y, mean, invstd = torch.native_batch_norm(
            rows, weight, bias, running_mean, running_var, True, momentum, eps
        )
        values, idx = F.max_pool2d(
            y.view(batch, s, k, c).permute(0, 3, 1, 2), (1, k), return_indices=True
        )
        ctx.save_for_backward(z, weight, mean, invstd, idx)
        return values.squeeze(-1).permute(0, 2, 1).clone()  # (B, S, C)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        z, weight, mean, invstd, idx = ctx.saved_tensors
        batch, s, k, c = z.shape
        rows = batch * s * k
        flat = idx.squeeze(-1).permute(0, 2, 1)  # (B, S, C): s * K + argmax
        work = torch.promote_types(z.dtype, torch.float32)  # fp32 for bf16/fp16 (and fp32)
        g = grad.to(work)
        xhat = (z.view(batch, s * k, c).gather(1, flat).to(work) - mean) * invstd  # (B, S, C)
        sum_g = g.sum((0, 1))
        sum_gx = (g * xhat).sum((0, 1))
        a = invstd if weight is None else weight.to(work) * invstd
        m1, m2 = sum_g / rows, sum_gx / rows
        ones = torch.ones_like(mean)
        # dense part -a * (m1 + (z - mean) * invstd * m2): eval-mode BN with variance 1, eps 0
        dz = torch.batch_norm(
            z.view(-1, c), -a * m2 * invstd, -a * m1, mean, ones, False, 0.0, 0.0, False
        ).view(batch, s * k, c)
        at_max = (a * (g - m1 - xhat * m2)).to(dz.dtype)
        _scatter_rows_(dz, flat, at_max)
        grad_weight = sum_gx.to(weight.dtype) if weight is not None else None
        grad_bias = sum_g.to(weight.dtype) if weight is not None else None
        if not ctx.needs_input_grad[1]:
            grad_weight = None
        if not ctx.needs_input_grad[2]:
            grad_bias = None
        return dz.view(batch, s, k, c), grad_weight, grad_bias, None, None, None, None


def batch_norm_max_pool(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
    """``max_pool(bn(x.view(-1, C)).view(x.shape), 2)`` for x (B, S, K, C), `bn` in training
    mode, with the sparse-aware backward of `_BatchNormMaxPool`; updates `bn`'s running
    statistics exactly as ``bn(...)`` does. Returns (B, S, C)."""
    if not bn.training:
        raise ValueError("batch_norm_max_pool: the BatchNorm must be in training mode")
    momentum = 0.0 if bn.momentum is None else bn.momentum
    if bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        if bn.momentum is None:  # cumulative moving average, as nn.BatchNorm does
            momentum = 1.0 / float(bn.num_batches_tracked)
    weight, bias = (bn.weight, bn.bias) if bn.affine else (None, None)
    out = _BatchNormMaxPool.apply(
        x.contiguous(), weight, bias, bn.running_mean, bn.running_var, momentum, bn.eps
    )
    return cast(Tensor, out)


M = TypeVar("M", bound=nn.Module)


class Layers(nn.ModuleList, Generic[M]):
    """An `nn.ModuleList` that holds only `M`s (what `append` and the constructor are given), so
    that indexing, slicing and iteration are typed as such. The same modules and state-dict keys
    as an `nn.ModuleList`."""

    @overload
    def __getitem__(self, idx: slice) -> Layers[M]: ...

    @overload
    def __getitem__(self, idx: int) -> M: ...

    def __getitem__(self, idx: int | slice) -> M | Layers[M]:
        return cast("M | Layers[M]", super().__getitem__(idx))

    def __iter__(self) -> Iterator[M]:
        return cast("Iterator[M]", super().__iter__())


def pool_then_activate(layer: PointwiseLayer, pre_activation: Tensor, dim: int) -> Tensor:
    """``max_dim act(z) == act(max_dim z)`` for the monotone activations used here, so the
    activation runs on the pooled tensor only."""
    return layer.activate_(max_pool(pre_activation, dim))


def run_layers(
    layers: Sequence[PointwiseLayer] | Layers[PointwiseLayer], h: Tensor, pool_dim: int
) -> Tensor:
    """Apply `layers` to h (..., C_in), then max-pool over `pool_dim` (activation last)."""
    for layer in layers[:-1]:
        h = layer(h)
    last = layers[-1]
    if last.training:
        return last.pool(last.linear(h), pool_dim)
    return pool_then_activate(last, last(h, activate=False), pool_dim)


def _mlp(
    in_channels: int, channels: Sequence[int], activation: str = "relu"
) -> Layers[PointwiseLayer]:
    layers: Layers[PointwiseLayer] = Layers()
    for out_channels in channels:
        layers.append(PointwiseLayer(in_channels, out_channels, activation))
        in_channels = out_channels
    return layers


class SetAbstraction(nn.Module):
    """A (multi-scale) set-abstraction level: FPS centres, ball groups, shared MLP, max-pool.

    Args:
        npoint: centres when this level receives `reference_points` points; scaled in
            proportion for other point counts (`centres`).
        radii: ball radius per scale.
        nsamples: K per scale.
        in_channels: C of the incoming point features.
        mlps: channel list per scale; the first layer of each reads ``C + 3``.
        reference_points: the points this level receives in the benchmark's setting.
    """

    def __init__(
        self,
        npoint: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        in_channels: int,
        mlps: Sequence[Sequence[int]],
        reference_points: int = 2048,
    ) -> None:
        super().__init__()
        if not len(radii) == len(nsamples) == len(mlps):
            raise ValueError("need one nsample and one MLP per radius")
        self.npoint = npoint
        self.reference_points = reference_points
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(k) for k in nsamples)
        self.in_channels = in_channels
        self.branches: Layers[Layers[PointwiseLayer]] = Layers(
            _mlp(in_channels + 3, mlp) for mlp in mlps
        )
        self.out_channels = sum(mlp[-1] for mlp in mlps)
        for branch in self.branches:  # the benchmark's xavier_normal init of its Conv2d layers
            for layer in branch:
                _xavier_normal(layer.linear.weight)

    def centres(self, n: int) -> int:
        """How many centres for `n` input points."""
        return max(1, min(n, math.ceil(self.npoint * n / self.reference_points)))

    def forward(
        self, xyz: Tensor, feats: Tensor, fps_ordered: bool = False
    ) -> tuple[Tensor, Tensor]:
        """Centres (B, S, 3) and their features (B, S, C_out).

        Args:
            xyz: (B, N, 3).
            feats: (B, N, C).
            fps_ordered: xyz is itself the output of a farthest point sampling (the previous
                level's centres, in the order they were picked). Then its FPS is its first S
                points: each step of the earlier sampling picked the point farthest from those
                before it among *all* points, so also among these. (Exact up to ties between
                equally far points, which break by original index there and by pick order
                here.) This saves the second sampling.
        """
        n = xyz.shape[1]
        s = self.centres(n)
        if fps_ordered:
            new_xyz = xyz[:, :s]
        else:
            new_xyz = gather(xyz, farthest_point_sample(xyz, s))
        groups = multi_ball_query(self.radii, self.nsamples, xyz, new_xyz)
        source = torch.cat([feats, xyz], dim=-1)  # (B, N, C + 3): features first
        pooled = []
        for branch, idx in zip(self.branches, groups):
            first = branch[0]
            weight, bias = first.affine()
            per_point = F.linear(source, weight, bias)  # W [f_j, p_j] (+ b)
            per_centre = F.linear(new_xyz, -weight[:, self.in_channels :])  # -W_xyz c
            pre = gather(per_point, idx).add_(per_centre.unsqueeze(2))  # (B, S, K, C1)
            if len(branch) == 1:
                pooled.append(first.pool(pre, 2))
            else:
                pooled.append(run_layers(branch[1:], first.finish(pre), 2))
        return new_xyz, torch.cat(pooled, dim=-1) if len(pooled) > 1 else pooled[0]


class GlobalAbstraction(nn.Module):
    """Group-all set abstraction: MLP on [xyz, features] of every point, then a max over points.

    Args:
        in_channels: C of the incoming features (the MLP reads ``3 + C``, xyz first).
        mlp: channel list.
    """

    def __init__(self, in_channels: int, mlp: Sequence[int]) -> None:
        super().__init__()
        self.layers = _mlp(in_channels + 3, mlp)
        self.out_channels = mlp[-1]
        for layer in self.layers:
            _xavier_normal(layer.linear.weight)

    def forward(self, xyz: Tensor, feats: Tensor) -> Tensor:
        """xyz (B, S, 3), feats (B, S, C) -> (B, 1, C_out)."""
        return run_layers(self.layers, torch.cat([xyz, feats], dim=-1), 1).unsqueeze(1)


class FeaturePropagation(nn.Module):
    """Interpolate coarse features to finer points, concatenate skip features, shared MLP.

    Args:
        skip_channels: C of the fine points' own features (first in the concatenation).
        coarse_channels: C of the coarse features (interpolated, second).
        mlp: channel list.
    """

    def __init__(self, skip_channels: int, coarse_channels: int, mlp: Sequence[int]) -> None:
        super().__init__()
        self.skip_channels = skip_channels
        self.layers = _mlp(skip_channels + coarse_channels, mlp)
        self.out_channels = mlp[-1]

    def forward(
        self, xyz: Tensor, coarse_xyz: Tensor | None, skip: Tensor, coarse: Tensor
    ) -> Tensor:
        """Fine features (B, N, C_out).

        Args:
            xyz: (B, N, 3) fine points.
            coarse_xyz: (B, S, 3) coarse points, or None when `coarse` is one global feature
                per shape (S = 1, repeated to every point).
            skip: (B, N, Cs) the fine points' own features.
            coarse: (B, S, Cc).
        """
        first = self.layers[0]
        weight, bias = first.affine()
        cs = self.skip_channels
        pre = F.linear(skip, weight[:, :cs], bias)  # (B, N, C1)
        projected = F.linear(coarse, weight[:, cs:])  # (B, S, C1): project, then interpolate
        if coarse_xyz is None or coarse_xyz.shape[1] == 1:
            pre = pre.add_(projected)
        else:
            d2, idx = three_nn(xyz, coarse_xyz)
            w = (d2 + 1e-8).reciprocal_()
            w = (w / w.sum(-1, keepdim=True)).to(projected.dtype)
            rows = gather(projected, idx)  # (B, N, 3, C1)
            for j in range(idx.shape[-1]):
                pre = pre.addcmul_(rows[:, :, j], w[:, :, j : j + 1])
        h = first.finish(pre)
        for layer in self.layers[1:]:
            h = layer(h)
        return h


class PointNet2(nn.Module):
    """PointNet++ segmentation backbone: xyz (B, N, 3) -> per-point features (B, N, D).

    The input points serve both as coordinates and as the initial 3-channel feature (normals
    off), as in the benchmark. Build it with `pointnet2_msg` / `pointnet2_ssg` or
    `xpoint.models.registry.create_backbone`.

    Args:
        variant: ``"msg"`` (the benchmark's layout) or ``"ssg"``.
        out_dim: D, the channels of the last FP layer.
        width: multiplier on every hidden channel count (`scale_channels`).
    """

    def __init__(self, variant: str = "msg", out_dim: int = 128, width: float = 1.0) -> None:
        super().__init__()
        if variant not in ("msg", "ssg"):
            raise ValueError(f"variant must be msg or ssg, got {variant!r}")
        if out_dim < 1:
            raise ValueError(f"out_dim must be positive, got {out_dim}")
        self.variant = variant
        self.out_dim = int(out_dim)
        self.width = float(width)

        def c(channels: Sequence[int]) -> list[int]:
            return [scale_channels(ch, width) for ch in channels]

        if variant == "msg":
            self.sa1 = SetAbstraction(
                512,
                [0.1, 0.2, 0.4],
                [32, 64, 128],
                3,
                [c([32, 32, 64]), c([64, 64, 128]), c([64, 96, 128])],
            )
            self.sa2 = SetAbstraction(
                128,
                [0.4, 0.8],
                [64, 128],
                self.sa1.out_channels,
                [c([128, 128, 256]), c([128, 196, 256])],
                reference_points=512,
            )
            fp1 = c([128]) + [self.out_dim]
        else:
            self.sa1 = SetAbstraction(512, [0.2], [32], 3, [c([64, 64, 128])])
            self.sa2 = SetAbstraction(
                128, [0.4], [64], self.sa1.out_channels, [c([128, 128, 256])], reference_points=512
            )
            fp1 = c([128, 128]) + [self.out_dim]
        self.sa3 = GlobalAbstraction(self.sa2.out_channels, c([256, 512, 1024]))
        self.fp3 = FeaturePropagation(self.sa2.out_channels, self.sa3.out_channels, c([256, 256]))
        self.fp2 = FeaturePropagation(self.sa1.out_channels, self.fp3.out_channels, c([256, 128]))
        self.fp1 = FeaturePropagation(6, self.fp2.out_channels, fp1)

    def forward(self, xyz: Tensor) -> Tensor:
        """Per-point features (B, N, D) of unit-sphere-normalised points xyz (B, N, 3)."""
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected shape (B, N, 3), got {tuple(xyz.shape)}")
        if xyz.shape[1] < 16:
            raise ValueError(f"PointNet++ needs at least 16 points per shape, got {xyz.shape[1]}")
        l1_xyz, l1 = self.sa1(xyz, xyz)
        l2_xyz, l2 = self.sa2(l1_xyz, l1, fps_ordered=True)
        l3 = self.sa3(l2_xyz, l2)
        l2 = self.fp3(l2_xyz, None, l2, l3)
        l1 = self.fp2(l1_xyz, l2_xyz, l1, l2)
        return self.fp1(xyz, l1_xyz, torch.cat([xyz, xyz], dim=-1), l1)


@register_backbone("pointnet2_msg")
def pointnet2_msg(cfg: ModelConfig) -> PointNet2:
    """The benchmark's PointNet++ MSG (at ``cfg.width == 1``), D = ``cfg.feature_dim``."""
    return PointNet2("msg", cfg.feature_dim, cfg.width)


@register_backbone("pointnet2_ssg")
def pointnet2_ssg(cfg: ModelConfig) -> PointNet2:
    """PointNet++ SSG, D = ``cfg.feature_dim``, hidden channels scaled by ``cfg.width``."""
    return PointNet2("ssg", cfg.feature_dim, cfg.width)
