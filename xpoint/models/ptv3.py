"""PointTransformerV3 (Wu et al., CVPR 2024) as an xpoint backbone, scaled to object shapes.

The layout follows PTv3 as its reference implementation (Pointcept, ``PT-v3m1``) defines it,
with xpoint's own pure-PyTorch ops (`xpoint.ops.sparse_conv`, `xpoint.ops.serialization`)
instead of spconv, torch_scatter and flash-attn:

1. **Grid sampling.** Each normalised shape (B, N, 3) is voxelised at ``grid_size``; a voxel's
   input feature is the mean xyz of its points, and ``inverse`` remembers each point's voxel.
2. **Serialization.** Every voxel gets one code per order (z, z-trans, hilbert, hilbert-trans;
   ``batch << 3 depth | curve``); sorting the codes gives each order's permutation. In training
   the orders are shuffled at every resolution (``shuffle_orders``), so blocks see different
   curves; block ``i`` of a stage uses order ``i % len(orders)``.
3. **Embedding.** A submanifold sparse convolution (kernel ``embed_kernel``) + BatchNorm + GELU.
4. **Encoder stages.** Stage 0 runs at full resolution; every later stage starts with
   serialized grid pooling (stride 2: cells whose codes agree after ``>> 3`` merge; Linear, max
   over the cell, BatchNorm, GELU; coordinates averaged; grid halved).
5. **Blocks** (pre-norm): ``x += xCPE(x)`` (submanifold 3x3x3 conv + Linear + LayerNorm, the
   conditional positional encoding); ``x += DropPath(Attn(LN(x)))``; ``x += DropPath(MLP(LN(x)))``.
6. **Serialized patch attention.** In the block's order, each shape's voxels are cut into patches
   of ``k = min(patch_size, the shape's voxel count)``; a shape whose count is not a multiple of
   k has its last patch filled with the voxels just before it (Pointcept's padding), attention
   runs per patch with `F.scaled_dot_product_attention` (fused kernels on a GPU; one call per
   run of shapes with equal k), and the padded duplicates are dropped. A shape's patches depend
   on the shape alone, so results do not depend on the batch (as with Pointcept's flash-attn
   variable-length path).
7. **Decoder stages** (serialized unpooling): the coarse features (Linear + BN + GELU) are copied
   to the finer voxels they pooled and added to the skip features of the encoder stage at that
   resolution (Linear + BN + GELU), then blocks.
8. **Map back.** The finest voxel features go back to every input point through ``inverse``, and
   a Linear maps them to D.

Differences from Pointcept, on purpose: the voxel feature is the mean point (Pointcept's
training-time grid sampling keeps a random point per voxel, its test time several passes); orders
are not shuffled in eval mode, so inference is deterministic; variable-length patches are run as
fixed-size SDPA batches grouped by patch length instead of flash-attn's variable-length kernel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from xpoint.config import ModelConfig, PTv3Config
from xpoint.models.registry import register_backbone
from xpoint.ops.serialization import ORDERS, serialize
from xpoint.ops.sparse_conv import SubMConv3d, build_neighbours

__all__ = [
    "PTv3",
    "SerializedAttention",
    "SparsePoints",
    "grid_sample",
    "patch_padding",
    "reduced_precision_attention",
]


# --- the sparse point structure -----------------------------------------------------------------


@dataclass
class SparsePoints:
    """The voxels of a batch of shapes at one resolution (V voxels, O orders).

    Attributes:
        feat: (V, C) features.
        coord: (V, 3) mean xyz of the points in each voxel.
        grid: (V, 3) int64 non-negative cell coordinates.
        batch: (V,) int64 shape index (voxels sorted by shape).
        counts: voxels per shape (B ints).
        code / order / inverse: (O, V) int64 serialization codes, the sorting permutation of each
            order (``order[o, j]``: the voxel at position j) and its inverse.
        depth: bits per axis of the codes.
    """

    feat: Tensor
    coord: Tensor
    grid: Tensor
    batch: Tensor
    counts: list[int]
    code: Tensor
    order: Tensor
    inverse: Tensor
    depth: int
    cache: dict[object, Any] = field(default_factory=dict)

    def neighbours(self) -> Tensor:
        """The (27, V) submanifold 3x3x3 neighbour table of this grid (built once)."""
        if "neighbours" not in self.cache:
            coords = torch.cat([self.batch.unsqueeze(1), self.grid], dim=1)
            self.cache["neighbours"] = build_neighbours(coords, 3)
        return self.cache["neighbours"]


def _orders_of(code: Tensor, shuffle: bool) -> tuple[Tensor, Tensor, Tensor]:
    """(code, order, inverse) for codes (O, V), the O rows shuffled when asked."""
    order = torch.argsort(code, dim=1)
    inverse = torch.empty_like(order)
    inverse.scatter_(1, order, torch.arange(code.shape[1], device=code.device).expand_as(order))
    if shuffle:
        perm = torch.randperm(code.shape[0]).to(code.device)
        code, order, inverse = code[perm], order[perm], inverse[perm]
    return code, order, inverse


def grid_sample(
    xyz: Tensor, grid_size: float, orders: tuple[str, ...], shuffle: bool
) -> tuple[SparsePoints, Tensor]:
    """Voxelise shapes xyz (B, N, 3) and serialize the voxels.

    Returns:
        (points, inverse): the `SparsePoints` (feat = mean xyz, (V, 3)) and (B * N,) int64 the
        voxel of every input point (row-major over B, N).
    """
    b, n, _ = xyz.shape
    flat = xyz.reshape(b * n, 3).float()
    cells = torch.floor(xyz.float() / grid_size).long()
    cells = (cells - cells.amin(dim=1, keepdim=True)).reshape(b * n, 3)
    batch = torch.arange(b, device=xyz.device).repeat_interleave(n)
    extent = int(cells.max()) + 1 if cells.numel() else 1
    key = ((batch * extent + cells[:, 0]) * extent + cells[:, 1]) * extent + cells[:, 2]
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    v = counts.numel()
    coord = torch.zeros(v, 3, device=xyz.device, dtype=flat.dtype).index_add_(0, inverse, flat)
    coord = coord / counts.unsqueeze(1).to(coord.dtype)
    grid = torch.zeros(v, 3, dtype=torch.long, device=xyz.device)
    grid[inverse] = cells
    vox_batch = torch.zeros(v, dtype=torch.long, device=xyz.device)
    vox_batch[inverse] = batch
    depth = max(1, int(grid.max()).bit_length()) if v else 1
    code = torch.stack([serialize(grid, vox_batch, o, depth) for o in orders])
    code, order, inv = _orders_of(code, shuffle)
    per_shape = torch.bincount(vox_batch, minlength=b).tolist()
    points = SparsePoints(coord, coord, grid, vox_batch, per_shape, code, order, inv, depth)
    return points, inverse


# --- patch attention ----------------------------------------------------------------------------


def patch_padding(
    counts: list[int], patch: int, device: torch.device
) -> tuple[Tensor, Tensor, list[tuple[int, int, int]]]:
    """Pointcept's patches for shapes of `counts` voxels (contiguous, in serialized order).

    A shape of n voxels has patches of k = min(patch, n) voxels: n is rounded up to a multiple of
    k, and the slots of the incomplete last patch repeat the voxels just before it. So a shape's
    patches depend on the shape alone, never on the rest of the batch.

    Returns:
        (pad, unpad, groups): pad (V_pad,) the serialized position each padded slot reads; unpad
        (V,) the padded slot of each serialized position; groups: runs of padded slots
        ``(start, stop, k)`` whose patches all have k voxels.
    """
    pads: list[Tensor] = []
    unpads: list[Tensor] = []
    groups: list[tuple[int, int, int]] = []
    start = start_pad = 0
    for n in counts:
        k = max(1, min(patch, n))
        n_pad = -(-n // k) * k
        idx = torch.arange(start, start + n, device=device)
        unpads.append(torch.arange(start_pad, start_pad + n, device=device))
        if n_pad != n:
            rest = n % k
            idx = torch.cat([idx, idx[n - k : n - rest]])  # the voxels before the last patch
        pads.append(idx)
        if groups and groups[-1][2] == k and groups[-1][1] == start_pad:
            groups[-1] = (groups[-1][0], start_pad + n_pad, k)
        else:
            groups.append((start_pad, start_pad + n_pad, k))
        start, start_pad = start + n, start_pad + n_pad
    return torch.cat(pads), torch.cat(unpads), groups


class SerializedAttention(nn.Module):
    """Multi-head self-attention within patches of a serialization order.

    Args:
        channels: C (divisible by `heads`).
        heads: H.
        patch_size: the largest patch K (smaller when a shape has fewer voxels).
        order_index: which of the point structure's orders this layer uses.
        qkv_bias: bias in the qkv projection.
        attn_drop: attention dropout (training only).
    """

    def __init__(
        self,
        channels: int,
        heads: int,
        patch_size: int,
        order_index: int,
        qkv_bias: bool = True,
        attn_drop: float = 0.0,
    ) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels {channels} are not divisible by heads {heads}")
        if patch_size < 1:
            raise ValueError(f"patch_size must be >= 1, got {patch_size}")
        self.channels, self.heads = channels, heads
        self.patch_size, self.order_index = int(patch_size), int(order_index)
        self.attn_drop = float(attn_drop)
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)

    def forward(self, feat: Tensor, points: SparsePoints) -> Tensor:
        """feat (V, C) of `points` -> (V, C)."""
        key = ("patches", self.patch_size)
        if key not in points.cache:
            points.cache[key] = patch_padding(points.counts, self.patch_size, feat.device)
        pad, unpad, groups = points.cache[key]
        o = self.order_index % points.order.shape[0]
        order, inverse = points.order[o], points.inverse[o]
        c, h = self.channels, self.heads
        qkv = self.qkv(feat)[order[pad]]  # (V_pad, 3C) in serialized, padded order
        outs = []
        for start, stop, k in groups:
            part = qkv[start:stop].reshape(-1, k, 3, h, c // h).permute(2, 0, 3, 1, 4)
            q, key_, value = part.unbind(0)  # (patches, H, k, C/H)
            outs.append(self._attend(q, key_, value).transpose(1, 2).reshape(-1, c))
        out = torch.cat(outs)[unpad][inverse]
        return self.proj(out)

    def _attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """SDPA over (patches, H, k, C/H). When gradients flow on a CPU in reduced precision it
        runs as `reduced_precision_attention` (two bf16/fp16 batched matmuls and a softmax):
        there PyTorch's bf16 SDPA backward is 6-15x slower than fp32's, and the explicit
        products are 1.7-1.9x faster than fp32 SDPA forward + backward at 128-voxel patches
        (bench/README.md, "Mixed precision"). Inference keeps the fused bf16 SDPA."""
        drop = self.attn_drop if self.training else 0.0
        reduced = q.dtype in (torch.bfloat16, torch.float16)
        if q.device.type == "cpu" and reduced and torch.is_grad_enabled() and q.requires_grad:
            return reduced_precision_attention(q, k, v, drop)
        return F.scaled_dot_product_attention(q, k, v, dropout_p=drop)


def reduced_precision_attention(q: Tensor, k: Tensor, v: Tensor, dropout_p: float = 0.0) -> Tensor:
    """``softmax(q k^T / sqrt(d)) v`` as explicit products, in the inputs' dtype.

    The two products are batched matmuls in q's dtype (bf16 GEMMs, forward and backward); the
    softmax reads the bf16 scores and computes in fp32 internally (PyTorch's reduced-precision
    softmax), then rounds the weights to bf16. Autocast is off inside, so the dtypes are these
    whatever the caller's context. The same function as `F.scaled_dot_product_attention`
    (tests compare it in float64), with dropout on the weights when `dropout_p` > 0.

    Args:
        q, k, v: (..., L, d) of one dtype.

    Returns:
        (..., L, d) in that dtype.
    """
    with torch.autocast(q.device.type, enabled=False):
        scores = torch.matmul(q * (q.shape[-1] ** -0.5), k.transpose(-2, -1))  # (..., L, L)
        weights = torch.softmax(scores, dim=-1)
        if dropout_p > 0.0:
            weights = F.dropout(weights, dropout_p)
        return torch.matmul(weights, v)


# --- blocks -------------------------------------------------------------------------------------


def drop_path(x: Tensor, rate: float, training: bool) -> Tensor:
    """Stochastic depth on rows of x (V, C): drop a row's residual with probability `rate`."""
    if rate <= 0.0 or not training:
        return x
    keep = x.new_empty(x.shape[0], 1).bernoulli_(1.0 - rate)
    return x * keep / (1.0 - rate)


