"""Prototype health: dead, duplicate and flat prototypes and a purity estimate, on held-out shapes.

    health = prototype_health(model, holdout_dataset)      # one pass, no gradients

Definitions (multi-class or class-specific prototypes; shared prototypes have no class and
count only for `flat` and anchor duplicates):

- **dead**: prototype j of class c is the most active of *all* prototypes on fewer than
  `DEAD_SHARE` (1 %) of the held-out points whose multi-class target is c. A share, not a count,
  so auditing more shapes does not make more prototypes alive or dead beyond sampling noise
  (with P_a = 3 a fair share is 33 %). A class without points in the set leaves its prototypes
  out (`unknown`).
- **duplicates**: clusters (connected components, size >= 2) of same-class prototypes whose
  anchors have cosine > `DUPLICATE_COSINE` (0.95), or which were pushed onto the same source
  point (`sources`); `redundant` = prototypes beyond one per cluster.
- **flat**: sigma >= `FLAT_SIGMA` (1.0, the refit's cap `xpoint.models.refit.SIGMA_MAX`): the
  density is nearly constant on [-1, 1] and the prototype no longer tells points apart.
- **purity** (label-aligned, an estimate): for each prototype and shape, the share of its
  `ceil(5 % N)` most activated points whose target is the prototype's class; averaged over the
  `PURITY_SHAPES` (10) shapes where its peak activation is highest; `purity` is the mean over
  prototypes with a class.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from xpoint.affordances import NUM_AFFORDANCES

DEAD_SHARE = 0.01
DUPLICATE_COSINE = 0.95
FLAT_SIGMA = 1.0
PURITY_SHAPES = 10
SUPPORT_FRACTION = 0.05


def anchor_duplicate_clusters(
    anchors: Tensor,
    prototype_class: Tensor,
    threshold: float = DUPLICATE_COSINE,
    same_source: list[list[int]] | None = None,
) -> list[list[int]]:
    """Connected components (size >= 2) of same-class anchors with cosine > `threshold`, merged
    with the groups in `same_source`.

    Args:
        anchors: (P, D) unit anchors.
        prototype_class: (P,) int64 (shared prototypes, -1, compare with each other).
    """
    cos = (anchors @ anchors.T).cpu()
    cls = prototype_class.cpu()
    close = (cos > threshold) & (cls.unsqueeze(0) == cls.unsqueeze(1))
    pairs = [(i, j) for i, j in torch.nonzero(torch.triu(close, 1)).tolist()]
    for group in same_source or []:
        pairs.extend((group[0], k) for k in group[1:])
    return connected_components(anchors.shape[0], pairs)


def connected_components(n: int, pairs: list[tuple[int, int]]) -> list[list[int]]:
    """The connected components with at least two members of the graph on 0..n-1 with edges
    `pairs` (union-find), each sorted, ordered by their smallest member."""
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted((g for g in groups.values() if len(g) > 1), key=lambda g: g[0])


def win_counts(
    winner: Tensor, target: Tensor, prototype_class: Tensor, num_classes: int
) -> tuple[Tensor, Tensor]:
    """What the dead-prototype rule counts, for points with their most active prototype.

    Args:
        winner: (...) int64 index of each point's most active prototype.
        target: (...) int64 multi-class target of each point.
        prototype_class: (P,) int64 (-1 = shared).

    Returns:
        wins (P,) float64, the points prototype j wins among those of its class, and points
        (C,) float64, the points of each class.
    """
    cls = prototype_class.to(winner.device)
    own = (cls[winner] == target) & (cls[winner] >= 0)
    wins = torch.bincount(winner[own], minlength=len(cls)).double().cpu()
    points = torch.bincount(target.flatten(), minlength=num_classes).double().cpu()
    return wins, points


def win_shares(wins: Tensor, points: Tensor, prototype_class: Tensor) -> Tensor:
    """(P,) float64 share of its class's points each prototype wins (`win_counts`); NaN for
    shared prototypes and classes without points. Dead: a share below `DEAD_SHARE`."""
    cls = prototype_class.cpu()
    class_points = points[cls.clamp(min=0)]
    known = (cls >= 0) & (class_points > 0)
    return torch.where(known, wins / class_points.clamp(min=1), torch.nan)


class _Accumulator:
    """Streaming counts for `prototype_health`: O(P C) numbers plus (S, P) for purity."""

    def __init__(self, prototype_class: Tensor, num_classes: int) -> None:
        self.cls = prototype_class.cpu()
        p = len(self.cls)
        self.wins = torch.zeros(p, dtype=torch.float64)
        self.class_points = torch.zeros(num_classes, dtype=torch.float64)
        self.purity: list[Tensor] = []
        self.peak: list[Tensor] = []

    def update(self, activations: Tensor, target: Tensor) -> None:
        """activations (B, N, P), target (B, N) int64 multi-class targets."""
        act, target = activations.float().cpu(), target.cpu()
        num_classes = len(self.class_points)
        winner = act.argmax(-1)  # (B, N)
        wins, points = win_counts(winner, target, self.cls, num_classes)
        self.wins += wins
        self.class_points += points
        cls = self.cls.clamp(min=0)
        m = max(1, math.ceil(SUPPORT_FRACTION * act.shape[1]))
        top = act.topk(m, dim=1).indices  # (B, m, P)
        hit = target.unsqueeze(-1).expand(-1, -1, len(self.cls)).gather(1, top) == cls
        self.purity.append(hit.double().mean(1))  # (B, P)
        self.peak.append(act.amax(1).double())

    def result(self) -> dict[str, Any]:
        with_class = self.cls >= 0
        known = with_class & (self.class_points[self.cls.clamp(min=0)] > 0)
        share = win_shares(self.wins, self.class_points, self.cls)
        dead = [j for j in range(len(self.cls)) if bool(known[j]) and share[j] < DEAD_SHARE]
        purity = torch.cat(self.purity) if self.purity else torch.zeros(0, len(self.cls))
        peak = torch.cat(self.peak) if self.peak else torch.zeros(0, len(self.cls))
        k = min(PURITY_SHAPES, purity.shape[0])
        per_proto = torch.full((len(self.cls),), math.nan, dtype=torch.float64)
        if k > 0:
            best = peak.topk(k, dim=0).indices  # (k, P)
            per_proto = purity.gather(0, best).mean(0)
        per_proto = torch.where(with_class, per_proto, torch.nan)
        valid = per_proto[~torch.isnan(per_proto)]
        return {
            "dead": dead,
            "unknown": [j for j in range(len(self.cls)) if bool(with_class[j] & ~known[j])],
            "win_share": [None if math.isnan(v) else round(float(v), 4) for v in share],
            "purity": float(valid.mean()) if len(valid) else None,
            "purity_per_prototype": [
                None if math.isnan(v) else round(float(v), 4) for v in per_proto
            ],
        }


def prototype_health(
    model: Any,
    dataset: Any,
    *,
    batch_size: int = 16,
    device: Any = "cpu",
    sources: list[list[int]] | None = None,
) -> dict[str, Any]:
    """The health of `model`'s prototypes on `dataset` (module docstring for the definitions).

    Args:
        model: an `XPointNet` with prototypes (put in eval mode for the call, mode restored).
        dataset: held-out shapes (sample dicts with `points` (N, 3), `labels` (N, 18)).
        sources: groups of prototypes pushed onto the same source point (counted as duplicates).

    Returns:
        JSON-able: `dead`, `unknown`, `duplicates` (clusters), `redundant`, `flat` (prototype
        indices), `purity`, `counts` (`dead`, `duplicate_clusters`, `redundant`, `flat`,
        `prototypes`), `win_share` and `purity_per_prototype` (per prototype), `definition`.
    """
    from torch.utils.data import DataLoader

    from xpoint.data.transforms import multiclass_targets

    protos = model.prototypes
    acc = _Accumulator(protos.prototype_class, NUM_AFFORDANCES + 1)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
            for batch in loader:
                out = model(batch["points"].to(device))
                acc.update(out.activations, multiclass_targets(batch["labels"]))
    finally:
        model.train(was_training)
    result = acc.result()
    with torch.no_grad():
        clusters = anchor_duplicate_clusters(
            protos.anchors.detach(), protos.prototype_class, same_source=sources
        )
        sigma = protos.sigma.detach().cpu()
    flat = [j for j in range(len(sigma)) if float(sigma[j]) >= FLAT_SIGMA - 1e-6]
    redundant = sum(len(g) - 1 for g in clusters)
    return {
        "dead": result["dead"],
        "unknown": result["unknown"],
        "duplicates": clusters,
        "redundant": redundant,
        "flat": flat,
        "purity": result["purity"],
        "counts": {
            "prototypes": int(protos.num_prototypes),
            "dead": len(result["dead"]),
            "duplicate_clusters": len(clusters),
            "redundant": redundant,
            "flat": len(flat),
        },
        "win_share": result["win_share"],
        "purity_per_prototype": result["purity_per_prototype"],
        "definition": (
            f"dead: most active of all prototypes on < {DEAD_SHARE:.0%} of its class's "
            f"held-out points; duplicates: same-class anchors cos > {DUPLICATE_COSINE} or same "
            f"source; flat: sigma >= {FLAT_SIGMA}; purity: share of the top "
            f"{SUPPORT_FRACTION:.0%} points of its class, over its {PURITY_SHAPES} best shapes"
        ),
    }


def health_line(health: dict[str, Any]) -> str:
    """`dead 3/57 dup 1 flat 0 purity 0.61` for the progress line."""
    c = health["counts"]
    purity = health.get("purity")
    return (
        f"dead {c['dead']}/{c['prototypes']} dup {c['duplicate_clusters']} flat {c['flat']} "
        f"purity {'-' if purity is None else f'{purity:.2f}'}"
    )


__all__ = [
    "DEAD_SHARE",
    "DUPLICATE_COSINE",
    "FLAT_SIGMA",
    "anchor_duplicate_clusters",
    "health_line",
    "prototype_health",
    "win_counts",
    "win_shares",
]
