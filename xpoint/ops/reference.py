"""Slow, obviously correct versions of `xpoint.ops.sampling`, used as test oracles.

Plain Python loops over the batch and the points, NumPy float64 arithmetic with exact
coordinate differences. Inputs and outputs are torch tensors (on the CPU) so the tests can
compare them directly with the fast ops. Never use these in a model.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _np(x: Tensor) -> np.ndarray:
    return x.detach().cpu().to(torch.float64).numpy()


def _sq_dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(sum((float(a[i]) - float(b[i])) ** 2 for i in range(len(a))))


def farthest_point_sample_ref(xyz: Tensor, npoint: int) -> Tensor:
    """FPS from index 0: (B, N, 3) -> (B, npoint) int64; ties pick the lowest index."""
    pts = _np(xyz)
    out = np.zeros((pts.shape[0], npoint), dtype=np.int64)
    for b in range(pts.shape[0]):
        n = pts.shape[1]
        min_dist = [float("inf")] * n
        current = 0
        for step in range(npoint):
            out[b, step] = current
            for j in range(n):
                min_dist[j] = min(min_dist[j], _sq_dist(pts[b, j], pts[b, current]))
            best, best_j = -1.0, 0
            for j in range(n):
                if min_dist[j] > best:
                    best, best_j = min_dist[j], j
            current = best_j
    return torch.from_numpy(out)


def ball_query_ref(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """First `nsample` indices with d² < r² in index order, padded with the first found.

    (B, N, 3), (B, S, 3) -> (B, S, nsample) int64; a ball with no point is all 0.
    """
    pts, centres = _np(xyz), _np(new_xyz)
    batch, s = centres.shape[:2]
    out = np.zeros((batch, s, nsample), dtype=np.int64)
    for b in range(batch):
        for i in range(s):
            found: list[int] = []
            for j in range(pts.shape[1]):
                if _sq_dist(pts[b, j], centres[b, i]) < radius * radius:
                    found.append(j)
                    if len(found) == nsample:
                        break
            if found:
                out[b, i] = found + [found[0]] * (nsample - len(found))
    return torch.from_numpy(out)


def knn_distances_ref(x: Tensor, k: int, query: Tensor | None = None) -> Tensor:
    """The k smallest squared distances from each query to `x`, ascending: (B, M, k) float64.

    Compared with the fast `knn` through distances, which are unique even when indices tie.
    """
    pts = _np(x)
    q = pts if query is None else _np(query)
    out = np.zeros((q.shape[0], q.shape[1], k))
    for b in range(q.shape[0]):
        for i in range(q.shape[1]):
            dists = sorted(_sq_dist(q[b, i], pts[b, j]) for j in range(pts.shape[1]))
            out[b, i] = dists[:k]
    return torch.from_numpy(out)


def gather_ref(points: Tensor, idx: Tensor) -> Tensor:
    """out[b, ...] = points[b, idx[b, ...]]: (B, N, C), (B, ...) -> (B, ..., C)."""
    out = torch.empty(*idx.shape, points.shape[-1], dtype=points.dtype)
    for b in range(idx.shape[0]):
        flat = idx[b].reshape(-1)
        rows = out[b].view(-1, points.shape[-1])
        for t in range(flat.numel()):
            rows[t] = points[b, int(flat[t])]
    return out


def three_nn_interpolate_ref(xyz: Tensor, known_xyz: Tensor, known_feats: Tensor) -> Tensor:
    """Inverse squared-distance weights 1/(d²+1e-8) over the 3 nearest known points.

    (B, N, 3), (B, S, 3), (B, S, C) -> (B, N, C) float64; S == 1 repeats the features.
    """
    pts, known, feats = _np(xyz), _np(known_xyz), _np(known_feats)
    batch, n = pts.shape[:2]
    out = np.zeros((batch, n, feats.shape[-1]))
    for b in range(batch):
        for i in range(n):
            dists = sorted((_sq_dist(pts[b, i], known[b, j]), j) for j in range(known.shape[1]))
            nearest = dists[:3]
            weights = [1.0 / (d + 1e-8) for d, _ in nearest]
            total = sum(weights)
            for w, (_, j) in zip(weights, nearest):
                out[b, i] += (w / total) * feats[b, j]
    return torch.from_numpy(out)


def submanifold_conv3d_ref(
    coords: Tensor, features: Tensor, weight: Tensor, bias: Tensor | None = None
) -> Tensor:
    """A dense `Conv3d` on the occupied bounding grid, read at the active sites.

    The oracle of `xpoint.ops.sparse_conv.submanifold_conv3d`: per batch element the features
    are scattered into a dense zero grid spanning the sites (plus the kernel's reach), convolved
    with padding k // 2 and read back at the active sites, so inactive sites count as zero and
    no site is created. Differentiable (autograd through the dense convolution).

    Args:
        coords: (V, 4) integer (batch, x, y, z) of distinct sites.
        features: (V, C_in).
        weight: (K, C_in, C_out) with K = k**3 in `kernel_offsets` order (x slowest).
        bias: optional (C_out,).

    Returns:
        (V, C_out) in the dtype of `features`.
    """
    k = round(weight.shape[0] ** (1 / 3))
    c_in, c_out = weight.shape[1], weight.shape[2]
    dense_weight = weight.reshape(k, k, k, c_in, c_out).permute(4, 3, 0, 1, 2)
    coords = coords.long()
    out = features.new_zeros(features.shape[0], c_out)
    for b in coords[:, 0].unique().tolist():
        rows = (coords[:, 0] == b).nonzero().flatten()
        xyz = coords[rows, 1:]
        xyz = xyz - xyz.amin(0)
        size = (xyz.amax(0) + 1).tolist()
        grid = features.new_zeros(1, c_in, *size)
        grid[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]] = features[rows].t()
        conv = torch.nn.functional.conv3d(grid, dense_weight, bias, padding=k // 2)
        out = out.index_copy(0, rows, conv[0, :, xyz[:, 0], xyz[:, 1], xyz[:, 2]].t())
    return out


def z_order_encode_ref(grid: Tensor, depth: int) -> Tensor:
    """Morton codes by building each code's bit string: x, y, z bit per level, top level first."""
    out = []
    for x, y, z in grid.tolist():
        bits = ""
        for level in reversed(range(depth)):
            bits += f"{(x >> level) & 1}{(y >> level) & 1}{(z >> level) & 1}"
        out.append(int(bits, 2))
    return torch.tensor(out, dtype=torch.long)


def hilbert_encode_ref(grid: Tensor, depth: int) -> Tensor:
    """Hilbert codes point by point: Skilling's AxesToTranspose, then the bit interleave."""
    out = []
    for cell in grid.tolist():
        x = list(cell)
        m = 1 << (depth - 1)
        q = m
        while q > 1:
            p = q - 1
            for i in range(3):
                if x[i] & q:
                    x[0] ^= p
                else:
                    t = (x[0] ^ x[i]) & p
                    x[0] ^= t
                    x[i] ^= t
            q >>= 1
        for i in range(1, 3):
            x[i] ^= x[i - 1]
        t = 0
        q = m
        while q > 1:
            if x[2] & q:
                t ^= q - 1
            q >>= 1
        x = [v ^ t for v in x]
        code = 0
        for level in reversed(range(depth)):
            for i in range(3):
                code = (code << 1) | ((x[i] >> level) & 1)
        out.append(code)
    return torch.tensor(out, dtype=torch.long)