class Block(nn.Module):
    """One PTv3 block: xCPE, then pre-norm serialized attention and MLP with drop path."""

    def __init__(
        self,
        channels: int,
        heads: int,
        patch_size: int,
        order_index: int,
        cfg: PTv3Config,
        drop_path_rate: float,
    ) -> None:
        super().__init__()
        self.cpe = SubMConv3d(channels, channels, 3, bias=True)
        self.cpe_linear = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(
            channels, heads, patch_size, order_index, cfg.qkv_bias, cfg.attn_drop
        )
        self.norm2 = nn.LayerNorm(channels)
        hidden = int(round(channels * cfg.mlp_ratio))
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels)
        )
        self.drop_path_rate = float(drop_path_rate)

    def forward(self, points: SparsePoints) -> SparsePoints:
        feat = points.feat
        cpe = self.cpe(feat, points.neighbours())
        feat = feat + self.cpe_norm(self.cpe_linear(cpe))
        feat = feat + drop_path(
            self.attn(self.norm1(feat), points), self.drop_path_rate, self.training
        )
        feat = feat + drop_path(self.mlp(self.norm2(feat)), self.drop_path_rate, self.training)
        points.feat = feat
        return points


def _linear_bn_gelu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.BatchNorm1d(c_out), nn.GELU())


