"""Purity of prototypes over their top-K shapes (PIP-Net's purity, adapted to points).

For prototype j with top-K shapes T_j (see `xpoint.explain.audit.support`) and support R_j(x):

- **purity_j** (label-aligned) = mean over x in T_j of |R_j(x) ∩ G_{c(j)}(x)| / |R_j(x)|:
  the share of its support that lies on its own class's ground truth. 1 = every support point
  of every top shape is on the prototype's affordance. `audit_model` reports NaN when no point
  of the audit data belongs to c(j) (the data cannot say what the prototype should look at).
- **best_affordance_j** = argmax_a of mean_x |R_j(x) ∩ G_a(x)| / |R_j(x)| over all classes a
  (No Label included for multi-class models), **best_purity_j** its value: what the prototype
  actually looks at, whatever its label says.
- **part_purity_j** = max over part ids p of mean over x in T_j of
  |{i in R_j(x) : part_id_i = p}| / |R_j(x)| — meaningful when part ids name the same part
  across shapes; NaN when no support point has a known part id (part_id = -1 means unknown).
- **energy_j** (CaBRNet's relevance) = mean over x in T_j of
  sum_{i in G_c(j)(x)} act_ij / sum_i act_ij.
- **effective_support_j** = mean over x in T_j of (sum_i act_ij)^2 / sum_i act_ij^2, the number of
  points the activation is effectively spread over (1 = it fires on a single point, like the
  paper's section 5.2 "cut" prototype; N = uniform).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def support_purity(support: np.ndarray, region: np.ndarray) -> float:
    """|R ∩ G| / |R| for one support set: the plain definition the batched code is tested against.

    Args:
        support: (k,) point indices of R_j(x).
        region: (N,) bool, G_a(x).
    """
    support = np.asarray(support, dtype=np.int64).reshape(-1)
    if support.size == 0:
        raise ValueError("support set is empty")
    return float(np.asarray(region, dtype=bool)[support].mean())


def prototype_purity(
    fractions: np.ndarray, cls: int, valid: np.ndarray | None = None
) -> tuple[float, int, float]:
    """Purity, best class and best purity of one prototype.

    Args:
        fractions: (K, C) |R_j(x) ∩ G_a(x)| / |R_j(x)| for each of its top-K shapes x and class a.
        cls: c(j).
        valid: (K,) bool, which rows are real shapes (default: all).

    Returns:
        (purity, best_class, best_purity); (NaN, -1, NaN) without any valid shape.
    """
    fractions = np.asarray(fractions, dtype=np.float64)
    if valid is not None:
        fractions = fractions[np.asarray(valid, dtype=bool)]
    if fractions.shape[0] == 0:
        return float("nan"), -1, float("nan")
    mean = fractions.mean(axis=0)
    best = int(mean.argmax())
    return float(mean[cls]), best, float(mean[best])


def part_purity(support_parts: np.ndarray, valid: np.ndarray | None = None) -> float:
    """max over part ids p of the mean over shapes of the fraction of R_j(x) on part p.

    Args:
        support_parts: (K, k) part id of each support point of each top shape (-1 = unknown).
        valid: (K,) bool, which rows are real shapes (default: all).

    Returns:
        The part purity, NaN when no support point has a known part id.
    """
    parts = np.asarray(support_parts, dtype=np.int64)
    if valid is not None:
        parts = parts[np.asarray(valid, dtype=bool)]
    if parts.size == 0 or not (parts >= 0).any():
        return float("nan")
    k = parts.shape[1]
    ids = np.unique(parts[parts >= 0])
    share = (parts[:, :, None] == ids[None, None, :]).sum(axis=1) / k  # (K, parts)
    return float(share.mean(axis=0).max())


def activation_energy(activations: Tensor, masks: Tensor) -> Tensor:
    """sum_{i in G_a} act_ij / sum_i act_ij for every prototype j and class a.

    Args:
        activations: (..., N, P) non-negative activations.
        masks: (..., N, C) bool regions.

    Returns:
        (..., P, C); NaN where a prototype's activations sum to 0.
    """
    act = activations.to(torch.float64)
    inside = torch.einsum("...np,...nc->...pc", act, masks.to(torch.float64))
    total = act.sum(dim=-2).unsqueeze(-1)
    return torch.where(total > 0, inside / total, torch.full_like(inside, float("nan")))


def effective_support(activations: Tensor) -> Tensor:
    """(sum_i act_ij)^2 / sum_i act_ij^2: how many points prototype j effectively fires on.

    Args:
        activations: (..., N, P) non-negative activations.

    Returns:
        (..., P) in [1, N]; NaN where all activations of a prototype are 0.
    """
    act = activations.to(torch.float64)
    num = act.sum(dim=-2) ** 2
    den = (act * act).sum(dim=-2)
    return torch.where(den > 0, num / den, torch.full_like(num, float("nan")))


def purity_table(
    fractions: np.ndarray,
    classes: np.ndarray,
    valid: np.ndarray,
    support_parts: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Purity columns of every prototype from its top-K payload.

    Args:
        fractions: (P, K, C) support fractions of each prototype's top-K shapes.
        classes: (P,) assigned classes c(j).
        valid: (P, K) bool.
        support_parts: (P, K, k) part ids of the support points, or None.

    Returns:
        {"purity", "best_class", "best_purity", "part_purity"}: (P,) arrays.
    """
    p = fractions.shape[0]
    purity = np.full(p, np.nan)
    best_class = np.full(p, -1, dtype=np.int64)
    best_purity = np.full(p, np.nan)
    parts = np.full(p, np.nan)
    for j in range(p):
        purity[j], best_class[j], best_purity[j] = prototype_purity(
            fractions[j], int(classes[j]), valid[j]
        )
        if support_parts is not None:
            parts[j] = part_purity(support_parts[j], valid[j])
    return {
        "purity": purity,
        "best_class": best_class,
        "best_purity": best_purity,
        "part_purity": parts,
    }
