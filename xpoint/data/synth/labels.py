"""Soft affordance scores: 1 on a region's core, falling off smoothly across its border.

3D-AffordanceNet's annotators clicked keypoints on the functional part and the scores were
propagated to adjacent points. We imitate that: for each affordance, the distance of every point
to the nearest core point is measured along the surface (Dijkstra on a k-nearest-neighbour graph
of the sampled points — geodesic-ish), and mapped through a cosine ramp

    score(d) = 0.5 (1 + cos(pi d / w))  for d < w,   0 beyond,

so core points score exactly 1, the border is C1-smooth, and points farther than the ramp width
`w` score exactly 0.

Scores must not leak through thin material (a mug's `contain` inside must not reach its outside
except over the rim), yet point spacing is often larger than a wall is thick. So a graph edge is
kept only where the surface plausibly continues:

- never between points whose normals point apart (cosine < `min_cos`: the two faces of a wall);
- within one part, between points on faces with the same surface tag (one sheet: the outer wall,
  a box face) or on faces that share a mesh vertex (neighbouring sheets: outer wall -> rim);
- between different parts (a handle on a body, keys on a base), only where the normals agree
  (cosine >= `cross_min_cos`), which cuts the right-angle shortcuts through a cabinet's corner.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from xpoint.affordances import AFFORDANCES


def cosine_ramp(d: np.ndarray, width: float) -> np.ndarray:
    """Map distances `d` (any shape, >= 0, inf allowed) to scores: 1 at 0, 0 from `width` on."""
    if not width > 0:
        raise ValueError(f"ramp width must be positive, got {width}")
    x = np.clip(np.asarray(d, dtype=np.float64) / width, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * x))


def surface_graph(
    points: np.ndarray,
    normals: np.ndarray,
    k: int = 10,
    min_cos: float = -0.5,
    part: np.ndarray | None = None,
    tag: np.ndarray | None = None,
    face_vertices: np.ndarray | None = None,
    cross_min_cos: float = 0.1,
):
    """k-nearest-neighbour graph of (N, 3) points, edge weight = Euclidean length.

    Cut edges (the rules in the module docstring) get infinite weight. `part` (N,), `tag` (N,)
    and `face_vertices` (N, 3) (global vertex ids of each point's face) enable the per-part
    rules; without them only the normal rule applies. Returns a scipy CSR (N, N) with exactly k
    entries per row; use it as an undirected graph.
    """
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    n = len(points)
    k = min(k, n - 1)
    if k < 1:
        return csr_matrix((n, n))
    dist, idx = cKDTree(points).query(points, k=k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]
    cos = np.einsum("ij,ikj->ik", normals, normals[idx])
    keep = cos >= min_cos
    if part is not None:
        if tag is None or face_vertices is None:
            raise ValueError("part needs tag and face_vertices too")
        same_part = part[:, None] == part[idx]
        same_tag = tag[:, None] == tag[idx]
        fa, fb = face_vertices[:, None, :, None], face_vertices[idx][:, :, None, :]
        touching = (fa == fb).any(axis=(2, 3))
        keep &= np.where(same_part, same_tag | touching, cos >= cross_min_cos)
    # zero-length edges (duplicate points) must stay edges: keep them tiny, not 0
    weight = np.where(keep, np.maximum(dist, 1e-12), np.inf)
    return csr_matrix((weight.ravel(), idx.ravel(), np.arange(0, n * k + 1, k)), shape=(n, n))


def propagate(
    points: np.ndarray,
    normals: np.ndarray,
    cores: Mapping[str, np.ndarray],
    width: float | Mapping[str, float],
    k: int = 10,
    min_cos: float = -0.5,
    part: np.ndarray | None = None,
    tag: np.ndarray | None = None,
    face_vertices: np.ndarray | None = None,
    cross_min_cos: float = 0.1,
) -> np.ndarray:
    """Soft scores (N, 18) float32 from boolean cores: 1 on each core, cosine ramp outside.

    Args:
        points: (N, 3) positions.
        normals: (N, 3) unit normals.
        cores: affordance name -> (N,) bool core mask; affordances not given score 0.
        width: ramp width (same units as `points`), or one per affordance.
        k, min_cos, part, tag, face_vertices, cross_min_cos: the surface graph
            (`surface_graph`).
    """
    from scipy.sparse.csgraph import dijkstra

    n = len(points)
    labels = np.zeros((n, len(AFFORDANCES)), dtype=np.float32)
    graph = None
    for name, mask in cores.items():
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (n,):
            raise ValueError(f"core of {name!r} has shape {mask.shape}, expected ({n},)")
        src = np.flatnonzero(mask)
        if len(src) == 0:
            continue
        w = width[name] if isinstance(width, Mapping) else width
        if graph is None:
            graph = surface_graph(
                points,
                normals,
                k=k,
                min_cos=min_cos,
                part=part,
                tag=tag,
                face_vertices=face_vertices,
                cross_min_cos=cross_min_cos,
            )
        d = dijkstra(graph, directed=False, indices=src, min_only=True, limit=w)
        score = cosine_ramp(d, w)
        score[src] = 1.0
        labels[:, AFFORDANCES.index(name)] = score
    return labels