class SerializedPooling(nn.Module):
    """Stride-2 grid pooling along the serialization: (V, C_in) -> (V', C_out) and the map back."""

    def __init__(self, c_in: int, c_out: int, shuffle_orders: bool) -> None:
        super().__init__()
        self.proj = nn.Linear(c_in, c_out)
        self.norm = nn.BatchNorm1d(c_out)
        self.shuffle_orders = shuffle_orders

    def forward(self, points: SparsePoints) -> tuple[SparsePoints, Tensor]:
        """Returns (the coarse points, (V,) the coarse voxel of every fine voxel)."""
        depth = max(0, points.depth - 1)
        curve = (points.code & ((1 << 3 * points.depth) - 1)) >> 3  # the parent cell's curve code
        code = (points.batch << 3 * depth) | curve  # batches never merge, even at depth 0
        _, cluster, counts = torch.unique(code[0], return_inverse=True, return_counts=True)
        v = counts.numel()
        head = torch.full((v,), points.feat.shape[0], dtype=torch.long, device=code.device)
        head = head.scatter_reduce(
            0, cluster, torch.arange(code.shape[1], device=code.device), "amin"
        )
        feat = self.proj(points.feat)
        pooled = feat.new_zeros(v, feat.shape[1]).scatter_reduce(
            0, cluster.unsqueeze(1).expand_as(feat), feat, "amax", include_self=False
        )
        coord = points.coord.new_zeros(v, 3).index_add_(0, cluster, points.coord)
        coord = coord / counts.unsqueeze(1).to(coord.dtype)
        batch = points.batch[head]
        new_code, order, inverse = _orders_of(code[:, head], self.shuffle_orders and self.training)
        coarse = SparsePoints(
            feat=F.gelu(self.norm(pooled)),
            coord=coord,
            grid=points.grid[head] >> 1,
            batch=batch,
            counts=torch.bincount(batch, minlength=len(points.counts)).tolist(),
            code=new_code,
            order=order,
            inverse=inverse,
            depth=depth,
        )
        return coarse, cluster


