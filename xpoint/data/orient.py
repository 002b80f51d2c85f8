"""Which way is up: rotations that bring a shape to the benchmark's y-up convention.

3D-AffordanceNet (and every xpoint model trained on it or on the synthetic benchmark) expects
**+y up**; training augments only with rotations *about* the up axis, so a model has seen every
yaw but never a shape lying on its side. Files as found are often z-up (CAD, YCB, ROS) or in a
camera frame (-y up). `rotation_to_y_up(up)` gives the proper rotation R (det +1) with
R @ up_vector = +y, applied to points as `points @ R.T`:

    up="z":  (x, y, z) -> (x, z, -y)        up="-y": (x, y, z) -> (x, -y, -z)
    up="x":  (x, y, z) -> (-y, x, z)        up="-x": (x, y, z) -> (y, -x, z)

`up="auto"` is decided by the explain layer (it needs the model): every candidate in
`CANDIDATE_UPS` is scored and `choose_up` picks the best and says how sure it is.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

CANDIDATE_UPS: tuple[str, ...] = ("y", "-y", "z", "-z", "x", "-x")
"""The six axis-aligned up directions, the benchmark's (+y) first."""
UP_CHOICES: tuple[str, ...] = CANDIDATE_UPS + ("auto",)
"""Values of `--up`."""
DEFAULT_UP = "y"

_VECTORS = {
    "x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
}
# Rows of R: the new (x, y, z) axes expressed in the file's frame; R @ up = +y, det R = +1.
_ROTATIONS = {
    "y": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-y": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "z": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "-z": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "x": ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    "-x": ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
}


def check_up(up: str) -> str:
    """`up` itself when it is one of `UP_CHOICES`, else ValueError naming the choices."""
    if up not in UP_CHOICES:
        raise ValueError(f"up must be one of {', '.join(UP_CHOICES)}; got {up!r}")
    return up


def up_vector(up: str) -> np.ndarray:
    """(3,) the unit vector of an axis name ("z" -> (0, 0, 1))."""
    if up not in _VECTORS:
        raise ValueError(f"up must be one of {', '.join(CANDIDATE_UPS)}; got {up!r}")
    return np.asarray(_VECTORS[up])


def rotation_to_y_up(up: str) -> np.ndarray:
    """(3, 3) float64 proper rotation R with R @ up_vector(up) = (0, 1, 0)."""
    if up not in _ROTATIONS:
        raise ValueError(f"up must be one of {', '.join(CANDIDATE_UPS)}; got {up!r}")
    return np.asarray(_ROTATIONS[up], dtype=np.float64)


def orient_points(points: np.ndarray, up: str) -> np.ndarray:
    """(M, 3) points rotated so that the axis `up` of the file becomes +y (same dtype)."""
    arr = np.asarray(points)
    if up == "y":
        return arr
    rot = rotation_to_y_up(up)
    return (arr.astype(np.float64) @ rot.T).astype(arr.dtype, copy=False)


UNCERTAIN_MARGIN = 0.02
"""`choose_up` calls the choice uncertain when the best score leads the runner-up by less."""


def choose_up(scores: Mapping[str, float]) -> tuple[str, float, bool]:
    """The best-scoring up direction, its margin over the runner-up, and whether it is uncertain.

    Ties go to the earlier candidate of `CANDIDATE_UPS` (so +y wins a tie).

    Args:
        scores: up name -> score (higher = more model evidence), at least one entry.
    """
    if not scores:
        raise ValueError("choose_up needs at least one score")
    order = sorted(
        scores, key=lambda u: (-scores[u], CANDIDATE_UPS.index(u) if u in CANDIDATE_UPS else 99)
    )
    best = order[0]
    margin = float(scores[best] - scores[order[1]]) if len(order) > 1 else float("inf")
    return best, margin, margin < UNCERTAIN_MARGIN


__all__ = [
    "CANDIDATE_UPS",
    "DEFAULT_UP",
    "UNCERTAIN_MARGIN",
    "UP_CHOICES",
    "check_up",
    "choose_up",
    "orient_points",
    "rotation_to_y_up",
    "up_vector",
]
