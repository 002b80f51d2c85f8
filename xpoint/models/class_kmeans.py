"""Distinct anchors for a push: class-wise spherical k-means on a bank of training features.

    bank = FeatureBank.for_prototypes(prototype_class, shapes=len(dataset))
    bank.add(shape_index, features, candidates)              # per batch, in dataset order
    choice = distinct_anchors(bank.of_class(c), anchors_of_c)  # per class

The nearest-point push moves each anchor onto the training point closest to it. Anchors that are
near each other before the push (a class's anchors start close when the add-on layer's outputs
are nearly parallel) land on the same point, or on points within cosine 0.95: duplicates, whose
extra prototypes are dead. Here a class's anchors are instead moved to the centres of a k-means
clustering of the class's training features (k = the class's prototypes, started from the
current anchors, so prototype j keeps "its" region), and each anchor is then set on the training
point nearest to its centre whose cosine to the class's already chosen anchors is at most
`DISTINCT_COSINE` (when the class has such points). So the anchors are still real training
points (the model stays projected), they split the class's features between them (none is left
without points of its own) and no two are duplicates unless the class's features leave no room.

The bank keeps at most `cap` points per class, spread over the shapes (the first
`ceil(cap / shapes)` candidates of each shape in a seeded random order), so memory is
O(classes * cap * D) whatever the size of the projection set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

DISTINCT_COSINE = 0.95
"""Chosen anchors of one class keep cosine <= this to each other (the duplicate threshold of
`xpoint.health`) whenever the class's bank has such points."""
BANK_CAP = 8192
KMEANS_ITERATIONS = 25


@dataclass
class ClassBank:
    """The bank points of one class: unit features (M, D), shape and point index (M,) each."""

    features: Tensor
    shape: Tensor
    point: Tensor


@dataclass
class FeatureBank:
    """Per class, a bounded sample of its candidate points' unit features with their sources."""

    classes: list[int]
    per_shape: int
    seed: int = 0
    _parts: dict[int, list[tuple[Tensor, Tensor, Tensor]]] = field(default_factory=dict)

    @classmethod
    def for_prototypes(
        cls, prototype_class: Tensor, shapes: int, cap: int = BANK_CAP, seed: int = 0
    ) -> FeatureBank:
        classes = sorted({int(c) for c in prototype_class.tolist()})
        return cls(classes, max(1, math.ceil(cap / max(1, shapes))), seed)

    def add(self, shape_index: Tensor, features: Tensor, candidates: Tensor) -> None:
        """Add one batch.

        Args:
            shape_index: (B,) dataset index of each shape.
            features: (B, N, D) point features (normalised here).
            candidates: (B, N, K) bool, point n of shape b is a candidate of class `classes[k]`.
        """
        unit = torch.nn.functional.normalize(features.float(), dim=-1)
        for b in range(unit.shape[0]):
            s = int(shape_index[b])
            order = torch.randperm(
                unit.shape[1], generator=torch.Generator().manual_seed(self.seed * 1_000_003 + s)
            ).to(unit.device)
            for k, c in enumerate(self.classes):
                take = order[candidates[b, order, k]][: self.per_shape]
                if take.numel():
                    entry = (unit[b, take], torch.full_like(take, s), take)
                    self._parts.setdefault(c, []).append(entry)

    def of_class(self, c: int) -> ClassBank | None:
        """The bank of class `c`, or None when it has no points."""
        parts = self._parts.get(c)
        if not parts:
            return None
        return ClassBank(*(torch.cat([p[i] for p in parts]) for i in range(3)))


def spherical_kmeans(x: Tensor, init: Tensor, iterations: int = KMEANS_ITERATIONS) -> Tensor:
    """Lloyd's algorithm on the unit sphere (assignment by cosine, centre = normalised mean).

    A centre left without points is moved onto the point farthest (lowest max cosine) from all
    centres. Deterministic.

    Args:
        x: (M, D) unit vectors.
        init: (K, D) unit start centres.

    Returns:
        (K, D) unit centres.
    """
    centres = init.clone()
    for _ in range(iterations):
        assign = (x @ centres.T).argmax(1)
        new = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=centres.shape[0])
        for k in torch.nonzero(counts == 0).flatten().tolist():
            new[k] = x[(x @ torch.nn.functional.normalize(new, dim=-1).T).amax(1).argmin()]
        new = torch.nn.functional.normalize(new, dim=-1)
        if torch.equal(new, centres):
            break
        centres = new
    return centres


def _start(x: Tensor, anchors: Tensor) -> Tensor:
    """The k-means start: the anchors, except that one within `DISTINCT_COSINE` of an earlier
    one is replaced by the bank point farthest from the kept starts."""
    starts: list[Tensor] = []
    for a in anchors:
        if starts and float((torch.stack(starts) @ a).max()) > DISTINCT_COSINE:
            a = x[(x @ torch.stack(starts).T).amax(1).argmin()]
        starts.append(a)
    return torch.stack(starts)


def distinct_anchors(bank: ClassBank, anchors: Tensor) -> Tensor:
    """Bank rows for one class's anchors: k-means centres started from `anchors`, each set on
    its nearest bank point that keeps cosine <= `DISTINCT_COSINE` to the rows already chosen
    (the most distinct point when none does).

    Args:
        bank: the class's `ClassBank` (M points).
        anchors: (K, D) the class's unit anchors, in prototype order.

    Returns:
        (K,) int64 distinct rows of the bank, in prototype order (K <= M), else the best rows
        with repeats.
    """
    x = bank.features
    centres = spherical_kmeans(x, _start(x, anchors.to(x)))
    chosen: list[int] = []
    for centre in centres:
        score = x @ centre
        if chosen:
            closest = (x @ x[chosen].T).amax(1)
            allowed = closest <= DISTINCT_COSINE
            if not bool(allowed.any()):
                allowed = closest < 1.0 - 1e-6
            if bool(allowed.any()):
                score = score.masked_fill(~allowed, -math.inf)
            else:
                score = -closest
        chosen.append(int(score.argmax()))
    return torch.tensor(chosen, dtype=torch.long)


__all__ = [
    "BANK_CAP",
    "DISTINCT_COSINE",
    "ClassBank",
    "FeatureBank",
    "distinct_anchors",
    "spherical_kmeans",
]