class SerializedUnpooling(nn.Module):
    """Copy coarse features to the fine voxels and add the fine stage's skip features."""

    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.proj = _linear_bn_gelu(c_in, c_out)
        self.proj_skip = _linear_bn_gelu(c_skip, c_out)

    def forward(self, coarse: SparsePoints, fine: SparsePoints, cluster: Tensor) -> SparsePoints:
        fine.feat = self.proj_skip(fine.feat) + self.proj(coarse.feat)[cluster]
        return fine


# --- the network --------------------------------------------------------------------------------


def _check_layout(cfg: PTv3Config) -> None:
    stages = len(cfg.enc_depths)
    if not (len(cfg.enc_channels) == len(cfg.enc_heads) == stages) or stages < 1:
        raise ValueError("ptv3: enc_depths, enc_channels and enc_heads need one entry per stage")
    if not (len(cfg.dec_depths) == len(cfg.dec_channels) == len(cfg.dec_heads) == stages - 1):
        raise ValueError(
            "ptv3: dec_depths, dec_channels and dec_heads need one entry per stage - 1"
        )
    unknown = [o for o in cfg.orders if o not in ORDERS]
    if unknown or not cfg.orders:
        raise ValueError(f"ptv3: orders must be a non-empty subset of {ORDERS}, got {cfg.orders}")
    if not cfg.grid_size > 0:
        raise ValueError(f"ptv3: grid_size must be > 0, got {cfg.grid_size}")


