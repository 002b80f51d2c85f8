"""Distinct anchors for a push: class-wise spherical k-means on a bank of training features.

    bank = FeatureBank.for_prototypes(prototype_class, shapes=len(dataset))
    bank.add(shape_index, features, candidates)              # per batch, in dataset order
    moved, rows = distinct_anchors(bank.of_class(c), pushed_anchors_of_c)  # per class

The nearest-point push moves each anchor onto the training point closest to it. Anchors that are
near each other before the push (a class's anchors start close when the add-on layer's outputs
are nearly parallel) land on the same point, or on points within cosine 0.95: duplicates, whose
extra prototypes are redundant and dead. Here, after the nearest-point push, a prototype whose
new anchor is within cosine `DISTINCT_COSINE` of an earlier kept one of its class is moved
instead: a k-means clustering of the class's training features runs with the kept anchors as
fixed centres and one free centre per moved prototype (started on the points farthest from the
others), and each moved anchor is set on the training point of its cluster where the model
is surest of the class (the highest probability of the class before the push) among those whose
cosine to the class's other anchors is at most `DISTINCT_COSINE`.
Prototypes that were not duplicates keep their nearest point, so the push changes them exactly
as before; the anchors stay real training points (the model stays projected), and the moved
ones cover parts of the class's features the kept ones leave.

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
    """The bank points of one class: unit features (M, D), shape and point index (M,) each,
    and the model's probability of the class at each point (M,) (None when not recorded)."""

    features: Tensor
    shape: Tensor
    point: Tensor
    confidence: Tensor | None = None


