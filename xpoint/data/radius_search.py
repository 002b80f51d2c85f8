"""Fixed-radius neighbours of a point cloud on a uniform grid (NumPy only).

`radius_pairs(points, r)` gives every ordered pair (i, j), i == j included, whose squared
distance, summed as `((dx*dx + dy*dy) + dz*dz)` in float64, is below `r * r`: the sum and the
strict test of nanoflann's radius search (open3d's `KDTreeFlann.SearchRadius`) and of SciPy's
cKDTree distances, so the scan checks built on it (`xpoint.data.dbscan`) find the neighbours
open3d finds. Cells are a little wider than `r`, so a pair within `r` always lies in two
neighbouring cells (no pair is lost to rounding at a cell border).

`nearest_other_distances(points)` gives each point's distance to its nearest other point, as
`cKDTree(points).query(points, k=2)[0][:, 1]` does (a duplicate point is at distance 0).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

_CELL_MARGIN = 1.0 + 1e-9
"""Cell width / radius: wider than the radius, so rounding cannot put a pair two cells apart."""
_BRUTE_BLOCK = 1 << 20
"""Pairs per block when nearest distances are searched by brute force."""


def squared_distances(points: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(K,) float64 squared distances of the pairs (i[k], j[k]), summed x, y, z in that order."""
    x, y, z = (np.ascontiguousarray(points[:, k]) for k in range(3))
    return _squared(x, y, z, i, j)


def _squared(x: np.ndarray, y: np.ndarray, z: np.ndarray, i: np.ndarray, j: np.ndarray):
    dx, dy, dz = x[i] - x[j], y[i] - y[j], z[i] - z[j]
    return (dx * dx + dy * dy) + dz * dz


_TABLE_CELLS = 1 << 22
"""Grids of at most this many cells find a cell's points through a dense table, larger ones
by binary search over the occupied cells (the same runs either way)."""


def _cell_runs(
    points: np.ndarray, width: float
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per offset of the 27 cells around each point's cell: (points with a non-empty cell
    there, where that cell's points start in `order`, how many there are, `order`)."""
    cells = np.floor((points - points.min(axis=0)) / width).astype(np.int64) + 1
    dims = cells.max(axis=0) + 2
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(key, kind="stable")
    cell_keys, start, count = np.unique(key[order], return_index=True, return_counts=True)
    table = int(np.prod(dims)) <= _TABLE_CELLS
    if table:  # every query key lies in [0, prod(dims)): the cells are 1..max+1 per axis
        first_of = np.zeros(int(np.prod(dims)), dtype=np.int64)
        size_of = np.zeros(int(np.prod(dims)), dtype=np.int64)
        first_of[cell_keys], size_of[cell_keys] = start, count
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                query = key + (dx * dims[1] + dy) * dims[2] + dz
                if table:
                    sizes = size_of[query]
                    hit = np.flatnonzero(sizes)
                    if hit.size:
                        yield hit, first_of[query[hit]], sizes[hit], order
                    continue
                pos = np.minimum(np.searchsorted(cell_keys, query), len(cell_keys) - 1)
                hit = np.flatnonzero(cell_keys[pos] == query)
                if hit.size:
                    yield hit, start[pos[hit]], count[pos[hit]], order


def _cell_pairs(points: np.ndarray, width: float) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Candidate pairs (i, j): j in one of the 27 cells around i's cell, one offset at a time."""
    for hit, first, size, order in _cell_runs(points, width):
        i = np.repeat(hit, size)
        within = np.arange(i.size) - np.repeat(np.cumsum(size) - size, size)
        yield i, order[np.repeat(first, size) + within]


def candidate_count(points: np.ndarray, radius: float) -> int:
    """How many candidate pairs `radius_pairs(points, radius)` would test (its memory and time
    grow with it)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return 0
    return int(sum(size.sum() for _, _, size, _ in _cell_runs(pts, float(radius) * _CELL_MARGIN)))


def radius_pairs(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All ordered pairs (i, j) with squared distance < radius**2, each point with itself too.

    Args:
        points: (M, 3) finite coordinates (float64 is used).
        radius: > 0 and finite.

    Returns:
        (i, j, d2): (K,) int64, int64 and float64 (the squared distances), sorted by i, then j.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), np.zeros(0)
    limit = float(radius) * float(radius)
    cols = [np.ascontiguousarray(pts[:, k]) for k in range(3)]
    out_i, out_j, out_d2 = [], [], []
    for i, j in _cell_pairs(pts, float(radius) * _CELL_MARGIN):
        d2 = _squared(cols[0], cols[1], cols[2], i, j)
        near = d2 < limit
        out_i.append(i[near])
        out_j.append(j[near])
        out_d2.append(d2[near])
    i, j, d2 = (np.concatenate(v) for v in (out_i, out_j, out_d2))
    order = np.argsort(i * len(pts) + j, kind="stable")  # 27 sorted runs: a quick merge
    return i[order], j[order], d2[order]


def row_starts(i: np.ndarray) -> np.ndarray:
    """Positions where a new value starts in the sorted array i."""
    if i.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, i[1:] != i[:-1]])


def _brute_nearest_other(pts: np.ndarray, which: np.ndarray) -> np.ndarray:
    """(len(which),) squared distance of each pts[which[k]] to its nearest other point."""
    out = np.empty(len(which))
    step = max(1, _BRUTE_BLOCK // max(1, len(pts)))
    others = np.arange(len(pts))
    for s in range(0, len(which), step):
        rows = which[s : s + step]
        i = np.repeat(rows, len(pts))
        j = np.tile(others, len(rows))
        d2 = squared_distances(pts, i, j).reshape(len(rows), len(pts))
        d2[np.arange(len(rows)), rows] = np.inf  # not the point itself
        out[s : s + step] = d2.min(axis=1)
    return out


def nearest_other_distances(
    points: np.ndarray, pairs: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> np.ndarray:
    """(M,) distance of each point to its nearest other point (M >= 2; inf for M == 1).

    `pairs`: `radius_pairs(points, r)` for any r: points with a neighbour within r take it
    from there; the others (a sparse cloud's) are searched by brute force against every point.
    The same values as `cKDTree.query(points, k=2)`'s second column (squared sums as
    `squared_distances`, then the square root).
    """
    pts = np.asarray(points, dtype=np.float64)
    i, j, d2 = pairs  # every point is paired with itself: one run per point
    best = np.minimum.reduceat(np.where(i == j, np.inf, d2), row_starts(i))
    far = np.flatnonzero(~np.isfinite(best))
    if far.size:
        best[far] = _brute_nearest_other(pts, far)
    return np.sqrt(best)


__all__ = [
    "candidate_count",
    "nearest_other_distances",
    "radius_pairs",
    "row_starts",
    "squared_distances",
]
