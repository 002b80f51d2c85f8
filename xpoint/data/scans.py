"""Scans and scenes: cut the object out of a real capture, and say when the input is no object.

A model trained on whole, clean objects sees a table-top scan as one object that includes the
table. Three optional steps (each returns a keep-mask over the points, so every original point
still gets a result, the dropped ones by their nearest kept point):

- `remove_plane`: RANSAC fit of the dominant plane (table, floor) and removal of its inliers;
- `largest_cluster`: DBSCAN, keep the cluster with the most points;
- `scene_warnings`: checks that never change the points: three or more large DBSCAN clusters, or
  two and a dominant plane (a scene),
  a dominant plane (a table or floor in view), or a thin, flat extent (a partial, single-view
  scan); each gives a sentence.

Distances are relative to the cloud's size: `eps` and the plane tolerance are fractions of the
bounding-box diagonal, so they work in metres and millimetres alike.

RANSAC and DBSCAN give open3d's results (`segment_plane` after `random.seed(seed)` on one
thread, `cluster_dbscan`) without importing open3d (0.5 s of every explanation's start-up):
`xpoint.data.ransac` and `xpoint.data.dbscan` reproduce them in NumPy, tested against open3d.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xpoint.errors import DataError

PLANE_TOLERANCE = 0.01
"""RANSAC inlier distance, as a fraction of the bounding-box diagonal."""
CLUSTER_EPS = 0.03
"""DBSCAN neighbourhood radius, as a fraction of the bounding-box diagonal."""
CLUSTER_MIN_POINTS = 10
"""DBSCAN core-point count."""
MAX_CANDIDATE_PAIRS = 8_000_000
"""Above this many candidate pairs (a dense cloud; the pairs within eps are kept, 24 bytes
each, and sorted) DBSCAN runs in open3d (imported then: 0.5 s) rather than on the NumPy grid;
the same labels either way."""
MAX_CHECK_POINTS = 20000
"""The checks run on at most this many points (an even subsample)."""
SCENE_CLUSTER_SHARE = 0.1
"""A second cluster holding at least this share of the points makes the input look like a scene."""
PLANE_SHARE = 0.3
"""A plane holding at least this share of the points is "a dominant plane"."""
PARTIAL_FLATNESS = 0.02
"""Smallest / largest principal extent (variance ratio) below which a cloud looks partial."""


@dataclass
class ScanCleanup:
    """What `clean_scan` did: keep-mask over the input points and the counts."""

    keep: np.ndarray
    removed: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _diagonal(points: np.ndarray) -> float:
    span = points.max(axis=0) - points.min(axis=0)
    return float(np.linalg.norm(span)) or 1.0


def plane_inliers(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """(M,) bool: inliers of the dominant plane (RANSAC, 3 points, 1000 iterations; open3d's
    `segment_plane` after `open3d.utility.random.seed(seed)`, one thread)."""
    from xpoint.data.ransac import plane_inliers_ransac

    if len(points) < 3:
        return np.zeros(len(points), dtype=bool)
    tol = PLANE_TOLERANCE * _diagonal(points)
    return plane_inliers_ransac(points, tol, 1000, seed)


def cluster_labels(points: np.ndarray) -> np.ndarray:
    """(M,) int DBSCAN labels (-1 = noise); eps is `CLUSTER_EPS` of the bounding-box diagonal,
    or 3x the median nearest-neighbour spacing when the cloud is sparser than that (the labels
    of open3d's `cluster_dbscan`)."""
    from xpoint.data.dbscan import dbscan_labels
    from xpoint.data.radius_search import candidate_count, nearest_other_distances, radius_pairs

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < CLUSTER_MIN_POINTS:
        return np.full(len(pts), -1, dtype=np.int64)
    base = CLUSTER_EPS * _diagonal(pts)
    small = len(pts) ** 2 <= MAX_CANDIDATE_PAIRS  # a point meets each other point at most once
    if not small and candidate_count(pts, base) > MAX_CANDIDATE_PAIRS:
        return _open3d_cluster_labels(pts, base)
    pairs = radius_pairs(pts, base)
    spacing = float(np.median(nearest_other_distances(pts, pairs)))
    eps = max(base, 3.0 * spacing)
    if eps != base:
        if not small and candidate_count(pts, eps) > MAX_CANDIDATE_PAIRS:
            return _open3d_cluster_labels(pts, base)
        pairs = radius_pairs(pts, eps)
    return dbscan_labels(pts, eps, CLUSTER_MIN_POINTS, pairs)


def _open3d_cluster_labels(pts: np.ndarray, base: float) -> np.ndarray:
    """`cluster_labels` for dense clouds: SciPy's spacing, open3d's DBSCAN."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
    eps = max(base, 3.0 * spacing)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(cloud.cluster_dbscan(eps, CLUSTER_MIN_POINTS), dtype=np.int64)


def _subsample(m: int) -> np.ndarray:
    if m <= MAX_CHECK_POINTS:
        return np.arange(m)
    return np.linspace(0, m - 1, MAX_CHECK_POINTS).astype(np.int64)


def _spread_to_all(points: np.ndarray, sub: np.ndarray, sub_mask: np.ndarray) -> np.ndarray:
    """A mask computed on points[sub] spread to all points by their nearest subsampled point."""
    if len(sub) == len(points):
        return sub_mask
    from scipy.spatial import cKDTree

    _, nn = cKDTree(points[sub]).query(points, k=1)
    return sub_mask[nn]


def clean_scan(
    points: np.ndarray,
    *,
    remove_plane: bool = False,
    largest_cluster: bool = False,
    seed: int = 0,
    path: str | None = None,
) -> ScanCleanup:
    """Optionally remove the dominant plane, then keep the largest cluster; then the checks.

    Args:
        points: (M, 3) finite coordinates.

    Raises:
        DataError: when a step would leave fewer than 16 points.
    """
    where = f"{path}: " if path else ""
    pts = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    removed: dict[str, int] = {}
    if remove_plane:
        sub = _subsample(len(pts))
        on_plane = _spread_to_all(pts, sub, plane_inliers(pts[sub], seed))
        keep &= ~on_plane
        removed["plane"] = int(on_plane.sum())
    if largest_cluster:
        idx = np.flatnonzero(keep)
        sub = idx[_subsample(len(idx))]
        labels = cluster_labels(pts[sub])
        if (labels >= 0).any():
            best = np.bincount(labels[labels >= 0]).argmax()
            in_best = _spread_to_all(pts[idx], _positions(idx, sub), labels == best)
            drop = idx[~in_best]
            keep[drop] = False
            removed["clusters"] = int(drop.size)
    if keep.sum() < 16:
        raise DataError(f"{where}only {int(keep.sum())} points remain after the scan clean-up")
    return ScanCleanup(keep=keep, removed=removed, warnings=scene_warnings(pts[keep], seed))


def _positions(idx: np.ndarray, sub: np.ndarray) -> np.ndarray:
    """Positions of `sub` (a subset of the sorted `idx`) inside `idx`."""
    return np.searchsorted(idx, sub)


def scene_warnings(points: np.ndarray, seed: int = 0) -> list[str]:
    """Sentences for inputs that look like a scene or a partial view (see the module docstring)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 50:
        return []
    sub = pts[_subsample(len(pts))]
    out = []
    labels = cluster_labels(sub)
    sizes: np.ndarray | list[int] = (
        np.sort(np.bincount(labels[labels >= 0]))[::-1] if (labels >= 0).any() else []
    )
    big = [s for s in sizes if s >= SCENE_CLUSTER_SHARE * len(sub)]
    plane = float(plane_inliers(sub, seed).mean())
    if len(big) >= 3 or (len(big) >= 2 and plane >= PLANE_SHARE):
        out.append(
            f"the input looks like a scene: {len(big)} separate clusters each hold at least "
            f"{SCENE_CLUSTER_SHARE:.0%} of the points (try --largest-cluster)"
        )
    if plane >= PLANE_SHARE:
        out.append(
            f"a single plane holds {plane:.0%} of the points (a table or floor, or a flat "
            f"side of a partial scan; try --remove-plane)"
        )
    centred = sub - sub.mean(axis=0)
    var = np.sort(np.linalg.eigvalsh(centred.T @ centred / len(sub)))
    if var[-1] > 0 and var[0] / var[-1] < PARTIAL_FLATNESS and plane < PLANE_SHARE:
        out.append(
            "the points are nearly flat in one direction: a partial, single-view scan or a "
            "flat object; predictions on unseen sides are guesses"
        )
    return out


__all__ = [
    "ScanCleanup",
    "clean_scan",
    "cluster_labels",
    "plane_inliers",
    "scene_warnings",
]
