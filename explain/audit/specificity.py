"""Class specificity of prototypes from the head weights (ProtoPNet's last-layer check).

For prototype j with head column w_{:,j} (C classes):

- class-specific prototype (class c = c(j) >= 0): **specificity_j** = w_{c,j} / sum_c' |w_{c',j}|
  (1 = it only ever votes for its own class; <= 0 = it votes against it), and
  **weight_argmax_ok_j** = (argmax_c' w_{c',j} == c).
- shared prototype (class -1): the class with the largest weight, a = argmax_c w_{c,j}, its share
  w_{a,j} / sum_c |w_{c,j}| as specificity, and weight_argmax_ok undefined (None).

A column of zeros has specificity NaN.
"""

from __future__ import annotations

import numpy as np


def class_specificity(weight: np.ndarray, prototype_class: np.ndarray) -> dict[str, np.ndarray]:
    """Weight specificity of every prototype.

    Args:
        weight: (C, P) head weights.
        prototype_class: (P,) int, -1 for shared prototypes.

    Returns:
        {"assigned_class": (P,) int64 c(j) (argmax for shared ones), "specificity": (P,) float,
        "weight_argmax": (P,) int64, "weight_argmax_ok": (P,) object (True / False / None)}.
    """
    w = np.asarray(weight, dtype=np.float64)
    owners = np.asarray(prototype_class, dtype=np.int64).reshape(-1)
    if w.ndim != 2 or w.shape[1] != owners.shape[0]:
        raise ValueError(f"head weight must be (C, P={owners.shape[0]}), got {w.shape}")
    if (owners >= w.shape[0]).any():
        raise ValueError(f"prototype_class has entries >= C={w.shape[0]}")
    argmax = w.argmax(axis=0)
    assigned = np.where(owners >= 0, owners, argmax)
    total = np.abs(w).sum(axis=0)
    own = w[assigned, np.arange(w.shape[1])]
    with np.errstate(invalid="ignore", divide="ignore"):
        spec = np.where(total > 0, own / np.where(total > 0, total, 1.0), np.nan)
    ok = np.array(
        [bool(argmax[j] == owners[j]) if owners[j] >= 0 else None for j in range(len(owners))],
        dtype=object,
    )
    return {
        "assigned_class": assigned.astype(np.int64),
        "specificity": spec,
        "weight_argmax": argmax.astype(np.int64),
        "weight_argmax_ok": ok,
    }
