"""Space-filling-curve serialization of voxel grids (PTv3's point ordering), vectorised.

PTv3 (Wu et al., CVPR 2024) orders the voxels of a point cloud along space-filling curves so that
neighbours in the order are neighbours in space; attention then runs over fixed-size patches of
that order. Four orders, as in Pointcept: ``z`` (Morton), ``hilbert``, and their *transposed*
variants ``z-trans`` / ``hilbert-trans``, which swap the x and y axes before encoding.

Codes (all int64):

* `z_order_encode`: bit ``i`` of x, y, z goes to bit ``3 i + 2``, ``3 i + 1``, ``3 i`` of the code.
* `hilbert_encode`: Skilling's transpose algorithm ("Programming the Hilbert curve", AIP Conf.
  Proc. 707, 2004) on the three axes, then the transposed bits are interleaved like the z-order
  (x's bit most significant in each triple). Consecutive codes are face-adjacent cells, and every
  aligned ``2^l`` sub-cube is one contiguous code range, which is what serialized pooling relies
  on: ``code >> 3`` is the code of the parent cell at half the resolution (for both curves).
* `serialize`: ``batch << 3 depth | curve code``, so each shape's voxels are contiguous and in
  batch order after sorting.

`xpoint.ops.reference` holds per-point loop versions used as test oracles.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["ORDERS", "hilbert_encode", "serialize", "z_order_encode"]

ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")
"""The serialization orders PTv3 uses."""


def _check(grid: Tensor, depth: int) -> Tensor:
    if grid.dim() != 2 or grid.shape[1] != 3:
        raise ValueError(f"grid: expected shape (V, 3), got {tuple(grid.shape)}")
    if not 1 <= depth <= 20:
        raise ValueError(f"depth must be in [1, 20] bits per axis, got {depth}")
    grid = grid.long()
    if grid.numel() and (int(grid.min()) < 0 or int(grid.max()) >= 1 << depth):
        raise ValueError(f"grid coordinates must lie in [0, 2**{depth})")
    return grid


def z_order_encode(grid: Tensor, depth: int) -> Tensor:
    """Morton codes (V,) int64 of non-negative integer cells grid (V, 3) with `depth` bits each."""
    grid = _check(grid, depth)
    x, y, z = grid.unbind(1)
    code = torch.zeros_like(x)
    for bit in range(depth):
        code |= ((x >> bit) & 1) << (3 * bit + 2)
        code |= ((y >> bit) & 1) << (3 * bit + 1)
        code |= ((z >> bit) & 1) << (3 * bit)
    return code


def hilbert_encode(grid: Tensor, depth: int) -> Tensor:
    """Hilbert codes (V,) int64 of non-negative integer cells grid (V, 3) with `depth` bits each."""
    grid = _check(grid, depth)
    axes = list(grid.unbind(1))
    q = 1 << (depth - 1)
    while q > 1:  # undo excess work: invert or exchange low bits, from the top bit down
        p = q - 1
        for i in range(3):
            high = (axes[i] & q) != 0
            if i == 0:
                axes[0] = torch.where(high, axes[0] ^ p, axes[0])
                continue
            swap = (axes[0] ^ axes[i]) & p
            axes[0], axes[i] = (
                torch.where(high, axes[0] ^ p, axes[0] ^ swap),
                torch.where(high, axes[i], axes[i] ^ swap),
            )
        q >>= 1
    for i in range(1, 3):  # Gray encode
        axes[i] = axes[i] ^ axes[i - 1]
    t = torch.zeros_like(axes[0])
    q = 1 << (depth - 1)
    while q > 1:
        t = torch.where((axes[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    axes = [a ^ t for a in axes]
    return z_order_encode(torch.stack(axes, 1), depth)


def serialize(grid: Tensor, batch: Tensor, order: str, depth: int) -> Tensor:
    """The serialization code (V,) int64 of cells grid (V, 3) of shapes batch (V,) in `order`.

    ``code = batch << (3 depth) | curve(grid)``; ``*-trans`` orders swap x and y first.
    """
    if order not in ORDERS:
        raise ValueError(f"unknown serialization order {order!r}; choose one of {ORDERS}")
    if order.endswith("-trans"):
        grid = grid[:, [1, 0, 2]]
    curve = z_order_encode if order.startswith("z") else hilbert_encode
    if batch.numel() and (int(batch.max()) + 1) * (1 << (3 * depth)) >= 1 << 62:
        raise ValueError("serialize: too many shapes or too deep a grid for int64 codes")
    return (batch.long() << (3 * depth)) | curve(grid, depth)