def _linspace(end: float, count: int) -> list[float]:
    """`count` evenly spaced drop-path rates from 0 to `end` (plain floats: buildable on meta)."""
    if count <= 1:
        return [0.0] * count
    return [end * i / (count - 1) for i in range(count)]


def _stage(
    channels: int, heads: int, depth: int, patch: int, cfg: PTv3Config, rates: list[float]
) -> nn.ModuleList:
    return nn.ModuleList(Block(channels, heads, patch, i, cfg, rates[i]) for i in range(depth))


class PTv3(nn.Module):
    """PointTransformerV3 backbone: xyz (B, N, 3) -> per-point features (B, N, D).

    Args:
        out_dim: D.
        cfg: the layout (`xpoint.config.PTv3Config`; its defaults are Pointcept's PTv3).
    """

    def __init__(self, out_dim: int, cfg: PTv3Config) -> None:
        super().__init__()
        _check_layout(cfg)
        self.out_dim, self.cfg = int(out_dim), cfg
        self.orders = tuple(cfg.orders)
        enc, dec = list(cfg.enc_channels), list(cfg.dec_channels)
        self.embedding = SubMConv3d(3, enc[0], cfg.embed_kernel, bias=False)
        self.embedding_norm = nn.BatchNorm1d(enc[0])
        enc_rates = _linspace(cfg.drop_path, sum(cfg.enc_depths))
        dec_rates = _linspace(cfg.drop_path, sum(cfg.dec_depths))
        self.pools = nn.ModuleList()
        self.encoder = nn.ModuleList()
        done = 0
        for s, depth in enumerate(cfg.enc_depths):
            if s > 0:
                self.pools.append(SerializedPooling(enc[s - 1], enc[s], cfg.shuffle_orders))
            rates = enc_rates[done : done + depth]
            self.encoder.append(
                _stage(enc[s], cfg.enc_heads[s], depth, cfg.enc_patch_size, cfg, rates)
            )
            done += depth
        self.unpools = nn.ModuleList()
        self.decoder = nn.ModuleList()
        for s in reversed(range(len(dec))):
            c_in = enc[-1] if s == len(dec) - 1 else dec[s + 1]
            self.unpools.append(SerializedUnpooling(c_in, enc[s], dec[s]))
            start = sum(cfg.dec_depths[:s])
            rates = dec_rates[start : start + cfg.dec_depths[s]][::-1]
            self.decoder.append(
                _stage(dec[s], cfg.dec_heads[s], cfg.dec_depths[s], cfg.dec_patch_size, cfg, rates)
            )
        last = dec[0] if dec else enc[0]
        self.output = nn.Linear(last, self.out_dim)

    def forward(self, xyz: Tensor) -> Tensor:
        """Per-point features (B, N, D) of unit-sphere-normalised points xyz (B, N, 3)."""
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected shape (B, N, 3), got {tuple(xyz.shape)}")
        b, n, _ = xyz.shape
        shuffle = self.cfg.shuffle_orders and self.training
        points, inverse = grid_sample(xyz, self.cfg.grid_size, self.orders, shuffle)
        emb = self.embedding(points.feat, self._embedding_table(points))
        points.feat = F.gelu(self.embedding_norm(emb))
        stack: list[tuple[SparsePoints, Tensor | None]] = []
        cluster: Tensor | None = None
        for s, blocks in enumerate(self.encoder):
            if s > 0:
                stack.append((points, cluster))
                points, cluster = self.pools[s - 1](points)
            for block in blocks:  # type: ignore[attr-defined]  # a ModuleList of ModuleLists
                points = block(points)
        for unpool, blocks in zip(self.unpools, self.decoder):
            fine, fine_cluster = stack.pop()
            points = unpool(points, fine, cluster)
            cluster = fine_cluster
            for block in blocks:  # type: ignore[attr-defined]  # a ModuleList of ModuleLists
                points = block(points)
        return self.output(points.feat[inverse]).reshape(b, n, self.out_dim)

    def _embedding_table(self, points: SparsePoints) -> Tensor:
        if self.cfg.embed_kernel == 3:
            return points.neighbours()
        coords = torch.cat([points.batch.unsqueeze(1), points.grid], dim=1)
        return build_neighbours(coords, self.cfg.embed_kernel)


@register_backbone("ptv3")
def ptv3(cfg: ModelConfig) -> PTv3:
    """PointTransformerV3 with D = ``cfg.feature_dim`` and the layout ``cfg.ptv3``."""
    return PTv3(cfg.feature_dim, cfg.ptv3)
