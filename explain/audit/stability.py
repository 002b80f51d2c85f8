"""Consistency and stability of prototypes (EvalProtoPNet's metrics, adapted to points).

With support R_j(x) and regions G_a(x) (see `xpoint.explain.audit.support`), k = |R_j(x)|:

- **indicator** o_j(x) = 1 if |R_j(x) ∩ G_{c(j)}(x)| / k >= 1/2, else 0.
- **eligible shapes** E_j: the audit shapes with |G_{c(j)}(x)| >= ceil(k / 2), i.e. those in
  which the prototype's class is present with enough points for o_j(x) = 1 to be possible.
- **consistency_j** = mean of o_j(x) over x in E_j (NaN if E_j is empty); the prototype is
  **consistent** iff consistency_j >= 0.8.
- **stability** under a perturbation x -> x~ (each seeded per shape by (seed, shape index, kind)):
  - jitter: Gaussian noise sigma = 0.01 per coordinate, clipped to +-0.05 (PointNet's
    `jitter_point_cloud`; the shapes are unit-sphere normalised);
  - rotation: 10 degrees about the up axis (y), the sign drawn at random;
  - resample: a random subset of 75 % of the points in a random order (so a model's farthest
    point sampling starts elsewhere). Every point of x~ is one of x's points, so the map through
    nearest points is exact: both supports are taken among the subset's points, with
    k~ = max(1, round(support_fraction * |subset|)) (the original activations restricted to the
    subset versus the activations of the model run on the subset alone).
  - **stability_<kind>_j** = mean over x in E_j of Jaccard(R_j(x), R_j(x~)) on index-matched
    points (1 = the support does not move);
  - **indicator_stability_<kind>_j** = fraction of x in E_j with o_j(x) = o_j(x~).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from xpoint.data.transforms import rotate, rotation_about_up

CONSISTENT_THRESHOLD = 0.8
"""A prototype is consistent when its consistency is at least this."""

INDICATOR_THRESHOLD = 0.5
"""o_j(x) = 1 when at least this share of R_j(x) lies in G_c(j)(x)."""

Perturbation = Callable[[np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]]


def consistency_indicator(fractions: np.ndarray | Tensor, threshold: float = INDICATOR_THRESHOLD):
    """o_j(x): whether the share of the support in the own class reaches `threshold`."""
    return fractions >= threshold


def eligible(region_size: np.ndarray | Tensor, k: int):
    """Whether a shape counts for consistency: |G_c(j)(x)| >= ceil(k / 2)."""
    return region_size >= math.ceil(k / 2)


def consistency_scores(
    indicators: np.ndarray, eligible_mask: np.ndarray, threshold: float = CONSISTENT_THRESHOLD
) -> tuple[np.ndarray, np.ndarray]:
    """Consistency of every prototype.

    Args:
        indicators: (S, P) bool o_j(x).
        eligible_mask: (S, P) bool, x in E_j.
        threshold: the consistency a consistent prototype reaches.

    Returns:
        consistency (P,) float (NaN without eligible shapes) and consistent (P,) bool.
    """
    ind = np.asarray(indicators, dtype=np.float64)
    elig = np.asarray(eligible_mask, dtype=bool)
    count = elig.sum(axis=0)
    hits = (ind * elig).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.where(count > 0, hits / np.maximum(count, 1), np.nan)
    return score, np.nan_to_num(score, nan=-1.0) >= threshold


def jaccard(a: Tensor, b: Tensor) -> Tensor:
    """|A ∩ B| / |A ∪ B| along the last axis of two boolean masks (1 when both are empty).

    Args:
        a, b: (..., N) bool.

    Returns:
        (...) float32.
    """
    inter = (a & b).sum(dim=-1).to(torch.float32)
    union = (a | b).sum(dim=-1).to(torch.float32)
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


def jitter(
    points: np.ndarray, rng: np.random.Generator, sigma: float = 0.01, clip: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian jitter, clipped: (points (N, 3) + clip(sigma * n, -clip, clip), arange(N))."""
    noise = np.clip(sigma * rng.standard_normal(points.shape), -clip, clip)
    return (points + noise).astype(points.dtype), np.arange(points.shape[0])


def rotation(
    points: np.ndarray, rng: np.random.Generator, degrees: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate (N, 3) by +-`degrees` about the up axis y; returns (rotated, arange(N))."""
    sign = 1.0 if rng.random() < 0.5 else -1.0
    matrix = rotation_about_up(sign * math.radians(degrees))
    return rotate(points, matrix).astype(points.dtype), np.arange(points.shape[0])


def resample(
    points: np.ndarray, rng: np.random.Generator, keep: float = 0.75
) -> tuple[np.ndarray, np.ndarray]:
    """A random subset of round(keep * N) points in random order; returns (subset, indices)."""
    n = points.shape[0]
    m = max(1, int(round(keep * n)))
    index = rng.permutation(n)[:m]
    return points[index], index


PERTURBATIONS: dict[str, Perturbation] = {
    "jitter": jitter,
    "resample": resample,
    "rotation": rotation,
}
"""The stability perturbations by name: (points (N, 3), rng) -> (points~ (n, 3), index (n,))."""


class StabilityAccumulator:
    """Sums of Jaccard indices and unchanged indicators per prototype, over eligible shapes.

    Args:
        num_prototypes: P.
    """

    def __init__(self, num_prototypes: int) -> None:
        self.num_prototypes = int(num_prototypes)
        self._jaccard: dict[str, np.ndarray] = {}
        self._same: dict[str, np.ndarray] = {}
        self._count: dict[str, np.ndarray] = {}

    def add(
        self,
        kind: str,
        jaccard_values: np.ndarray,
        unchanged: np.ndarray,
        eligible_mask: np.ndarray,
    ) -> None:
        """Add a batch: jaccard_values, unchanged, eligible_mask all (B, P)."""
        p = self.num_prototypes
        elig = np.asarray(eligible_mask, dtype=bool)
        for store, values in ((self._jaccard, jaccard_values), (self._same, unchanged)):
            store.setdefault(kind, np.zeros(p))
            store[kind] += np.where(elig, np.asarray(values, dtype=np.float64), 0.0).sum(axis=0)
        self._count.setdefault(kind, np.zeros(p))
        self._count[kind] += elig.sum(axis=0)

    def result(self) -> dict[str, dict[str, np.ndarray]]:
        """kind -> {"jaccard": (P,), "indicator": (P,), "shapes": (P,)}; NaN without shapes."""
        out = {}
        for kind, count in self._count.items():
            with np.errstate(invalid="ignore", divide="ignore"):
                out[kind] = {
                    "jaccard": np.where(
                        count > 0, self._jaccard[kind] / np.maximum(count, 1), np.nan
                    ),
                    "indicator": np.where(
                        count > 0, self._same[kind] / np.maximum(count, 1), np.nan
                    ),
                    "shapes": count.astype(np.int64),
                }
        return out
