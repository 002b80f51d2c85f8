"""Familiarity: where no prototype is active, i.e. where the model has no case for a point.

Prototypes are densities over cosine similarity, so their normalised similarity
q_j = exp(log p_j - log p_j,max) in (0, 1] says how typical a point is of prototype j. A point is
*familiar* when its best q_j (over all prototypes) reaches a threshold:

- by default the projection set's `FAMILIARITY_QUANTILE` (1 %) quantile of that best q, recorded
  by `xpoint project` from a histogram of log q (bins of 0.01 over [-60, 0], so bounded memory):
  at most 1 % of the training points would count as unfamiliar;
- for a model that was never projected, `DEFAULT_FAMILIARITY_THRESHOLD` (0.05: no prototype is
  within 5 % of its peak density);
- or a threshold the user gives.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from xpoint.errors import UsageError

DEFAULT_FAMILIARITY_THRESHOLD = 0.05
FAMILIARITY_QUANTILE = 0.01
"""The projection-set quantile of the best normalised similarity used as the threshold."""
_LOGQ_LOW = -60.0
_LOGQ_BINS = 6000


def empty_histogram(device: Any = "cpu") -> Tensor:
    """A zeroed histogram of log q: (6000,) float64 bins of width 0.01 over [-60, 0]."""
    return torch.zeros(_LOGQ_BINS, dtype=torch.float64, device=device)


def add_to_histogram(hist: Tensor, protos: Any, log_density: Tensor) -> None:
    """Add every point's best log normalised similarity max_j (log p_j - log p_j,max) to `hist`
    (the log of `HyperPGPrototypes.normalised_similarity`, without its float32 underflow).

    Args:
        hist: (6000,) from `empty_histogram`, updated in place.
        protos: the `HyperPGPrototypes` that produced `log_density`.
        log_density: (B, N, P).
    """
    with torch.no_grad():
        peak = protos.log_density(protos.mu.clamp(-1.0, 1.0))  # (P,) log p at the mode
    logq = (log_density.double() - peak.to(log_density.device).double()).amax(-1).clamp(max=0.0)
    width = -_LOGQ_LOW / _LOGQ_BINS
    bins = ((logq - _LOGQ_LOW) / width).floor().long().clamp(0, _LOGQ_BINS - 1)
    hist += torch.bincount(bins.flatten(), minlength=_LOGQ_BINS).to(hist.dtype)


def histogram_record(hist: Tensor) -> dict[str, Any]:
    """Quantiles of the best normalised similarity over the projection set, from `hist`.

    Each quantile is reported as the lower edge of the histogram bin it falls in (bins of 0.01 in
    log similarity), so at most that fraction of the set's points lies below it.
    """
    total = float(hist.sum())
    cdf = torch.cumsum(hist, 0) / max(total, 1.0)
    width = -_LOGQ_LOW / _LOGQ_BINS
    quantiles = {}
    for q in (0.001, 0.01, 0.05, 0.1, 0.25, 0.5):
        b = min(int(torch.searchsorted(cdf, torch.tensor(q, dtype=cdf.dtype))), _LOGQ_BINS - 1)
        quantiles[str(q)] = 0.0 if b == 0 else math.exp(_LOGQ_LOW + b * width)
    return {
        "points": int(total),
        "quantiles": quantiles,
        "quantile": FAMILIARITY_QUANTILE,
        "threshold": quantiles[str(FAMILIARITY_QUANTILE)],
        "rule": "a point is familiar when its best normalised similarity is at least the "
        f"projection set's {FAMILIARITY_QUANTILE:g} quantile",
    }


def familiarity_threshold(
    ckpt: Mapping[str, Any], familiarity: float | None = None
) -> tuple[float, str]:
    """The threshold an explanation uses and where it came from (module docstring).

    Returns:
        (threshold, source): source is "argument", "projection set quantile 0.01" or "default".
    """
    if familiarity is not None:
        if not 0.0 <= familiarity <= 1.0:
            raise UsageError(f"familiarity threshold must be in [0, 1], got {familiarity}")
        return float(familiarity), "argument"
    recorded = (ckpt.get("projection") or {}).get("familiarity") or {}
    if recorded.get("threshold") is not None:
        return float(recorded["threshold"]), (
            f"projection set quantile {recorded.get('quantile', 0.01):g}"
        )
    return DEFAULT_FAMILIARITY_THRESHOLD, "default"


__all__ = [
    "DEFAULT_FAMILIARITY_THRESHOLD",
    "FAMILIARITY_QUANTILE",
    "add_to_histogram",
    "empty_histogram",
    "familiarity_threshold",
    "histogram_record",
]
