"""Duplicate and dead prototypes.

- **Source duplicates**: prototypes that `xpoint project` moved onto the same training point, i.e.
  the same (shape_id, point_index) in `ckpt["projection"]["prototypes"]` (only when the
  checkpoint is projected).
- **Anchor duplicates**: pairs (i, j) with cos(alpha_i, alpha_j) > 0.95 and |mu_i - mu_j| < 0.05
  and |log sigma_i - log sigma_j| < 0.1 (HyperPG: two close anchors with different (mu, sigma)
  model different rings, so all three must agree). Thresholds are options; pairs of different
  classes count too unless `within_class` is set.
- **Clusters**: connected components of the graph of all duplicate pairs. A prototype's
  `duplicate_of` is the lowest index of its component (-1 for the lowest itself and for
  prototypes without duplicates); **redundant** prototypes = sum over components of (size - 1),
  the number that could be removed.
- **Wins**: at every point of the audit data, the prototype with the largest activation (argmax
  over P, ties to the lower index) wins. **Own-class wins** of prototype j: the points it wins that
  lie in its class's region G_c(j); its **win share** = own-class wins / the number of audited
  points in G_c(j). A prototype is **dead** when its win share is below `DEAD_SHARE` (1 %, the
  definition of `xpoint.health`): a share, not a count, so auditing more shapes does not make
  prototypes alive or dead beyond sampling noise (with P_a = 3 a fair share is 33 %). A prototype
  whose class has no point in the data is not called dead (its share is NaN). Before schema
  version 2 of `audit.json`, dead meant "wins no point at all", which more shapes always lower.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from xpoint.health import DEAD_SHARE

DUPLICATE_COSINE = 0.95
DUPLICATE_MU = 0.05
DUPLICATE_LOG_SIGMA = 0.1


def anchor_duplicate_pairs(
    anchors: np.ndarray,
    mu: np.ndarray,
    sigma: np.ndarray,
    *,
    cosine: float = DUPLICATE_COSINE,
    mu_tol: float = DUPLICATE_MU,
    log_sigma_tol: float = DUPLICATE_LOG_SIGMA,
    prototype_class: np.ndarray | None = None,
    within_class: bool = False,
) -> list[tuple[int, int]]:
    """Pairs i < j of prototypes whose (anchor, mu, sigma) all nearly agree.

    Args:
        anchors: (P, D) anchors (normalised here).
        mu: (P,) and sigma: (P,) the prototypes' HyperPG parameters.
        cosine, mu_tol, log_sigma_tol: the thresholds (strict inequalities).
        prototype_class: (P,) classes, needed with `within_class`.
        within_class: only pair prototypes of the same class.

    Returns:
        Sorted list of (i, j) pairs.
    """
    a = np.asarray(anchors, dtype=np.float64)
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    a = a / np.where(norms > 0, norms, 1.0)
    m = np.asarray(mu, dtype=np.float64).reshape(-1)
    ls = np.log(np.asarray(sigma, dtype=np.float64).reshape(-1))
    p = a.shape[0]
    if m.shape[0] != p or ls.shape[0] != p:
        raise ValueError(f"anchors ({p}), mu ({m.shape[0]}) and sigma ({ls.shape[0]}) disagree")
    close = (
        ((a @ a.T) > cosine)
        & (np.abs(m[:, None] - m[None, :]) < mu_tol)
        & (np.abs(ls[:, None] - ls[None, :]) < log_sigma_tol)
    )
    if within_class:
        if prototype_class is None:
            raise ValueError("within_class needs prototype_class")
        owners = np.asarray(prototype_class).reshape(-1)
        close &= owners[:, None] == owners[None, :]
    i, j = np.nonzero(np.triu(close, k=1))
    return [(int(x), int(y)) for x, y in zip(i, j)]


def source_duplicate_pairs(projection: Mapping[str, Any] | None) -> list[tuple[int, int]]:
    """Pairs i < j of prototypes projected onto the same (shape_id, point_index).

    Args:
        projection: `ckpt["projection"]` or None; its "prototypes" list holds one record per
            prototype with "prototype", "shape_id" and "point_index".
    """
    if not projection:
        return []
    by_source: dict[tuple[str, int], list[int]] = {}
    for record in projection.get("prototypes", []) or []:
        if record.get("shape_id") is None or record.get("point_index") is None:
            continue
        key = (str(record["shape_id"]), int(record["point_index"]))
        by_source.setdefault(key, []).append(int(record["prototype"]))
    pairs: set[tuple[int, int]] = set()
    for members in by_source.values():
        members = sorted(set(members))
        pairs.update(
            (members[x], members[y])
            for x in range(len(members))
            for y in range(x + 1, len(members))
        )
    return sorted(pairs)


def duplicate_clusters(
    num_prototypes: int, pairs: Sequence[tuple[int, int]]
) -> tuple[np.ndarray, list[list[int]]]:
    """Connected components of the duplicate graph.

    Returns:
        duplicate_of (P,) int64 (the lowest index of the component, -1 for that one and for
        singletons) and the components with at least two members, each sorted.
    """
    from xpoint.health import connected_components

    for i, j in pairs:
        if not (0 <= i < num_prototypes and 0 <= j < num_prototypes):
            raise ValueError(f"duplicate pair ({i}, {j}) out of range for P={num_prototypes}")
    clusters = connected_components(num_prototypes, list(pairs))
    duplicate_of = np.full(num_prototypes, -1, dtype=np.int64)
    for cluster in clusters:  # every member but the lowest points at the lowest
        duplicate_of[cluster[1:]] = cluster[0]
    return duplicate_of, clusters


def own_class_wins(activations: Tensor, masks: Tensor, classes: Tensor) -> tuple[Tensor, Tensor]:
    """Own-class wins of every prototype and the size of every class region.

    Args:
        activations: (B, N, P).
        masks: (B, N, C) bool, G_a(x) for every class a.
        classes: (P,) int64, c(j).

    Returns:
        (P,) int64 own-class wins and (C,) int64 region points, on the CPU.
    """
    p = activations.shape[-1]
    winners = activations.argmax(dim=-1)  # (B, N)
    cls = classes.to(winners.device)[winners]  # (B, N): the class of each point's winner
    own = torch.gather(masks, -1, cls.unsqueeze(-1)).squeeze(-1)
    wins = torch.bincount(winners[own], minlength=p).cpu()
    return wins, masks.sum(dim=(0, 1)).to(torch.int64).cpu()


def dead_prototypes(own_wins: np.ndarray, region_points: np.ndarray, classes: np.ndarray):
    """(win share (P,) float64, NaN where the class has no point; dead (P,) bool)."""
    points = np.asarray(region_points, dtype=np.float64)[np.asarray(classes)]
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(points > 0, np.asarray(own_wins, dtype=np.float64) / points, np.nan)
    return share, np.nan_to_num(share, nan=1.0) < DEAD_SHARE


def win_counts(activations: Tensor) -> Tensor:
    """How many points each prototype wins (argmax over P of the activation, ties to lower j).

    Args:
        activations: (..., N, P).

    Returns:
        (P,) int64 counts; a prototype with count 0 is dead on these points.
    """
    p = activations.shape[-1]
    winners = activations.reshape(-1, p).argmax(dim=-1)
    return torch.bincount(winners, minlength=p).cpu()
