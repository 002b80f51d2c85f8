"""DBSCAN with the labels open3d's `PointCloud.cluster_dbscan(eps, min_points)` gives (NumPy).

open3d's algorithm, which these labels reproduce: a point is a core point when at least
`min_points` points (itself included) lie within `eps` (squared distance < eps**2); core points
within `eps` of each other are in one cluster; clusters are numbered 0, 1, ... in the order of
their lowest point index (open3d grows a cluster from each unlabelled core point, in index
order); a point that is not a core point joins the lowest-numbered cluster with a core point
within `eps` of it (the first to reach it), or is noise (-1).

Here: the neighbours on a grid (`xpoint.data.radius_search`), the clusters as connected
components of the core points by min-label propagation with pointer jumping (a label is always
a core index of the same component, never above the point's own, so it settles on the
component's lowest index). No open3d import (0.5 s) for the scene checks every explanation runs.
"""

from __future__ import annotations

import numpy as np

from xpoint.data.radius_search import radius_pairs, row_starts


def _lowest_neighbour(
    values: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, lowest): for each row r with pairs (i sorted), min of values[j] over its pairs."""
    first = row_starts(i)
    return i[first], np.minimum.reduceat(values[j], first) if first.size else values[:0]


def _components(core: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(M,) lowest core index of each core point's component (-1 for the other points)."""
    label = np.where(core, np.arange(len(core)), -1)
    edge = core[i] & core[j] & (i != j)
    ei, ej = i[edge], j[edge]  # sorted by ei (radius_pairs' order)
    while True:
        new = label.copy()
        rows, lowest = _lowest_neighbour(label, ei, ej)
        new[rows] = np.minimum(new[rows], lowest)
        idx = np.flatnonzero(core)
        new[idx] = new[new[idx]]  # pointer jumping: new[k] <= k, same component
        if np.array_equal(new, label):
            return label
        label = new


def dbscan_labels(
    points: np.ndarray,
    eps: float,
    min_points: int,
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(M,) int64 cluster labels (-1 = noise) as open3d's `cluster_dbscan(eps, min_points)`.

    Args:
        points: (M, 3) finite coordinates.
        eps: neighbourhood radius (> 0, finite).
        min_points: core-point count, the point itself included.
        pairs: `radius_pairs(points, eps)` when already computed.
    """
    pts = np.asarray(points, dtype=np.float64)
    m = len(pts)
    if m < max(1, int(min_points)):
        return np.full(m, -1, dtype=np.int64)
    i, j, _ = radius_pairs(pts, eps) if pairs is None else pairs
    core = np.bincount(i, minlength=m) >= int(min_points)
    root = _components(core, i, j)
    roots = np.unique(root[core])  # ascending lowest index = open3d's cluster order
    label = np.full(m, -1, dtype=np.int64)
    label[core] = np.searchsorted(roots, root[core])
    to_core = ~core[i] & core[j]  # a border point's core neighbours
    rows, lowest = _lowest_neighbour(label, i[to_core], j[to_core])
    label[rows] = lowest
    return label


__all__ = ["dbscan_labels"]