@dataclass
class FeatureBank:
    """Per class, a bounded sample of its candidate points' unit features with their sources."""

    classes: list[int]
    per_shape: int
    seed: int = 0
    _parts: dict[int, list[tuple[Tensor, ...]]] = field(default_factory=dict)

    @classmethod
    def for_prototypes(
        cls, prototype_class: Tensor, shapes: int, cap: int = BANK_CAP, seed: int = 0
    ) -> FeatureBank:
        classes = sorted({int(c) for c in prototype_class.tolist()})
        return cls(classes, max(1, math.ceil(cap / max(1, shapes))), seed)

    def add(
        self,
        shape_index: Tensor,
        features: Tensor,
        candidates: Tensor,
        confidence: Tensor | None = None,
    ) -> None:
        """Add one batch.

        Args:
            shape_index: (B,) dataset index of each shape.
            features: (B, N, D) point features (normalised here).
            candidates: (B, N, K) bool, point n of shape b is a candidate of class `classes[k]`.
            confidence: (B, N, K) the model's probability of class `classes[k]` at each point.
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
                    entry: tuple[Tensor, ...] = (unit[b, take], torch.full_like(take, s), take)
                    if confidence is not None:
                        entry = (*entry, confidence[b, take, k].float())
                    self._parts.setdefault(c, []).append(entry)

    def all_gather_merge(self) -> None:
        """Under torchrun: every rank's entries (each from its shard of the shapes) on every
        rank, in shape order, as one pass over all the shapes adds them (a no-op in one
        process; `xpoint.distributed`)."""
        from xpoint.distributed import all_gather_objects, context

        ctx = context()
        if not ctx.enabled or ctx.world_size == 1:
            return
        entries = [e for parts in self._parts.values() for e in parts]
        device = entries[0][0].device if entries else torch.device("cpu")
        mine = {c: [tuple(t.cpu() for t in e) for e in parts] for c, parts in self._parts.items()}
        merged: dict[int, list[tuple[Tensor, ...]]] = {}
        for part in all_gather_objects(mine):
            for c, rows in part.items():
                merged.setdefault(c, []).extend(rows)
        self._parts = {
            c: [tuple(t.to(device) for t in e) for e in sorted(rows, key=lambda e: int(e[1][0]))]
            for c, rows in merged.items()
        }

    def of_class(self, c: int) -> ClassBank | None:
        """The bank of class `c`, or None when it has no points."""
        parts = self._parts.get(c)
        if not parts:
            return None
        return ClassBank(*(torch.cat([p[i] for p in parts]) for i in range(len(parts[0]))))


def spherical_kmeans(
    x: Tensor, init: Tensor, iterations: int = KMEANS_ITERATIONS, fixed: Tensor | None = None
) -> Tensor:
    """Lloyd's algorithm on the unit sphere (assignment by cosine, centre = normalised mean).

    A free centre left without points is moved onto the point farthest (lowest max cosine) from
    all centres. Deterministic.

    Args:
        x: (M, D) unit vectors.
        init: (K, D) unit start centres.
        fixed: (K,) bool, centres that stay where they start (they still take points).

    Returns:
        (K, D) unit centres.
    """
    centres = init.clone()
    free = torch.ones(len(init), dtype=torch.bool) if fixed is None else ~fixed.cpu()
    if not bool(free.any()):
        return centres
    for _ in range(iterations):
        assign = (x @ centres.T).argmax(1)
        new = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=centres.shape[0])
        new = torch.where(free.unsqueeze(1).to(x.device), new, centres)
        for k in torch.nonzero((counts == 0) & free.to(counts.device)).flatten().tolist():
            new[k] = x[(x @ torch.nn.functional.normalize(new, dim=-1).T).amax(1).argmin()]
        new = torch.nn.functional.normalize(new, dim=-1)
        if torch.equal(new, centres):
            break
        centres = new
    return centres


def duplicates_of_earlier(vectors: Tensor) -> Tensor:
    """(K,) bool: vector k is within `DISTINCT_COSINE` of a kept earlier one (greedy in order;
    a vector that is not a duplicate is kept).

    Args:
        vectors: (K, D) unit vectors.
    """
    dup = torch.zeros(len(vectors), dtype=torch.bool)
    kept: list[int] = []
    for k in range(len(vectors)):
        if kept and float((vectors[kept] @ vectors[k]).max()) > DISTINCT_COSINE:
            dup[k] = True
        else:
            kept.append(k)
    return dup


def _farthest_starts(x: Tensor, anchors: Tensor, replace: Tensor) -> Tensor:
    """The anchors, with those marked in `replace` moved one by one onto the bank point
    farthest from the others so far (lowest max cosine)."""
    starts = anchors.clone()
    for k in torch.nonzero(replace).flatten().tolist():
        others = torch.cat([starts[:k], starts[k + 1 :]]) if len(starts) > 1 else starts[:0]
        if len(others):
            starts[k] = x[(x @ others.T).amax(1).argmin()]
    return starts


def distinct_anchors(bank: ClassBank, anchors: Tensor) -> tuple[Tensor, Tensor]:
    """Where one class's duplicate prototypes go (module docstring).

    Prototypes whose `anchors` (their nearest-point choices) are not within `DISTINCT_COSINE`
    of an earlier kept one keep them. The others start on the bank points farthest from the
    rest, k-means runs with the kept anchors fixed, and each of them is set on a bank point of
    its cluster that keeps cosine <= `DISTINCT_COSINE` to every anchor chosen so far: the one
    where the model is surest of the class (`bank.confidence`), else the one nearest the centre
    (the most distinct point of the bank when no point keeps that cosine).

    Args:
        bank: the class's `ClassBank` (M points).
        anchors: (K, D) the class's unit anchors after a nearest-point push, in prototype order.

    Returns:
        moved (K,) bool (the prototypes re-placed) and rows (K,) int64 of the bank for them
        (-1 for the kept ones).
    """
    x = bank.features
    anchors = anchors.to(x)
    moved = duplicates_of_earlier(anchors)
    rows = torch.full((len(anchors),), -1, dtype=torch.long)
    if not bool(moved.any()):
        return moved, rows
    centres = spherical_kmeans(x, _farthest_starts(x, anchors, moved), fixed=~moved)
    assign = (x @ centres.T).argmax(1)
    chosen = [anchors[k] for k in range(len(anchors)) if not bool(moved[k])]
    for k in torch.nonzero(moved).flatten().tolist():
        closest = (x @ torch.stack(chosen).T).amax(1)
        allowed = closest <= DISTINCT_COSINE
        if not bool(allowed.any()):
            allowed = closest < 1.0 - 1e-6
        if not bool(allowed.any()):
            rows[k] = int((-closest).argmax())
        else:
            own = allowed & (assign == k)
            if bool(own.any()) and bank.confidence is not None:
                # within its cluster: where the model is surest of the class (ties: nearest)
                score = bank.confidence + 1e-6 * (x @ centres[k])
                rows[k] = int(score.masked_fill(~own, -math.inf).argmax())
            else:
                rows[k] = int((x @ centres[k]).masked_fill(~allowed, -math.inf).argmax())
        chosen.append(x[rows[k]])
    return moved, rows


__all__ = [
    "BANK_CAP",
    "DISTINCT_COSINE",
    "ClassBank",
    "FeatureBank",
    "distinct_anchors",
    "duplicates_of_earlier",
    "spherical_kmeans",
]
