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

import math
from typing import Any

import torch
from torch import Tensor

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
    which it has the highest log density of all P (NaN: no such points, or a shared prototype).

    Args:
        log_density: (M, P) of M points.
        target: (M,) int64 class of each point.
        prototype_class: (P,) int64 (-1 = shared).
    """
    winner = log_density.argmax(1)
    cls = prototype_class.to(target.device)
    out = torch.full((log_density.shape[1],), math.nan, dtype=torch.float64)
    for j in range(log_density.shape[1]):
        c = int(cls[j])
        if c < 0:
            continue
        own = target == c
        n = int(own.sum())
        if n:
            out[j] = float((winner[own] == j).sum()) / n
    return out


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
    cls = protos.prototype_class.cpu()
    flat = features.reshape(-1, features.shape[-1]).float()
    target = regions.reshape(-1, regions.shape[-1]).float().argmax(-1).cpu()
    with torch.no_grad():
        anchors = protos.anchors.detach().float().cpu()
        table = protos.log_density((flat @ anchors.T).clamp(-1.0, 1.0)).float().cpu()
    shares = win_shares(table, target, cls)
    tried: set[int] = set()
    moved: dict[int, int] = {}
    while True:
        dead = [
            j
            for j in torch.argsort(shares.nan_to_num(1.0), stable=True).tolist()
            if bool(_dead(shares)[j]) and j not in tried and int(cls[j]) in banks
        ]
        if not dead:
            return moved
        j = dead[0]
        tried.add(j)
        c = int(cls[j])
        found = _best_candidate(
            protos,
            j,
            banks[c],
            flat,
            target,
            regions[..., c],
            shape,
            table,
            anchors,
            cls,
            shares,
            max_candidates,
        )
        if found is None:
            continue
        r, column = found
        vector = banks[c].features[r]
        protos.set_anchor(j, vector.to(protos.anchor_param.dtype))
        anchors[j] = vector.float().cpu()
        table[:, j] = column
        shares = win_shares(table, target, cls)
        moved[j] = r


def _best_candidate(
    protos: Any,
    j: int,
    bank: ClassBank,
    flat: Tensor,
    target: Tensor,
    region: Tensor,
    shape: Tensor,
    table: Tensor,
    anchors: Tensor,
    cls: Tensor,
    shares: Tensor,
    max_candidates: int,
) -> tuple[int, Tensor] | None:
    """(bank row, its (S N,) log-density column) for prototype j, or None."""
    c = int(cls[j])
    rows = _candidates(bank, max_candidates)
    x = bank.features[rows].float().cpu()
    others = torch.cat([anchors[:j], anchors[j + 1 :]])
    distinct = (x @ others.T).amax(1) <= DISTINCT_COSINE
    if not bool(distinct.any()):
        return None
    rows, x = rows[distinct], x[distinct]
    own = target == c
    rest = torch.cat([table[:, :j], table[:, j + 1 :]], dim=1)
    rest_best = rest[own].amax(1)  # (n_c,) what the candidate must beat on the class's points
    with torch.no_grad():
        ld = protos.log_density((flat[own] @ x.T).clamp(-1.0, 1.0), index=j).float().cpu()
    share = (ld > rest_best.unsqueeze(1)).double().mean(0)  # (M,) with the others fixed
    purity, _ = candidate_scores(x, bank.shape[rows], flat.view(*region.shape, -1), region, shape)
    strong = share >= REVIVE_SHARE
    key = torch.where(strong, 2.0 + purity.nan_to_num(0.0), share)  # strong ones by purity first
    order = torch.argsort(-key, stable=True)[:TRIES].tolist()
    was_dead = _dead(shares)
    for m in order:
        if float(share[m]) < DEAD_SHARE:
            break
        with torch.no_grad():
            column = protos.log_density((flat @ x[m]).clamp(-1.0, 1.0), index=j).float().cpu()
        trial = table.clone()
        trial[:, j] = column
        now_dead = _dead(win_shares(trial, target, cls))
        if not bool(now_dead[j]) and not bool((now_dead & ~was_dead).any()):
            return int(rows[m]), column
    return None


__all__ = ["REVIVE_SHARE", "revive_dead", "win_shares"]
