"""Turn a user's cloud of M points into the model's input of N points, and map results back.

    prep = preprocess(points, num_points=2048, path="scan.ply")
    scores = model(prep.points)                 # (N, 18)
    per_original = prep.to_original(scores)     # (M, 18): each original point gets the value
                                                # of its nearest sampled point; NaN where dropped

Steps, in order: drop non-finite points; optionally drop statistical outliers; resample to
`num_points` (farthest point sampling from the first remaining point when there are more,
every point plus random repeats when there are fewer); normalise the sampled points to the unit
sphere (centroid, then the largest norm), as the benchmark's `pc_normalize` does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from xpoint.data.transforms import normalize_unit_sphere
from xpoint.errors import DataError


def farthest_point_indices(points: np.ndarray, num_samples: int, start: int = 0) -> np.ndarray:
    """Farthest point sampling: greedily pick the point farthest from those already picked.

    Deterministic: starts at `start`, and ties go to the lowest index. Distances are computed in
    float64.

    Args:
        points: (M, 3).
        num_samples: how many to pick, 1 <= num_samples <= M.
        start: the first index.

    Returns:
        (num_samples,) int64 distinct indices into `points`.
    """
    m = int(points.shape[0])
    if not 1 <= num_samples <= m:
        raise ValueError(f"cannot pick {num_samples} of {m} points")
    pts = np.asarray(points, dtype=np.float64)
    # one contiguous array per axis and in-place ufuncs: ~4x faster than (M, 3) row arithmetic
    xs, ys, zs = (np.ascontiguousarray(pts[:, j]) for j in range(3))
    picked = np.empty(num_samples, dtype=np.int64)
    nearest = np.full(m, np.inf)
    dist, tmp = np.empty(m), np.empty(m)
    current = int(start)
    for i in range(num_samples):
        picked[i] = current
        np.subtract(xs, xs[current], out=dist)
        np.multiply(dist, dist, out=dist)
        for axis in (ys, zs):
            np.subtract(axis, axis[current], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            dist += tmp
        np.minimum(nearest, dist, out=nearest)
        current = int(nearest.argmax())
    return picked


def resample_indices(
    num_available: int, num_points: int, points: np.ndarray | None, rng: np.random.Generator
) -> np.ndarray:
    """Indices that resample `num_available` points to exactly `num_points`.

    More points than needed: farthest point sampling on `points` (from index 0). Fewer: every
    point once, then `num_points - num_available` repeats drawn uniformly with replacement.

    Returns:
        (num_points,) int64.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if num_available > num_points:
        if points is None:
            raise ValueError("farthest point sampling needs the points")
        return farthest_point_indices(points, num_points)
    base = np.arange(num_available, dtype=np.int64)
    if num_available == num_points:
        return base
    extra = rng.integers(0, num_available, size=num_points - num_available, dtype=np.int64)
    return np.concatenate([base, extra])


_KNN_CHUNK_ELEMENTS = 1 << 16
"""Distances per block of `nearest_indices` (512 KiB of float64, in cache: 2048 -> 512 points
took 5.5 ms against 11.2 ms in blocks of 16 MB; the blocks do not change the result)."""


