"""The dominant plane's inliers as open3d's `PointCloud.segment_plane(tol, 3, iterations)` finds
them after `open3d.utility.random.seed(seed)` on one thread (NumPy only, no open3d import).

open3d's RANSAC, which this reproduces step by step:

- its generator is a `std::mt19937(seed)`; NumPy's legacy `RandomState(seed)` is the same
  generator (Knuth's seeding), and 32-bit draws over the full range are its raw outputs;
- each iteration samples 3 distinct indices, each `(draw * M) >> 32` (libstdc++'s
  `uniform_int_distribution`, low products below `2**32 mod M` drawn again), a repeat drawn
  again;
- the plane through them: `n = (p1 - p0) x (p2 - p0)`, skipped when |n| == 0, `n / |n|`,
  `d = -n . p0` (Eigen's sums: `(x + y) + z` for 3-vectors, `(a x + c z) + (b y + d)` for the
  4-vector point-plane product);
- its inliers: |plane . (p, 1)| < tol; the best plane has the most inliers, ties going to the
  smaller `sum(|distance|) / sqrt(count)` (summed in index order); after each better plane
  the loop stops once the count of evaluated iterations exceeds
  `min(log(1 - 0.99999999) / log(1 - fitness**3), iterations)` (truncated to an integer);
- the result: the points within tol of the best plane.

Iterations are evaluated in blocks (all points against a block of planes at once) and the
loop's rules applied to the block's results in order; a plane's error sum is only formed when
its inlier count could make it the best.
"""

from __future__ import annotations

import math

import numpy as np

PROBABILITY = 0.99999999
"""open3d's default `probability` of `segment_plane`: the early stop's confidence."""
_BLOCK = 64
"""Planes evaluated together."""


class _Sampler:
    """Index triples drawn as open3d's `RandomSampler` draws them: an index from
    `std::uniform_int_distribution<size_t>(0, M - 1)` (libstdc++: Lemire's multiply-and-shift
    with its rejection of the low products) until 3 distinct ones."""

    def __init__(self, seed: int, m: int) -> None:
        self.rng = np.random.RandomState(int(seed) % 2**32)  # = std::mt19937(seed)
        self.m = m
        self.threshold = (2**32 - m) % m  # libstdc++: -range % range, in 32 bits
        self.pool: list[int] = []
        self.pos = 0

    def _index(self) -> int:
        while True:
            if self.pos == len(self.pool):
                self.pool = self.rng.randint(2**32, size=256, dtype=np.uint32).tolist()
                self.pos = 0
            product = self.pool[self.pos] * self.m
            self.pos += 1
            if (product & 0xFFFFFFFF) >= self.threshold:
                return product >> 32

    def triples(self, count: int) -> np.ndarray:
        """(count, 3) int64: the next `count` samples."""
        out = np.empty((count, 3), dtype=np.int64)
        for k in range(count):
            got: list[int] = []
            while len(got) < 3:
                idx = self._index()
                if idx not in got:
                    got.append(idx)
            out[k] = got
        return out


def _planes(pts: np.ndarray, triples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((K, 4) planes (a, b, c, d), (K,) bool valid) through the triples, as open3d's
    `ComputeTrianglePlane` (invalid: collinear points, all coefficients 0)."""
    p0, p1, p2 = pts[triples[:, 0]], pts[triples[:, 1]], pts[triples[:, 2]]
    e0, e1 = p1 - p0, p2 - p0
    n = np.stack(
        [
            e0[:, 1] * e1[:, 2] - e0[:, 2] * e1[:, 1],
            e0[:, 2] * e1[:, 0] - e0[:, 0] * e1[:, 2],
            e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0],
        ],
        axis=1,
    )
    norm = np.sqrt((n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1]) + n[:, 2] * n[:, 2])
    valid = norm != 0
    n = n / np.where(valid, norm, 1.0)[:, None]
    d = -((n[:, 0] * p0[:, 0] + n[:, 1] * p0[:, 1]) + n[:, 2] * p0[:, 2])
    planes = np.c_[n, d]
    planes[~valid] = 0.0
    return planes, valid


def _distances(pts: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(K, M) |plane . (p, 1)| in Eigen's order for a 4-vector dot product,
    `(a x + c z) + (b y + d)`, with two temporaries."""
    a, b, c, d = (planes[:, k : k + 1] for k in range(4))
    x, y, z = (np.ascontiguousarray(pts[:, k]) for k in range(3))
    out = np.multiply(a, x)
    tmp = np.multiply(c, z)
    out += tmp
    np.multiply(b, y, out=tmp)
    tmp += d
    out += tmp
    return np.abs(out, out=out)


def _inlier_error(dist: np.ndarray, inside: np.ndarray) -> float:
    """open3d's `error`: the inliers' distances summed one by one in index order."""
    return float(np.add.accumulate(dist[inside])[-1]) if inside.any() else 0.0


def _break_after(fitness: float, iterations: int) -> int:
    """open3d's `break_iteration` after a better plane (a size_t: the double truncated)."""
    if fitness >= 1.0:
        return 0
    denom = math.log(1.0 - fitness**3)
    bound = math.log(1.0 - PROBABILITY) / denom if denom != 0 else math.inf
    return int(min(bound, float(iterations)))


def plane_inliers_ransac(
    points: np.ndarray, tolerance: float, iterations: int = 1000, seed: int = 0
) -> np.ndarray:
    """(M,) bool: inliers of the dominant plane, as open3d's `segment_plane(tolerance, 3,
    iterations)` after `open3d.utility.random.seed(seed)`, on one thread.

    Args:
        points: (M, 3) finite coordinates, M >= 3.
    """
    pts = np.asarray(points, dtype=np.float64)
    m = len(pts)
    sampler = _Sampler(seed, m)
    best_count, best_rmse = 0, 0.0
    best = None
    evaluated, stop = 0, None
    for start in range(0, iterations, _BLOCK):
        triples = sampler.triples(min(_BLOCK, iterations - start))
        planes, valid = _planes(pts, triples)
        dist = _distances(pts, planes)
        inside = dist < tolerance
        counts = inside.sum(axis=1)
        for k in range(len(triples)):
            if stop is not None and evaluated > stop:
                break
            if not valid[k]:
                continue
            count = int(counts[k])
            if count < best_count or count == 0:  # cannot be better: no need for its error
                evaluated += 1
                continue
            rmse = _inlier_error(dist[k], inside[k]) / math.sqrt(count)
            if count > best_count or (count == best_count and rmse < best_rmse):
                best_count, best_rmse, best = count, rmse, planes[k]
                stop = _break_after(count / m, iterations)
            evaluated += 1
        if stop is not None and evaluated > stop:
            break
    if best is None:
        return np.zeros(m, dtype=bool)
    return _distances(pts, best[None, :])[0] < tolerance


__all__ = ["PROBABILITY", "plane_inliers_ransac"]
