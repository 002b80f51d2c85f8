"""Unit-sphere normalisation, the paper's seeded augmentations, and the No Label rule.

Every function takes NumPy arrays or torch tensors and returns the same kind. Randomness always
comes from an explicit `numpy.random.Generator`, so a sample's augmentation is a pure function of
the generator's seed (`ShapeDataset` seeds it with `(seed, epoch, index)`).

Rotations follow 3D-AffordanceNet: the up axis is **y** (`rotate_point_cloud_y`,
`euler2mat(0, theta, 0)`), and a matrix `R` acts on an (N, 3) cloud `X` as `(R @ X.T).T`,
i.e. `X @ R.T`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from xpoint.affordances import NO_LABEL_INDEX, NUM_AFFORDANCES

ArrayT = Any
"""A NumPy array or a torch tensor; functions return the same kind they are given (checked at
run time, so the alias is Any: a TypeVar would not let the two branches type-check)."""

PER_POINT_KEYS: tuple[str, ...] = ("points", "labels", "part_id")
"""Keys of a sample dict whose first axis is the point axis; they move together."""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _like(values: np.ndarray, ref: ArrayT) -> ArrayT:
    """Return `values` as the same kind (NumPy / torch), dtype and device as `ref`."""
    if _is_torch(ref):
        import torch

        return torch.as_tensor(values, dtype=ref.dtype, device=ref.device)
    return values.astype(ref.dtype, copy=False)


def normalize_unit_sphere(points: ArrayT) -> tuple[ArrayT, ArrayT, ArrayT]:
    """Centre a cloud on its centroid and scale it into the unit sphere (`pc_normalize`).

    Args:
        points: (N, 3) or (..., N, 3), NumPy or torch.

    Returns:
        `(normalised, centroid, scale)`: normalised (..., N, 3) with the largest point norm 1,
        centroid (..., 3), scale (...) (the largest norm after centring). A cloud whose points
        all coincide gets scale 1 instead of 0, so the result stays finite.
        `original = normalised * scale + centroid`.
    """
    if points.shape[-1] != 3 or points.ndim < 2:
        raise ValueError(f"points must be (..., N, 3), got {tuple(points.shape)}")
    if _is_torch(points):
        import torch

        centroid = points.mean(dim=-2)
        centred = points - centroid.unsqueeze(-2)
        scale = torch.linalg.vector_norm(centred, dim=-1).amax(dim=-1)
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        return centred / scale[..., None, None], centroid, scale
    points = np.asarray(points)
    if points.dtype.kind != "f":
        points = points.astype(np.float64)
    # Work on the (..., 3, N) transpose: reductions over a contiguous N axis are ~3x faster
    # than over the interleaved (N, 3) layout, which matters at one cloud per __getitem__.
    t = np.ascontiguousarray(np.swapaxes(points, -1, -2))
    centroid = t.mean(axis=-1)
    t -= centroid[..., None]
    scale = np.sqrt((t * t).sum(axis=-2).max(axis=-1))
    scale = np.where(scale > 0, scale, np.ones_like(scale))
    t /= scale[..., None, None]
    return np.ascontiguousarray(np.swapaxes(t, -1, -2)), centroid, scale


def random_jitter(points: ArrayT, rng: np.random.Generator, amount: float = 0.05) -> ArrayT:
    """RandomJitter: add noise drawn uniformly from [-amount, amount] to every coordinate.

    Args:
        points: (N, 3).
        rng: the generator to draw from.
        amount: half-width of the noise (the paper's ±0.05).

    Returns:
        (N, 3), same kind and dtype as `points`.
    """
    if amount < 0:
        raise ValueError(f"jitter amount must be >= 0, got {amount}")
    noise = rng.uniform(-amount, amount, size=tuple(points.shape))
    return points + _like(noise, points)


def random_shuffle(sample: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """RandomShuffle: permute the point order; `labels` and `part_id` move with their points.

    Args:
        sample: a sample dict with `points` (N, 3) and optionally `labels` (N, A), `part_id` (N,).
        rng: the generator to draw the permutation from.

    Returns:
        A new dict; the input is not modified.
    """
    n = int(sample["points"].shape[0])
    perm = rng.permutation(n)
    out = dict(sample)
    for key in PER_POINT_KEYS:
        if key in out and out[key] is not None:
            value = out[key]
            if _is_torch(value):
                import torch

                out[key] = value[torch.as_tensor(perm, device=value.device)]
            else:
                out[key] = value[perm]
    return out


def rotation_about_up(theta: float) -> np.ndarray:
    """The rotation by `theta` radians about the up axis y (`euler2mat(0, theta, 0)`).

    Returns:
        (3, 3) float64 `[[c, 0, s], [0, 1, 0], [-s, 0, c]]`.
    """
    c, s = float(np.cos(theta)), float(np.sin(theta))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a quaternion `q = (w, x, y, z)` (normalised here).

    Returns:
        (3, 3) float64.
    """
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_rotation(rng: np.random.Generator, mode: Literal["up", "so3"] = "up") -> np.ndarray:
    """RandomRotation: about the up axis (theta ~ U[0, 2 pi)) or uniform over SO(3).

    SO(3) rotations come from a uniformly random unit quaternion (a normalised 4D Gaussian),
    as in the benchmark's `random_rotation_matrix` + `quat2mat`.

    Returns:
        (3, 3) float64, orthonormal with determinant +1.
    """
    if mode == "up":
        return rotation_about_up(rng.uniform(0.0, 2.0 * np.pi))
    if mode == "so3":
        q = rng.standard_normal(4)
        while np.linalg.norm(q) < 1e-8:  # probability zero; keeps the maths defined
            q = rng.standard_normal(4)
        return quaternion_to_matrix(q)
    raise ValueError(f"rotation mode must be 'up' or 'so3', got {mode!r}")


def rotate(points: ArrayT, matrix: np.ndarray) -> ArrayT:
    """Apply a rotation to a cloud as the benchmark does: `(R @ X.T).T`.

    Args:
        points: (N, 3).
        matrix: (3, 3).

    Returns:
        (N, 3), same kind and dtype as `points`.
    """
    matrix = np.asarray(matrix)
    if matrix.shape != (3, 3):
        raise ValueError(f"rotation matrix must be (3, 3), got {matrix.shape}")
    return points @ _like(matrix.T.copy(), points)


class Augmentation:
    """The paper's training augmentations as one seeded callable `(sample, rng) -> sample`.

    Order: rotation (about y or over SO(3)), then jitter, then shuffle, then re-normalisation to
    the unit sphere (jitter and rotation move points off the unit sphere; the benchmark normalises
    last). Works on sample dicts of NumPy arrays or torch tensors; the input is not modified.

    Args:
        config: an `xpoint.config.AugmentConfig` (default: its defaults — jitter 0.05,
            shuffle, rotation about up).
        normalize: re-normalise to the unit sphere at the end.
    """

    def __init__(self, config: Any = None, normalize: bool = True) -> None:
        if config is None:
            from xpoint.config import AugmentConfig

            config = AugmentConfig()
        if config.rotation not in ("none", "up", "so3"):
            raise ValueError(f"augment.rotation must be none, up or so3, got {config.rotation!r}")
        if config.jitter < 0:
            raise ValueError(f"augment.jitter must be >= 0, got {config.jitter}")
        self.config = config
        self.normalize = normalize

    def __call__(self, sample: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """Augment one sample: `points` (N, 3) and its per-point `labels` / `part_id`."""
        out = dict(sample)
        cfg = self.config
        if cfg.rotation != "none":
            out["points"] = rotate(out["points"], random_rotation(rng, cfg.rotation))
        if cfg.jitter > 0:
            out["points"] = random_jitter(out["points"], rng, cfg.jitter)
        if cfg.shuffle:
            out = random_shuffle(out, rng)
        if self.normalize:
            out["points"] = normalize_unit_sphere(out["points"])[0]
        return out

    def __repr__(self) -> str:
        return f"Augmentation({self.config!r}, normalize={self.normalize})"


def multiclass_targets(labels: ArrayT) -> ArrayT:
    """The paper's multi-class target with No Label, made precise.

    A point takes the affordance with the highest score when that score is >= 0.5; ties go to
    the lowest affordance index (canonical order); a point whose scores are all below 0.5 takes
    No Label (class 18, `NO_LABEL_INDEX`).

    Args:
        labels: (..., 18) soft scores, NumPy or torch.

    Returns:
        (...) int64 class indices in [0, 18].
    """
    if labels.shape[-1] != NUM_AFFORDANCES:
        raise ValueError(f"labels must be (..., {NUM_AFFORDANCES}), got {tuple(labels.shape)}")
    if _is_torch(labels):
        import torch

        best, arg = labels.max(dim=-1)  # first maximal index on ties
        no_label = torch.full_like(arg, NO_LABEL_INDEX)
        return torch.where(best >= 0.5, arg, no_label).to(torch.int64)
    labels = np.asarray(labels)
    arg = labels.argmax(axis=-1)  # first maximal index on ties
    best = np.take_along_axis(labels, arg[..., None], axis=-1)[..., 0]
    return np.where(best >= 0.5, arg, NO_LABEL_INDEX).astype(np.int64)
