"""Alive anchors: after a push, move the prototypes that would be dead onto points they win.

    moved = revive_dead(protos, banks, features, regions, shape)   # {prototype: bank row}

A prototype of class c is dead (`xpoint.health`) when it is the most active of *all* prototypes
on fewer than `DEAD_SHARE` of the points of class c. The pure push
(`xpoint.models.pure_anchors`) scores every candidate on its own, so two of a class's purest
points can sit where a sibling, or another class's prototype, is always more active: a pure
prototype that never explains anything (the shipped model of xpoint 0.3.0 had 8 such on val,
two with purity 0.98 and 0.96).

Here every prototype's *win share* (the share of its class's points of the push's purity
sample on which it is the most active of all prototypes, with the model's own densities) is
computed after the push. The prototype with the smallest share below `DEAD_SHARE` is moved onto
a candidate of its class's bank, distinct (cosine <= `DISTINCT_COSINE`) from every anchor held:
the purest candidate (`candidate_scores`, the push's purity) among those that, with all other
anchors fixed, win at least `REVIVE_SHARE` of the class's points and leave no other prototype
newly dead; when none wins that much, the candidate that wins most under the same conditions.
Each dead prototype is tried once; one that no candidate revives keeps its anchor.

Costs: one (S N, P) density table and, per dead prototype, O(M S N D) for the purity of its
class's M candidates (the push's own scoring, `MAX_CANDIDATES` at most).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from xpoint import health
from xpoint.health import DEAD_SHARE
from xpoint.models.class_kmeans import DISTINCT_COSINE, ClassBank
from xpoint.models.pure_anchors import MAX_CANDIDATES, _candidates, candidate_scores

REVIVE_SHARE = 0.05
"""Win share a revived prototype must reach on the sample where a candidate can (5x the dead
line, so that it stays alive on shapes the push never saw)."""
TRIES = 32
"""Candidates checked in full (the new winner of every point) per dead prototype."""


def win_shares(log_density: Tensor, target: Tensor, prototype_class: Tensor) -> Tensor:
    """(P,) float64: for each prototype of class c, the share of the points with target c on
    which it has the highest log density of all P (NaN: no such points, or a shared prototype;
    `xpoint.health.win_shares`, the rule `xpoint.health` calls dead below `DEAD_SHARE`).

    Args:
        log_density: (M, P) of M points.
        target: (M,) int64 class of each point.
        prototype_class: (P,) int64 (-1 = shared).
    """
    classes = max(int(target.max()) + 1 if len(target) else 0, int(prototype_class.max()) + 1)
    wins, points = health.win_counts(log_density.argmax(1), target, prototype_class, classes)
    return health.win_shares(wins, points, prototype_class)


def _dead(shares: Tensor) -> Tensor:
    return torch.nan_to_num(shares, nan=1.0) < DEAD_SHARE


def revive_dead(
    protos: Any,
    banks: dict[int, ClassBank],
    features: Tensor,
    regions: Tensor,
    shape: Tensor,
    max_candidates: int = MAX_CANDIDATES,
) -> dict[int, int]:
    """Move the dead prototypes of classes with a bank onto candidates they win (module
    docstring). The anchors of `protos` are changed in place.

    Args:
        protos: the model's `HyperPGPrototypes` (anchors, sigma and mu as the push leaves them).
        banks: class -> its `ClassBank` (the push's candidates).
        features: (S, N, D) unit features of the purity sample.
        regions: (S, N, C) bool, the classes of each sample point.
        shape: (S,) dataset index of each sample shape.

    Returns:
        {prototype: row of its class's bank} for every prototype moved.
    """
    return _Reviver(protos, banks, features, regions, shape, max_candidates).run()


class _Reviver:
    """The state of one `revive_dead`: the sample's points (S N, D) with their targets, every
    prototype's log density at them (S N, P), the anchors and the win shares."""

    def __init__(
        self,
        protos: Any,
        banks: dict[int, ClassBank],
        features: Tensor,
        regions: Tensor,
        shape: Tensor,
        max_candidates: int,
    ) -> None:
        self.protos, self.banks, self.max_candidates = protos, banks, max_candidates
        self.features, self.regions, self.shape = features, regions, shape
        self.cls = protos.prototype_class.cpu()
        self.flat = features.reshape(-1, features.shape[-1]).float()
        self.target = regions.reshape(-1, regions.shape[-1]).float().argmax(-1).cpu()
        with torch.no_grad():
            self.anchors = protos.anchors.detach().float().cpu()
            cos = (self.flat @ self.anchors.T).clamp(-1.0, 1.0)
            self.table = protos.log_density(cos).float().cpu()
        self.shares = win_shares(self.table, self.target, self.cls)

    def run(self) -> dict[int, int]:
        tried: set[int] = set()
        moved: dict[int, int] = {}
        while True:
            dead = _dead(self.shares)
            waiting = [
                j
                for j in torch.argsort(self.shares.nan_to_num(1.0), stable=True).tolist()
                if bool(dead[j]) and j not in tried and int(self.cls[j]) in self.banks
            ]
            if not waiting:
                return moved
            j = waiting[0]
            tried.add(j)
            found = self._best_candidate(j)
            if found is None:
                continue
            r, column = found
            vector = self.banks[int(self.cls[j])].features[r]
            self.protos.set_anchor(j, vector.to(self.protos.anchor_param.dtype))
            self.anchors[j] = vector.float().cpu()
            self.table[:, j] = column
            self.shares = win_shares(self.table, self.target, self.cls)
            moved[j] = r

    def _density(self, j: int, cos: Tensor) -> Tensor:
        """Prototype j's log density at cosines of any shape."""
        with torch.no_grad():
            return self.protos.log_density(cos.clamp(-1.0, 1.0), index=j).float().cpu()

    def _best_candidate(self, j: int) -> tuple[int, Tensor] | None:
        """(bank row, its (S N,) log-density column) for prototype j, or None."""
        c = int(self.cls[j])
        bank, region = self.banks[c], self.regions[..., c]
        rows = _candidates(bank, self.max_candidates)
        x = bank.features[rows].float().cpu()
        others = torch.cat([self.anchors[:j], self.anchors[j + 1 :]])
        distinct = (x @ others.T).amax(1) <= DISTINCT_COSINE
        if not bool(distinct.any()):
            return None
        rows, x = rows[distinct], x[distinct]
        own = self.target == c
        rest = torch.cat([self.table[:, :j], self.table[:, j + 1 :]], dim=1)
        rest_best = rest[own].amax(1)  # (n_c,) what the candidate must beat on the class
        ld = self._density(j, self.flat[own] @ x.T)  # (n_c, M)
        share = (ld > rest_best.unsqueeze(1)).double().mean(0)  # (M,) with the others fixed
        purity, _ = candidate_scores(x, bank.shape[rows], self.features.float(), region, self.shape)
        strong = share >= REVIVE_SHARE
        key = torch.where(strong, 2.0 + purity.nan_to_num(0.0), share)  # strong: by purity
        was_dead = _dead(self.shares)
        for m in torch.argsort(-key, stable=True)[:TRIES].tolist():
            if float(share[m]) < DEAD_SHARE:
                break
            column = self._density(j, self.flat @ x[m])
            trial = self.table.clone()
            trial[:, j] = column
            now_dead = _dead(win_shares(trial, self.target, self.cls))
            if not bool(now_dead[j]) and not bool((now_dead & ~was_dead).any()):
                return int(rows[m]), column
        return None


__all__ = ["REVIVE_SHARE", "revive_dead", "win_shares"]
