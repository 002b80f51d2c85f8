"""Re-orientations of a shape and its six candidate views, for the up-axis classifier (NumPy).

A shape's *file frame* has some axis direction up (one of `CANDIDATE_UPS`); its *candidate views*
are the file turned by `rotation_to_y_up(u)` for each candidate u, so exactly one view (the
true up's) stands upright, up to the file's own tilt. The classifier scores each view's
uprightness; softmax over the six gives the probabilities.

Training perturbs a y-up shape exactly as the evaluation does (`bench/bench_realworld.py`,
`bench/bench_orientation.py`): a random yaw about +y, a tilt of up to 10 degrees about a random
horizontal axis, then a random one of the six up directions; plus (training only) a random
anisotropic scale, sometimes a single-view partial scan (hidden point removal from a random
viewpoint), resampling and point jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xpoint.data.orient import CANDIDATE_UPS, rotation_to_y_up

_ROTS = np.stack([rotation_to_y_up(u) for u in CANDIDATE_UPS])  # (6, 3, 3)


def tilt_yaw(rng: np.random.Generator, max_tilt_deg: float = 10.0) -> np.ndarray:
    """(3, 3) a random yaw about +y, then a tilt of up to `max_tilt_deg` degrees about a random
    horizontal axis (the perturbation of `bench/bench_realworld.py`)."""
    t = rng.uniform(0, 2 * np.pi)
    yaw = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    phi = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(phi), 0.0, np.sin(phi)])
    a = np.deg2rad(rng.uniform(0, max_tilt_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    tilt = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    return tilt @ yaw


def to_file_frame(points_y_up: np.ndarray, up: str) -> np.ndarray:
    """(N, 3) y-up points expressed in a frame whose `up` axis is up (inverse of
    `orient_points(points, up)`)."""
    return np.asarray(points_y_up, dtype=np.float64) @ rotation_to_y_up(up)


def normalise(points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 points centred on their centroid and scaled into the unit sphere."""
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    scale = float(np.linalg.norm(p, axis=1).max())
    return p / scale if scale > 0 else p


def candidate_views(points: np.ndarray) -> np.ndarray:
    """(6, N, 3) float32: the (normalised) file-frame points turned so that each candidate of
    `CANDIDATE_UPS` in turn becomes +y."""
    p = normalise(points)
    return np.einsum("vij,nj->vni", _ROTS, p).astype(np.float32)


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points drawn without replacement when there are enough, with it otherwise."""
    m = len(points)
    idx = rng.choice(m, n, replace=m < n)
    return np.asarray(points)[idx]


def hidden_point_removal(points: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """(M,) bool, the points visible from `viewpoint` (Katz et al. 2007, spherical flipping and
    a convex hull): a single-view scan of the shape."""
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64) - viewpoint
    norms = np.linalg.norm(p, axis=1, keepdims=True).clip(1e-12)
    radius = float(norms.max()) * 100.0
    flipped = p + 2 * (radius - norms) * p / norms
    visible = np.zeros(len(p), dtype=bool)
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        visible[:] = True
        return visible
    vertices = hull.vertices[hull.vertices < len(p)]
    visible[vertices] = True
    return visible


@dataclass(frozen=True)
class Augmentation:
    """Training-only perturbations on top of the evaluation's (yaw, tilt, up direction).

    Attributes:
        max_tilt_deg: the tilt's upper bound (the evaluation's: 10).
        scale: per-axis scale factors are drawn log-uniformly from [1/scale, scale].
        partial: probability of a single-view partial scan (hidden point removal).
        jitter: standard deviation of Gaussian point noise, in unit-sphere units.
    """

    max_tilt_deg: float = 10.0
    scale: float = 1.3
    partial: float = 0.2
    jitter: float = 0.01


def _partial_view(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The points of a y-up shape seen from a random viewpoint above or beside it (at least a
    tenth of them, else all)."""
    p = normalise(points)
    azimuth = rng.uniform(0, 2 * np.pi)
    elevation = np.deg2rad(rng.uniform(-15.0, 75.0))
    direction = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.sin(elevation),
            np.cos(elevation) * np.sin(azimuth),
        ]
    )
    visible = hidden_point_removal(p, 3.0 * direction)
    return points[visible] if visible.sum() >= len(points) // 10 else points


def training_sample(
    points_y_up: np.ndarray, rng: np.random.Generator, n_points: int, aug: Augmentation
) -> tuple[np.ndarray, int]:
    """One training example from a y-up shape: its six candidate views and the true up's index.

    Args:
        points_y_up: (M, 3) a shape with +y up.
        rng: the generator every random choice comes from.
        n_points: points per view.
        aug: the perturbations.

    Returns:
        views (6, n_points, 3) float32 and the index into `CANDIDATE_UPS` of the upright view.
    """
    p = np.asarray(points_y_up, dtype=np.float64)
    p = p * np.exp(rng.uniform(-np.log(aug.scale), np.log(aug.scale), 3))
    if rng.random() < aug.partial:
        p = _partial_view(p, rng)
    p = normalise(subsample(p, n_points, rng)) @ tilt_yaw(rng, aug.max_tilt_deg).T
    p = p + rng.normal(0.0, aug.jitter, p.shape)
    label = int(rng.integers(len(CANDIDATE_UPS)))
    return candidate_views(to_file_frame(p, CANDIDATE_UPS[label])), label


def evaluation_sample(
    points_y_up: np.ndarray, rng: np.random.Generator, up: str, max_tilt_deg: float = 10.0
) -> np.ndarray:
    """(M, 3) a y-up shape as the evaluation presents it: random yaw and tilt, then `up` up."""
    return to_file_frame(np.asarray(points_y_up) @ tilt_yaw(rng, max_tilt_deg).T, up)


__all__ = [
    "Augmentation",
    "candidate_views",
    "evaluation_sample",
    "hidden_point_removal",
    "normalise",
    "subsample",
    "tilt_yaw",
    "to_file_frame",
    "training_sample",
]
