"""Submanifold sparse 3D convolution in pure PyTorch (CPU and CUDA, autograd-friendly).

A sparse voxel grid is V active sites with integer coordinates ``coords`` (V, 4) =
``(batch, x, y, z)`` and features (V, C_in). A *submanifold* convolution (Graham et al.; what
spconv's ``SubMConv3d`` computes) evaluates a dense ``k x k x k`` convolution only at the active
sites and reads only active sites: inactive neighbours count as zero and no new site is created,

    out[v] = bias + sum_{o in offsets} W[o]^T x[site(coords[v] + o)]      (missing site: 0).

How it is computed here:

1. `build_neighbours`: the sites' coordinates are packed into one int64 key each and sorted once;
   the neighbour of every site at every kernel offset is found with one `torch.searchsorted` per
   offset (-1 where the neighbour is not active). The (K, V) table depends only on the grid, so a
   network builds it once per resolution and shares it between all convolutions on that grid.
2. `submanifold_conv3d`: the features are gathered through the table into a (V, K * C_in)
   "im2col" matrix (a zero row stands in for missing neighbours) and multiplied with the weight
   (K * C_in, C_out) in one GEMM, in chunks of sites to bound memory. Everything is ordinary
   differentiable tensor algebra, so autograd gives the backward (a scatter-add for the input
   gradient, a GEMM for the weight gradient) on any device and in any autocast dtype.

Kernel offsets are enumerated with x slowest and z fastest, ``(dx, dy, dz)`` each in
``-r..r`` (``r = k // 2``); offset index ``((dx + r) * k + (dy + r)) * k + (dz + r)``. So the
weight ``W[o, c_in, c_out]`` corresponds to a dense ``Conv3d`` weight
``w[c_out, c_in, dx + r, dy + r, dz + r]`` (cross-correlation, padding r), which is how the slow
oracle `xpoint.ops.reference.submanifold_conv3d_ref` checks it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = [
    "SubMConv3d",
    "build_neighbours",
    "kernel_offsets",
    "submanifold_conv3d",
]

_GATHER_ELEMENTS = 1 << 24
"""Gathered elements per chunk of `submanifold_conv3d` (64 MiB in fp32)."""


def _check_kernel_size(kernel_size: int) -> None:
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd number, got {kernel_size}")


def kernel_offsets(kernel_size: int = 3, device: torch.device | str | None = None) -> Tensor:
    """The (K, 3) int64 offsets of a cubic kernel, x slowest, z fastest (K = kernel_size**3)."""
    _check_kernel_size(kernel_size)
    r = kernel_size // 2
    axis = torch.arange(-r, r + 1, device=device)
    grid = torch.meshgrid(axis, axis, axis, indexing="ij")
    return torch.stack(grid, dim=-1).reshape(-1, 3)


def _pack(coords: Tensor, base: Tensor, extent: Tensor) -> Tensor:
    """One int64 key per (batch, x, y, z) row; coordinates already shifted to >= 0."""
    b, x, y, z = (coords[:, i] for i in range(4))
    return ((b * extent[0] + x) * extent[1] + y) * extent[2] + z + base


def build_neighbours(coords: Tensor, kernel_size: int = 3) -> Tensor:
    """The neighbour table of a sparse grid: (K, V) int64 site index, -1 where inactive.

    Args:
        coords: (V, 4) integer ``(batch, x, y, z)`` of distinct active sites (any order, any
            sign).
        kernel_size: k of the cubic kernel (odd); K = k**3 offsets (`kernel_offsets` order).

    Returns:
        ``table[o, v]``: the index of the site at ``coords[v] + offset[o]`` (same batch), or -1.

    Raises:
        ValueError: coords is not (V, 4) or holds duplicate sites.
    """
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords: expected shape (V, 4), got {tuple(coords.shape)}")
    coords = coords.long()
    num = coords.shape[0]
    offsets = kernel_offsets(kernel_size, coords.device)
    if num == 0:
        return torch.empty(len(offsets), 0, dtype=torch.long, device=coords.device)
    r = kernel_size // 2
    low = coords[:, 1:].amin(0)
    # shift so every neighbour coordinate is >= 0; leave room of r on both sides of each axis
    shifted = torch.cat([coords[:, :1], coords[:, 1:] - low + r], dim=1)
    extent = shifted[:, 1:].amax(0) + r + 1  # (3,)
    if float(coords[:, 0].max() + 1) * float(extent.prod()) >= 2.0**62:
        raise ValueError("build_neighbours: the grid is too large to pack into int64 keys")
    zero = torch.zeros((), dtype=torch.long, device=coords.device)
    keys = _pack(shifted, zero, extent)
    sorted_keys, order = torch.sort(keys)
    if num > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise ValueError("build_neighbours: coords holds duplicate sites")
    # the key of coords + offset is key + packed(offset): one add per offset
    step = torch.stack([extent[1] * extent[2], extent[2], torch.ones_like(extent[2])])
    deltas = (offsets * step).sum(1)  # (K,)
    query = keys.unsqueeze(0) + deltas.unsqueeze(1)  # (K, V)
    pos = torch.searchsorted(sorted_keys, query).clamp_(max=num - 1)
    found = sorted_keys[pos] == query
    return torch.where(found, order[pos], torch.full_like(pos, -1))


def submanifold_conv3d(
    features: Tensor, neighbours: Tensor, weight: Tensor, bias: Tensor | None = None
) -> Tensor:
    """Submanifold sparse convolution of (V, C_in) features -> (V, C_out).

    Args:
        features: (V, C_in) features of the active sites.
        neighbours: (K, V) table from `build_neighbours` (-1: inactive neighbour).
        weight: (K, C_in, C_out), offset order of `kernel_offsets`.
        bias: optional (C_out,).

    Returns:
        (V, C_out) in the dtype of ``features @ weight`` (autocast applies to the GEMM).
    """
    k, v = neighbours.shape
    if features.dim() != 2 or features.shape[0] != v:
        raise ValueError(
            f"features: expected ({v}, C_in) for a table of {v} sites, got {tuple(features.shape)}"
        )
    if weight.dim() != 3 or weight.shape[0] != k or weight.shape[1] != features.shape[1]:
        raise ValueError(
            f"weight: expected ({k}, {features.shape[1]}, C_out), got {tuple(weight.shape)}"
        )
    c_in, c_out = weight.shape[1], weight.shape[2]
    index = torch.where(neighbours < 0, v, neighbours).t()  # (V, K)
    dtype = _gemm_dtype(features)
    needs_grad = features.requires_grad or weight.requires_grad
    if dtype in (torch.bfloat16, torch.float16) and torch.is_grad_enabled() and needs_grad:
        out = _ReducedSubmanifoldConv.apply(features, index, weight, dtype)
    else:
        out = _gathered_products(features, index, weight.reshape(k * c_in, c_out))
    if bias is not None:
        out = out + bias.to(out.dtype)
    return out


def _gemm_dtype(features: Tensor) -> torch.dtype:
    """The dtype ``features @ weight`` computes in: autocast's when it is on for the device."""
    kind = features.device.type
    if kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind):
        return torch.get_autocast_dtype(kind)
    return features.dtype