def nearest_indices(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact nearest of `points` for every query, by brute force in float64 with torch.

    The squared distance is the sum over x, y, z of the squared differences (no |a|^2 - 2ab +
    |b|^2 cancellation), as a k-d tree computes it, so the result equals
    `scipy.spatial.cKDTree(points).query(queries, k=1)[1]` except where two points are exactly
    equally near, where it takes the lower index. Q x P distances, in blocks of queries.

    Args:
        queries: (Q, 3).
        points: (P, 3), P >= 1.

    Returns:
        (Q,) int64 indices into `points`.
    """
    import torch  # here, not at the top: `xpoint data` commands import this module without a model

    q = torch.as_tensor(np.asarray(queries, dtype=np.float64))
    p = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if p.shape[0] < 1:
        raise ValueError("no points to search")
    index = torch.empty(q.shape[0], dtype=torch.int64)
    step = max(1, _KNN_CHUNK_ELEMENTS // p.shape[0])
    for lo in range(0, q.shape[0], step):
        block = q[lo : lo + step]
        sq = (block[:, None, 0] - p[None, :, 0]).square_()
        for axis in (1, 2):
            sq += (block[:, None, axis] - p[None, :, axis]).square_()
        index[lo : lo + step] = sq.argmin(dim=1)  # the first minimum: ties to the lower index
    return index.numpy()


def statistical_inliers(
    points: np.ndarray, nb_neighbors: int = 20, std_ratio: float = 2.0
) -> np.ndarray:
    """Statistical outlier test, as open3d's `remove_statistical_outlier`.

    A point is an outlier when its mean distance to its `nb_neighbors` nearest neighbours exceeds
    the mean of that quantity over the cloud by more than `std_ratio` standard deviations.

    Args:
        points: (M, 3) finite.

    Returns:
        (M,) bool, True for inliers.
    """
    from scipy.spatial import cKDTree  # only with outlier removal: M log M, not M^2

    m = int(points.shape[0])
    k = min(nb_neighbors, m - 1)
    if k < 1:
        return np.ones(m, dtype=bool)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    mean_dist = dist[:, 1:].mean(axis=1)  # column 0 is the point itself
    threshold = mean_dist.mean() + std_ratio * mean_dist.std()
    return mean_dist <= threshold


@dataclass
class Preprocessed:
    """A cloud prepared for the model, with everything needed to map results back.

    Attributes:
        points: (N, 3) float32, unit-sphere normalised model input.
        indices: (N,) int64, the original point each input point came from (rows of the array
            given to `preprocess`).
        centroid: (3,) float64 subtracted before scaling.
        scale: the divisor; `original = points * scale + centroid`.
        finite: (M,) bool, original points with finite coordinates.
        kept: (M,) bool, points that took part in sampling (finite and, with outlier removal,
            inliers).
        nearest_sample: (M,) int64, for every finite original point the input point nearest to it
            in original coordinates (a sampled point maps to its own input row); -1 where not
            finite.
    """

    points: np.ndarray
    indices: np.ndarray
    centroid: np.ndarray
    scale: float
    finite: np.ndarray
    kept: np.ndarray
    nearest_sample: np.ndarray

    @property
    def num_original(self) -> int:
        """M, the number of points in the original array."""
        return int(self.finite.shape[0])

    def to_original(self, values: Any, fill: float = np.nan) -> np.ndarray:
        """Spread per-input-point values onto the original points.

        Args:
            values: (N, ...) NumPy array or torch tensor, one row per model input point.
            fill: value for original points that were dropped as non-finite.

        Returns:
            (M, ...) NumPy array: row j holds `values[nearest_sample[j]]`, or `fill`.
        """
        if type(values).__module__.startswith("torch"):
            values = values.detach().cpu().numpy()
        values = np.asarray(values)
        n = int(self.points.shape[0])
        if values.ndim == 0 or values.shape[0] != n:
            raise ValueError(
                f"values must have {n} rows (one per input point), got shape {values.shape}"
            )
        dtype = np.result_type(values.dtype, fill)  # a Python fill is a weak scalar (NEP 50)
        out = np.full((self.num_original,) + values.shape[1:], fill, dtype=dtype)
        out[self.finite] = values[self.nearest_sample[self.finite]]
        return out


def preprocess(
    points: Any,
    num_points: int,
    remove_outliers: bool = False,
    min_points: int = 16,
    seed: int = 0,
    path: str | os.PathLike[str] | None = None,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> Preprocessed:
    """Prepare one cloud for the model (see the module docstring for the steps).

    Args:
        points: (M, 3) coordinates (any float dtype; NumPy or anything `np.asarray` takes).
        num_points: N, the model's point count.
        remove_outliers: drop statistical outliers (`statistical_inliers`) before sampling.
        min_points: refuse clouds with fewer usable points than this.
        seed: seeds the repeats drawn when M < N.
        path: the file the points came from, named in errors.
        nb_neighbors, std_ratio: parameters of the outlier test.

    Raises:
        DataError: wrong shape, or fewer than `min_points` usable points.
    """
    where = f"{path}: " if path is not None else ""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise DataError(f"{where}points must be an (M, 3) array, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise DataError(f"{where}points must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    m = int(arr.shape[0])
    finite = np.isfinite(arr).all(axis=1)
    n_finite = int(finite.sum())
    if n_finite < min_points:
        raise DataError(
            f"{where}only {n_finite} of {m} points have finite coordinates; "
            f"at least {min_points} are needed"
        )
    kept = finite.copy()
    if remove_outliers:
        idx = np.flatnonzero(finite)
        inlier = statistical_inliers(arr[idx], nb_neighbors=nb_neighbors, std_ratio=std_ratio)
        kept[idx[~inlier]] = False
        if int(kept.sum()) < min_points:
            raise DataError(
                f"{where}only {int(kept.sum())} of {m} points remain after outlier "
                f"removal; at least {min_points} are needed"
            )
    source = np.flatnonzero(kept)
    rng = np.random.default_rng(seed)
    local = resample_indices(source.size, num_points, arr[source], rng)
    indices = source[local]
    sampled = arr[indices]
    normalised, centroid, scale = normalize_unit_sphere(sampled)

    nearest = np.full(m, -1, dtype=np.int64)
    finite_idx = np.flatnonzero(finite)
    nearest[finite_idx] = nearest_indices(arr[finite_idx], sampled)
    # A sampled point maps to its own input row even when another point shares its coordinates.
    _, first = np.unique(indices, return_index=True)
    nearest[indices[first]] = first
    return Preprocessed(
        points=normalised.astype(np.float32),
        indices=indices,
        centroid=centroid,
        scale=float(scale),
        finite=finite,
        kept=kept,
        nearest_sample=nearest,
    )
