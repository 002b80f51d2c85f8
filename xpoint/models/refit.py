"""Refitting (mu, sigma) of a HyperPG prototype after its anchor moved (the push).

The fits, each from bounded streaming statistics of the projection set:

- `fit_activation_match`: the (mu, sigma) whose density at every point's new cosine reproduces
  the prototype's activation before the push, in least squares, from a `MATCH_BINS`-bin histogram
  of the new cosine: with mu fixed at 1 this is the default `cap` refit of `xpoint project` (the
  source point is then the prototype's most activating point), with mu free the `match` refit.
- `fit_truncated_normal`: maximum likelihood of a normal truncated to [-1, 1], exact from the
  sufficient statistics count, sum and sum of squares (`owned` and `class` refits).
- `RefitStatistics` accumulates what either fit needs, batch by batch.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

Refit = Literal["cap", "match", "owned", "class", "keep"]
REFITS: tuple[str, ...] = ("cap", "match", "owned", "class", "keep")
SIGMA_MAX = 1.0
"""Ceiling on a refitted sigma: wider, the density is nearly flat on [-1, 1] (at sigma = 1 a cap
still falls to exp(-2) of its peak at the far end) and the prototype stops telling points apart."""
MATCH_BINS = 2000
"""Bins of the new cosine in [-1, 1] for the `cap` and `match` refits (width 0.001)."""
_TIGHT = {"ftol": 1e-15, "gtol": 1e-12, "maxiter": 1000}
"""L-BFGS-B tolerances: converge to the optimum, not to wherever the float noise of the inputs
(batch order) would stop a looser search."""


def _log_normal_cdf_difference(upper: float, lower: float) -> float:
    """log(Phi(upper) - Phi(lower)) for upper > lower, stable in both tails (float64)."""
    from scipy.special import log_ndtr

    if lower > 0:  # both in the upper tail: use the symmetric form
        upper, lower = -lower, -upper
    log_v, log_u = float(log_ndtr(upper)), float(log_ndtr(lower))
    diff = min(log_u - log_v, -1e-300)
    return log_v + (
        math.log(-math.expm1(diff)) if diff > -math.log(2.0) else math.log1p(-math.exp(diff))
    )


def truncated_normal_nll(
    mu: float, sigma: float, count: float, total: float, total_sq: float
) -> float:
    """Mean negative log-likelihood of N(mu, sigma^2) truncated to [-1, 1] from sufficient stats.

    With n = count, S1 = sum s, S2 = sum s^2:
    NLL / n = (S2 - 2 mu S1 + n mu^2) / (2 n sigma^2) + log sigma + log(2 pi)/2 + log Z(mu, sigma),
    Z = Phi((1 - mu)/sigma) - Phi((-1 - mu)/sigma).
    """
    quad = (total_sq - 2.0 * mu * total + count * mu * mu) / (2.0 * count * sigma * sigma)
    log_z = _log_normal_cdf_difference((1.0 - mu) / sigma, (-1.0 - mu) / sigma)
    return quad + math.log(sigma) + 0.5 * math.log(2.0 * math.pi) + log_z


def fit_truncated_normal(
    count: float, total: float, total_sq: float, sigma_min: float, sigma_max: float = SIGMA_MAX
) -> tuple[float, float]:
    """Maximum-likelihood (mu, sigma) of a normal truncated to [-1, 1], mu in [-1, 1].

    Args:
        count, total, total_sq: n, sum of s and sum of s^2 of the samples s in [-1, 1] (the
            sufficient statistics; the fit is exact, no histogram).
        sigma_min: floor on sigma (the model's `sigma_min`).
        sigma_max: ceiling on sigma.

    Returns:
        (mu, sigma). Started from the sample mean and standard deviation and refined with L-BFGS-B
        under the bounds; with fewer than 2 samples or no spread, (clipped mean, sigma_min).
    """
    from scipy.optimize import minimize

    if count < 1:
        raise ValueError("fit_truncated_normal: no samples")
    mean = total / count
    var = max(total_sq / count - mean * mean, 0.0)
    mu0 = min(max(mean, -1.0), 1.0)
    sigma0 = min(max(math.sqrt(var), sigma_min), sigma_max)
    if count < 2 or var <= 0.0:
        return mu0, float(sigma_min)

    def objective(theta: np.ndarray) -> float:
        return truncated_normal_nll(float(theta[0]), float(theta[1]), count, total, total_sq)

    best = minimize(
        objective,
        np.array([mu0, sigma0]),
        method="L-BFGS-B",
        bounds=[(-1.0, 1.0), (sigma_min, sigma_max)],
        options=_TIGHT,
    )
    mu, sigma = (float(v) for v in best.x)
    if not (math.isfinite(mu) and math.isfinite(sigma)) or objective(best.x) > objective(
        np.array([mu0, sigma0])
    ):
        return mu0, sigma0
    return mu, sigma


def _log_density_and_grad(
    x: np.ndarray, mu: float, sigma: float, truncated: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prototype layer's log activation at cosines x, and its derivatives in mu and sigma.

    Truncated: log p = -(x - mu)^2 / (2 sigma^2) - log sigma - log(2 pi)/2 - log Z, with
    d log Z / d mu = (phi(a) - phi(b)) / (sigma Z) and d log Z / d sigma = (a phi(a) - b phi(b)) /
    (sigma Z), a = (-1 - mu)/sigma, b = (1 - mu)/sigma. Untruncated: the public HyperPG kernel
    -(x - mu)^2 / (2 sigma^2 + 1e-6) - log(2 pi sigma) (`xpoint.models.prototypes`).
    """
    d = x - mu
    if not truncated:
        den = 2.0 * sigma * sigma + 1e-6
        log_p = -d * d / den - math.log(2.0 * math.pi * sigma)
        return log_p, 2.0 * d / den, 4.0 * sigma * d * d / (den * den) - 1.0 / sigma
    a, b = (-1.0 - mu) / sigma, (1.0 - mu) / sigma
    log_z = _log_normal_cdf_difference(b, a)
    phi_a = math.exp(-0.5 * a * a - 0.5 * math.log(2.0 * math.pi) - log_z)  # phi(a) / Z
    phi_b = math.exp(-0.5 * b * b - 0.5 * math.log(2.0 * math.pi) - log_z)
    log_p = -0.5 * d * d / (sigma * sigma) - math.log(sigma) - 0.5 * math.log(2.0 * math.pi) - log_z
    d_mu = d / (sigma * sigma) - (phi_a - phi_b) / sigma
    d_sigma = d * d / sigma**3 - 1.0 / sigma - (a * phi_a - b * phi_b) / sigma
    return log_p, d_mu, d_sigma


def activation_density(
    x: np.ndarray, mu: float, sigma: float, truncated: bool = True
) -> np.ndarray:
    """The prototype layer's activation at cosines x for (mu, sigma), float64 (NumPy)."""
    return np.exp(_log_density_and_grad(np.asarray(x, dtype=np.float64), mu, sigma, truncated)[0])


def fit_activation_match(
    counts: Tensor,
    sums: Tensor,
    sum_sq: float,
    start: tuple[float, float],
    sigma_min: float,
    truncated: bool = True,
    sigma_max: float = SIGMA_MAX,
    mu_bounds: tuple[float, float] = (-1.0, 1.0),
) -> tuple[float, float, float, float]:
    """(mu, sigma) whose density best reproduces a prototype's old activations at new cosines.

    Minimises sum_i (p(s'_i; mu, sigma) - a_i)^2 over the points i of the projection set, where
    s'_i is the cosine to the new anchor and a_i the activation before the push, from a histogram
    over s' (`MATCH_BINS` bins on [-1, 1]; each point at its bin's centre):
    sum_b n_b p(x_b)^2 - 2 Y_b p(x_b) + sum_i a_i^2, with n_b the count and Y_b the sum of the a_i
    in bin b. L-BFGS-B with the analytic gradient, from the old (mu, sigma) and from the
    activation-weighted moments of s'.

    Args:
        counts, sums: (MATCH_BINS,) float64 histogram of counts and of old activations.
        sum_sq: sum_i a_i^2.
        start: the old (mu, sigma), a starting point; the result is never worse than it once
            clipped into the bounds (with mu free: never worse than keeping the old values).
        sigma_min, sigma_max: bounds on sigma.
        mu_bounds: bounds on mu; (1, 1) fits a cap at the anchor (the `cap` refit).
        truncated: the layer's density (truncated Gaussian) or the untruncated kernel.

    Returns:
        (mu, sigma, rmse, rmse_start): the fit and the root-mean-square activation error with it
        and with `start`.
    """
    from scipy.optimize import minimize

    counts_np = np.asarray(counts, dtype=np.float64)
    sums_np = np.asarray(sums, dtype=np.float64)
    keep = counts_np > 0
    n_total = float(counts_np.sum())
    if n_total == 0:
        return start[0], start[1], math.nan, math.nan
    edges = np.linspace(-1.0, 1.0, MATCH_BINS + 1)
    x = (0.5 * (edges[:-1] + edges[1:]))[keep]
    n, y = counts_np[keep], sums_np[keep]

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        log_p, d_mu, d_sigma = _log_density_and_grad(x, float(theta[0]), float(theta[1]), truncated)
        p = np.exp(log_p)
        value = float((n * p * p - 2.0 * y * p).sum())
        dp = 2.0 * (n * p - y) * p  # d value / d log p
        return value, np.array([float((dp * d_mu).sum()), float((dp * d_sigma).sum())])

    def rmse(value: float) -> float:
        return math.sqrt(max(value + sum_sq, 0.0) / n_total)

    def clip(mu: float, sigma: float) -> np.ndarray:
        return np.array(
            [min(max(mu, mu_bounds[0]), mu_bounds[1]), min(max(sigma, sigma_min), sigma_max)]
        )

    start_value = objective(np.array([start[0], max(start[1], 1e-6)]))[0]
    starts = [clip(*start)]
    weight = np.clip(y, 0.0, None)
    if weight.sum() > 0:  # where the old activation mass sits on the new cosine axis
        mean = float((weight * x).sum() / weight.sum())
        std = math.sqrt(max(float((weight * (x - mean) ** 2).sum() / weight.sum()), 0.0))
        starts.append(clip(mean, std))
    best_theta, best_value = starts[0], objective(starts[0])[0]
    for theta0 in starts:
        res = minimize(
            objective,
            theta0,
            jac=True,
            method="L-BFGS-B",
            bounds=[mu_bounds, (sigma_min, sigma_max)],
            options=_TIGHT,
        )
        value = objective(res.x)[0]
        if math.isfinite(value) and value < best_value:
            best_theta, best_value = res.x, value
    return float(best_theta[0]), float(best_theta[1]), rmse(best_value), rmse(start_value)


class ExactSum:
    """A running float64 sum kept as hi + lo (Knuth's TwoSum at every addition), so that the
    final `value` is the correctly rounded sum of the addends in practice, whatever the order
    they came in (one process's batches, or every rank's shard merged with `merge`): the
    reason a distributed refit reproduces a single-process one bit for bit.

    Args:
        shape: of the summed tensor.
    """

    def __init__(self, shape: tuple[int, ...], device: Any = "cpu") -> None:
        self.hi = torch.zeros(shape, dtype=torch.float64, device=device)
        self.lo = torch.zeros(shape, dtype=torch.float64, device=device)

    def add_(self, x: Tensor) -> None:
        """Add `x` (float64, the summed shape)."""
        total = self.hi + x
        back = total - self.hi
        self.lo += (self.hi - (total - back)) + (x - back)  # the rounding error of hi + x
        self.hi = total

    def merge(self, other: ExactSum) -> None:
        """Add another running sum (another rank's)."""
        self.add_(other.hi.to(self.hi.device))
        self.lo += other.lo.to(self.lo.device)

    def value(self) -> Tensor:
        return self.hi + self.lo

    def nbytes(self) -> int:
        return 2 * self.hi.numel() * self.hi.element_size()


class RefitStatistics:
    """What a refit needs from the projection set, accumulated batch by batch.

    `cap`, `match`: per prototype a histogram of the new cosine (`MATCH_BINS` bins) with per bin
    the count and the sum of the old activations, plus the sum of squared old activations, over
    every point.
    `owned`: count, sum and sum of squares of the new cosine over the candidate points on which the
    prototype is the most activated (before the push) of the prototypes they are candidates of.
    `class`: the same over all of the prototype's candidates. Memory: O(P * MATCH_BINS) or O(P).

    Args:
        mode: "cap", "match", "owned" or "class" (cap and match share the histogram).
        num_prototypes: P.
    """

    def __init__(self, mode: str, num_prototypes: int, device: Any = "cpu") -> None:
        if mode not in ("cap", "match", "owned", "class"):
            raise ValueError(
                f"RefitStatistics: mode must be cap, match, owned or class, got {mode!r}"
            )
        self.mode = mode
        p = int(num_prototypes)
        self.num_prototypes = p
        self._sums: dict[str, ExactSum] = {}
        if mode in ("cap", "match"):
            self.counts = torch.zeros(p * MATCH_BINS, dtype=torch.float64, device=device)
            self._sums["sums"] = ExactSum((p * MATCH_BINS,), device)
            self._sums["sum_sq"] = ExactSum((p,), device)
            self._offsets = torch.arange(p, device=device) * MATCH_BINS
        else:
            self._sums["moments"] = ExactSum((p, 3), device)

    @property
    def sums(self) -> Tensor:
        """cap/match: (P * MATCH_BINS,) per bin the sum of the old activations."""
        return self._sums["sums"].value()

    @property
    def sum_sq(self) -> Tensor:
        """cap/match: (P,) the sum of the squared old activations."""
        return self._sums["sum_sq"].value()

    @property
    def moments(self) -> Tensor:
        """owned/class: (P, 3) count, sum and sum of squares of the new cosines."""
        return self._sums["moments"].value()

    def nbytes(self) -> int:
        """Bytes held (independent of the number of points seen)."""
        counts = self.counts.numel() * 8 if self.mode in ("cap", "match") else 0
        return counts + sum(t.nbytes() for t in self._sums.values())

    def all_reduce(self) -> None:
        """Every rank's statistics (of its shard) summed, on every rank (a no-op when single):
        the counts exactly, the float sums as `ExactSum`s, so they equal one process's."""
        from xpoint.distributed import all_gather_objects, context, sum_over_ranks_

        ctx = context()
        if not ctx.enabled or ctx.world_size == 1:
            return
        if self.mode in ("cap", "match"):
            sum_over_ranks_(self.counts)
        mine = {k: (v.hi.cpu(), v.lo.cpu()) for k, v in self._sums.items()}
        parts = all_gather_objects(mine)
        for key, total in self._sums.items():
            device = total.hi.device
            total.hi, total.lo = (t.clone().to(device) for t in parts[0][key])
            for part in parts[1:]:
                other = ExactSum(tuple(total.hi.shape), device)
                other.hi, other.lo = part[key]
                total.merge(other)

    @torch.no_grad()
    def update(self, mask: Tensor, old_log_density: Tensor, new_cosine: Tensor) -> None:
        """Add one batch.

        Args:
            mask: (B, N, P) bool candidates (`candidate_mask`).
            old_log_density: (B, N, P) log activations of the prototypes before the push.
            new_cosine: (B, N, P) cosines to the pushed anchors.
        """
        p = self.num_prototypes
        if self.mode in ("cap", "match"):  # ((s + 1) * MATCH_BINS / 2) of the clamped s, in place
            scaled = new_cosine.to(torch.float64, copy=True).clamp_(-1.0, 1.0)
            bins = scaled.add_(1.0).mul_(MATCH_BINS / 2).long().clamp_(0, MATCH_BINS - 1)
            flat = bins.add_(self._offsets.to(bins.device)).flatten()
            old = old_log_density.double().exp()
            self.counts += torch.bincount(flat, minlength=p * MATCH_BINS).double()
            sums = torch.bincount(flat, weights=old.flatten(), minlength=p * MATCH_BINS)
            self._sums["sums"].add_(sums)
            self._sums["sum_sq"].add_((old * old).sum((0, 1)))
            return
        s = new_cosine.double().clamp(-1.0, 1.0)
        if self.mode == "owned":
            owner = old_log_density.masked_fill(~mask, -math.inf).argmax(-1)  # (B, N)
            valid = mask.any(-1)
            own = torch.nn.functional.one_hot(owner, p).bool() & valid.unsqueeze(-1)
            weight = own.double()
        else:
            weight = mask.double()
        moments = [weight.sum((0, 1)), (weight * s).sum((0, 1)), (weight * s * s).sum((0, 1))]
        self._sums["moments"].add_(torch.stack(moments, dim=1))

    def fit(
        self, j: int, start: tuple[float, float], sigma_min: float, truncated: bool = True
    ) -> tuple[float, float, dict[str, Any]]:
        """The refitted (mu, sigma) of prototype j and a record of the fit.

        `start` (the old (mu, sigma)) is returned unchanged when there is nothing to fit (no
        points, or fewer than 2 for the likelihood fits).

        Returns:
            (mu, sigma, record): cap/match: `points`, `rmse_activation` (with the fit) and
            `rmse_activation_keep` (with `start`); owned/class: `points`, `mean`, `std`.
        """
        if self.mode in ("cap", "match"):
            rows = slice(j * MATCH_BINS, (j + 1) * MATCH_BINS)
            counts, sums = self.counts[rows].cpu(), self.sums[rows].cpu()
            mu, sigma, err, err_keep = fit_activation_match(
                counts,
                sums,
                float(self.sum_sq[j]),
                start,
                sigma_min=sigma_min,
                truncated=truncated,
                mu_bounds=(1.0, 1.0) if self.mode == "cap" else (-1.0, 1.0),
            )
            return (
                mu,
                sigma,
                {
                    "points": int(counts.sum()),
                    "rmse_activation": err,
                    "rmse_activation_keep": err_keep,
                },
            )
        n, s1, s2 = (float(v) for v in self.moments[j])
        mean = s1 / n if n else math.nan
        std = math.sqrt(max(s2 / n - mean * mean, 0.0)) if n else math.nan
        record = {"points": int(n), "mean": mean, "std": std}
        if n < 2:
            return start[0], start[1], record
        mu, sigma = fit_truncated_normal(n, s1, s2, sigma_min=sigma_min)
        return mu, sigma, record


__all__ = [
    "MATCH_BINS",
    "REFITS",
    "SIGMA_MAX",
    "ExactSum",
    "Refit",
    "RefitStatistics",
    "activation_density",
    "fit_activation_match",
    "fit_truncated_normal",
    "truncated_normal_nll",
]