def _gathered_products(features: Tensor, index: Tensor, flat_weight: Tensor) -> Tensor:
    """``sum_k W[k]^T features[index[:, k]]`` for every row of index (V, K) (value V: the zero
    site) with flat_weight (K * C_in, C_out): the im2col GEMM in chunks of rows."""
    v, k = index.shape
    c_in = features.shape[1]
    padded = torch.cat([features, features.new_zeros(1, c_in)])
    chunk = max(1, _GATHER_ELEMENTS // max(1, k * c_in))
    outs = []
    for start in range(0, v, chunk):
        rows = index[start : start + chunk]
        cols = padded.index_select(0, rows.reshape(-1)).reshape(rows.shape[0], k * c_in)
        outs.append(cols @ flat_weight)
    return torch.cat(outs) if outs else features.new_zeros(0, flat_weight.shape[1])


class _ReducedSubmanifoldConv(torch.autograd.Function):
    """The submanifold convolution without its bias, in `dtype` (bf16/fp16), whose backward
    needs no scatter.

    The neighbour relation of a submanifold grid is symmetric: u is v's neighbour at offset o
    exactly when v is u's at -o, and offset K-1-j is minus offset j. So the input gradient is
    itself a submanifold convolution of the output gradient through the *same* table, with the
    flipped, transposed weight ``W'[j] = W[K-1-j]^T``: gathers and GEMMs. Autograd's backward
    of the gather is an `index_add_`, which on a CPU round-trips bf16 through fp32 (2-3x slower
    than the GEMMs it follows). The weight gradient re-gathers the im2col rows chunk by chunk
    (nothing of size (V, K * C_in) is kept for the backward) and sums the chunks in fp32.
    Works in any dtype; tests check it against the plain path in float64.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, features: Tensor, index: Tensor, weight: Tensor, dtype: torch.dtype
    ) -> Tensor:
        k, c_in, c_out = weight.shape
        with torch.autocast(features.device.type, enabled=False):
            feats = features.to(dtype)
            out = _gathered_products(feats, index, weight.to(dtype).reshape(k * c_in, c_out))
        ctx.save_for_backward(feats, index, weight)
        ctx.input_dtype = features.dtype
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        feats, index, weight = ctx.saved_tensors
        k, c_in, c_out = weight.shape
        grad = grad.to(feats.dtype)
        grad_features = grad_weight = None
        with torch.autocast(feats.device.type, enabled=False):
            if ctx.needs_input_grad[0]:
                mirrored = weight.to(feats.dtype).flip(0).transpose(1, 2)  # (K, C_out, C_in)
                grad_features = _gathered_products(
                    grad, index, mirrored.reshape(k * c_out, c_in)
                ).to(ctx.input_dtype)
            if ctx.needs_input_grad[2]:
                padded = torch.cat([feats, feats.new_zeros(1, c_in)])
                chunk = max(1, _GATHER_ELEMENTS // max(1, k * c_in))
                acc = torch.promote_types(weight.dtype, torch.float32)
                total = torch.zeros(k * c_in, c_out, dtype=acc, device=weight.device)
                for start in range(0, index.shape[0], chunk):
                    rows = index[start : start + chunk]
                    cols = padded.index_select(0, rows.reshape(-1)).reshape(-1, k * c_in)
                    total += (cols.t() @ grad[start : start + chunk]).to(acc)
                grad_weight = total.view(k, c_in, c_out).to(weight.dtype)
        return grad_features, None, grad_weight, None


class SubMConv3d(nn.Module):
    """A submanifold sparse convolution layer: ``(features (V, C_in), table (K, V)) -> (V, C_out)``.

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel_size: k (odd); the table passed to forward must be built with the same k.
        bias: learn a bias.

    The weight (K, C_in, C_out) is initialised like a dense ``Conv3d`` (Kaiming uniform over the
    fan-in K * C_in).
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True
    ) -> None:
        super().__init__()
        _check_kernel_size(kernel_size)  # (no tensors: under the meta device they would import
        # torch's compiler, ~1.5 s of the checkpoint loader's sizing)
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = int(kernel_size)
        volume = self.kernel_size**3
        self.weight = nn.Parameter(torch.empty(volume, self.in_channels, self.out_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        bound = 1.0 / math.sqrt(volume * self.in_channels)
        if self.weight.is_meta:  # sized on the meta device (the checkpoint loader): no values,
            return  # and uniform_ there would import torch's compiler (~1.5 s)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, features: Tensor, neighbours: Tensor) -> Tensor:
        """features (V, C_in), neighbours (K, V) from `build_neighbours` -> (V, C_out)."""
        return submanifold_conv3d(features, neighbours, self.weight, self.bias)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"bias={self.bias is not None}"
        )
