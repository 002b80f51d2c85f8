"""The HyperPG probabilistic prototype layer: Gaussians over cosine similarity on the hypersphere.

A prototype is a triplet (alpha, mu, sigma): an anchor direction alpha in R^D (used only after L2
normalisation) and a 1-D Gaussian N(mu, sigma^2) over the cosine similarity s = cos(z, alpha),
truncated to [-1, 1] because s lives there (the paper's tau(s; mu, sigma), section 3.2; HyperPG,
arXiv 2410.08925). The activation of prototype p on a point feature z is the density
phi(z | p) = tau(s(z, alpha_p); mu_p, sigma_p). mu = 1 gives a cap around alpha, smaller mu a ring
of directions at angle arccos(mu); sigma sets how specialised the prototype is.

Numerics (reference notes, prototypes section 1.4): the normaliser
Z(mu, sigma) = Phi((1 - mu)/sigma) - Phi((-1 - mu)/sigma) is computed in log space from
`torch.special.log_ndtr` at both ends, flipping to the symmetric form
Phi(-a) - Phi(-b) when both ends lie in the upper tail so the difference never cancels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_MU_EPS = 1e-6
"""How close to +-1 `set_mu_sigma` may put mu (atanh is infinite at +-1)."""


def _log1mexp(x: Tensor) -> Tensor:
    """log(1 - exp(x)) for x < 0, accurate near 0 and for very negative x (Maechler, 2012)."""
    return torch.where(x > -math.log(2.0), torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def log_normal_cdf_difference(upper: Tensor, lower: Tensor) -> Tensor:
    """log(Phi(upper) - Phi(lower)) for upper > lower, stable in both tails.

    When both points lie in the upper tail (lower > 0), Phi(upper) and Phi(lower) are both close to
    1 and their difference cancels; there the symmetric form Phi(-lower) - Phi(-upper) is used.
    Either way the result is log_ndtr(v) + log(1 - exp(log_ndtr(u) - log_ndtr(v))) with u < v. The
    difference is clamped just below 0 so that upper == lower (an infinitely wide sigma in float32)
    gives a large negative number instead of -inf and NaN gradients.

    Args:
        upper, lower: broadcastable tensors with upper >= lower.
    """
    flip = lower > 0
    u = torch.where(flip, -upper, lower)
    v = torch.where(flip, -lower, upper)
    log_v = torch.special.log_ndtr(v)
    log_u = torch.special.log_ndtr(u)
    tiny = torch.finfo(log_v.dtype).tiny
    return log_v + _log1mexp(torch.clamp(log_u - log_v, max=-tiny))


def truncated_normal_log_normaliser(
    mu: Tensor, sigma: Tensor, low: float = -1.0, high: float = 1.0
) -> Tensor:
    """log Z(mu, sigma) = log(Phi((high - mu)/sigma) - Phi((low - mu)/sigma)), stably.

    Args:
        mu, sigma: broadcastable tensors, sigma > 0.
    """
    return log_normal_cdf_difference((high - mu) / sigma, (low - mu) / sigma)


def truncated_normal_log_pdf(
    s: Tensor, mu: Tensor, sigma: Tensor, low: float = -1.0, high: float = 1.0
) -> Tensor:
    """Log density of N(mu, sigma^2) truncated to [low, high], evaluated at s.

    log p = -(s - mu)^2 / (2 sigma^2) - log sigma - 1/2 log(2 pi) - log Z(mu, sigma), with
    Z = Phi((high - mu)/sigma) - Phi((low - mu)/sigma) computed in log space
    (`log_normal_cdf_difference`). mu may lie outside [low, high]; the density still integrates to 1
    on [low, high]. Outside [low, high] the log density is -inf.

    Args:
        s: similarities, broadcastable with mu and sigma (e.g. (B, N, P) with mu, sigma (P,)).
        mu: means; sigma: standard deviations (> 0).

    Returns:
        The log density, the broadcast shape of the inputs.
    """
    z = (s - mu) / sigma
    log_p = (
        -0.5 * z * z
        - torch.log(sigma)
        - _HALF_LOG_2PI
        - truncated_normal_log_normaliser(mu, sigma, low, high)
    )
    inside = (s >= low) & (s <= high)
    return torch.where(inside, log_p, torch.full_like(log_p, -math.inf))


def untruncated_log_kernel(s: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """The public HyperPG code's log-kernel: -(s - mu)^2 / (2 sigma^2 + 1e-6) - log(2 pi sigma).

    Source: `nips25-12267/12267-hyperpg`, module `hyperpg` in
    `src/prob_proto/models/prototype_modules/sphere_prototypes.py`.
    Not a normalised density (no truncation term, and log(2 pi sigma) instead of
    log(sqrt(2 pi) sigma)); kept for comparison (`ModelConfig.truncated=False`).

    Args:
        s, mu, sigma: broadcastable tensors, sigma > 0.
    """
    return -((s - mu) ** 2) / (2.0 * sigma * sigma + 1e-6) - torch.log(2.0 * math.pi * sigma)


def _softplus_inverse(y: Tensor) -> Tensor:
    """x with softplus(x) = y for y > 0: log(expm1(y)) written as y + log(1 - exp(-y)), stable."""
    return y + torch.log(-torch.expm1(-y))


class HyperPGPrototypes(nn.Module):
    """P probabilistic prototypes on the hypersphere in R^D (HyperPG), channels-last.

    Parametrisation (so that every optimiser step leaves a valid prototype):
    anchors alpha = `anchor_param` / ||.|| (P, D); mu = tanh(`mu_param`) in (-1, 1);
    sigma = softplus(`sigma_param`) + sigma_min >= sigma_min (the density peak grows like 1/sigma,
    so a floor keeps one over-confident prototype from dominating every max).
    Initialisation as the public HyperPG code (`pm_factory.py`): anchors Kaiming-normal,
    mu ~ U[0, 1), sigma = 0.5.

    Args:
        num_prototypes: P.
        dim: D, the feature size.
        prototype_class: (P,) int64, the class index each prototype belongs to, -1 when shared.
        sigma_min: floor on sigma.
        truncated: True for the truncated Gaussian density (the paper); False for the public code's
            untruncated log-kernel.
        learn_mu: False keeps mu at 1 (the density peaks at the anchor; `mu_param` is frozen).
    """

    prototype_class: Tensor

    def __init__(
        self,
        num_prototypes: int,
        dim: int,
        prototype_class: Tensor,
        sigma_min: float = 0.05,
        truncated: bool = True,
        learn_mu: bool = True,
        sigma_init: float = 0.5,
    ) -> None:
        super().__init__()
        if not sigma_init > sigma_min:
            raise ValueError(
                f"HyperPGPrototypes: sigma_init ({sigma_init}) must exceed sigma_min ({sigma_min})"
            )
        self.sigma_init = float(sigma_init)
        prototype_class = torch.as_tensor(prototype_class, dtype=torch.long)
        if num_prototypes < 1 or dim < 1:
            raise ValueError(
                f"HyperPGPrototypes: need P >= 1 and D >= 1, got P={num_prototypes}, D={dim}"
            )
        if prototype_class.shape != (num_prototypes,):
            raise ValueError(
                f"HyperPGPrototypes: prototype_class has shape "
                f"{tuple(prototype_class.shape)}, expected ({num_prototypes},)"
            )
        if bool((prototype_class < -1).any()):
            raise ValueError("HyperPGPrototypes: prototype_class entries must be >= -1")
        if not sigma_min > 0:
            raise ValueError(f"HyperPGPrototypes: sigma_min must be > 0, got {sigma_min}")
        self.num_prototypes = int(num_prototypes)
        self.dim = int(dim)
        self.sigma_min = float(sigma_min)
        self.truncated = bool(truncated)
        self.learn_mu = bool(learn_mu)
        self.register_buffer("prototype_class", prototype_class.clone())
        self.anchor_param = nn.Parameter(torch.empty(num_prototypes, dim))
        self.mu_param = nn.Parameter(torch.empty(num_prototypes), requires_grad=self.learn_mu)
        self.sigma_param = nn.Parameter(torch.empty(num_prototypes))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """HyperPG code's init: anchors Kaiming-normal, mu ~ U[0, 1) (1 when mu is not learnt),
        sigma = `sigma_init` (0.5)."""
        with torch.no_grad():
            nn.init.kaiming_normal_(self.anchor_param)
            mu = torch.rand(self.num_prototypes).clamp(max=1.0 - _MU_EPS)
            if not self.learn_mu:
                mu = torch.full_like(mu, 1.0 - _MU_EPS)
            self.mu_param.copy_(torch.atanh(mu))
            sigma = torch.full((self.num_prototypes,), self.sigma_init)
            self.sigma_param.copy_(self._sigma_to_param(sigma))

    # -- parametrisation -------------------------------------------------------------------------

    def _sigma_to_param(self, sigma: Tensor) -> Tensor:
        excess = (sigma - self.sigma_min).clamp(min=1e-6)
        return _softplus_inverse(excess)

    @property
    def anchors(self) -> Tensor:
        """(P, D) unit anchor directions alpha / ||alpha||."""
        return F.normalize(self.anchor_param, dim=-1)

    @property
    def mu(self) -> Tensor:
        """(P,) mean cosine similarity of each prototype, in (-1, 1)."""
        return torch.tanh(self.mu_param)

    @property
    def sigma(self) -> Tensor:
        """(P,) standard deviation of each prototype, >= sigma_min."""
        return F.softplus(self.sigma_param) + self.sigma_min

    # -- forward ---------------------------------------------------------------------------------

    def cosine(self, z: Tensor) -> Tensor:
        """Cosine similarity of every point feature to every anchor.

        Args:
            z: (B, N, D) point features.

        Returns:
            (B, N, P), clamped into [-1, 1] (the density's support).
        """
        if z.ndim < 1 or z.shape[-1] != self.dim:
            raise ValueError(
                f"HyperPGPrototypes: features have shape {tuple(z.shape)}, expected "
                f"(..., {self.dim})"
            )
        return (F.normalize(z, dim=-1) @ self.anchors.T).clamp(-1.0, 1.0)

    def log_density(self, cosine: Tensor, index: int | None = None) -> Tensor:
        """log tau(s; mu, sigma) (or the untruncated kernel) for cosine similarities (..., P),
        or, with `index`, prototype `index`'s for cosines of any shape.

        The per-prototype terms are computed in the parameters' dtype (float32 also when the
        cosines are half precision under autocast); the result has the promoted dtype.
        """
        mu, sigma = self.mu, self.sigma
        if index is not None:
            mu, sigma = mu[index], sigma[index]
        if not self.truncated:
            return untruncated_log_kernel(cosine, mu, sigma)
        # the per-prototype constant once, then a cheap per-point quadratic
        const = torch.log(sigma) + _HALF_LOG_2PI + truncated_normal_log_normaliser(mu, sigma)
        zed = (cosine - mu) / sigma
        return -0.5 * zed * zed - const

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Prototype activations of every point.

        Args:
            z: (B, N, D) point features.

        Returns:
            cosine (B, N, P), log_density (B, N, P) and activation (B, N, P) = exp(log_density),
            the paper's phi = tau(s; mu, sigma): the per-prototype heatmaps.
        """
        cosine = self.cosine(z)
        log_density = self.log_density(cosine)
        return cosine, log_density, torch.exp(log_density)

    def normalised_similarity(self, log_density: Tensor) -> Tensor:
        """exp(log p - log p_max(mu, sigma)) in (0, 1], comparable across prototypes.

        p_max is the density at its mode s* = clamp(mu, -1, 1). Raw densities are not comparable
        between prototypes with different sigma; this is for visualisation.

        Args:
            log_density: (..., P) as returned by `forward`.
        """
        log_peak = self.log_density(self.mu.clamp(-1.0, 1.0))
        return torch.exp(log_density - log_peak).clamp(max=1.0)

    # -- editing (projection) --------------------------------------------------------------------

    @torch.no_grad()
    def set_anchor(self, j: int, vector: Tensor) -> None:
        """Set prototype j's anchor direction to `vector` (D,) (stored normalised)."""
        self._check_index(j)
        vector = torch.as_tensor(
            vector, dtype=self.anchor_param.dtype, device=self.anchor_param.device
        ).reshape(-1)
        if vector.numel() != self.dim:
            raise ValueError(
                f"set_anchor: vector has {vector.numel()} entries, expected {self.dim}"
            )
        norm = vector.norm()
        if not torch.isfinite(norm) or norm <= 0:
            raise ValueError("set_anchor: the anchor vector must be finite and non-zero")
        self.anchor_param[j] = vector / norm

    @torch.no_grad()
    def set_mu_sigma(self, j: int, mu: float, sigma: float) -> None:
        """Set prototype j's (mu, sigma), inverting the parametrisation exactly.

        mu is clamped into [-1 + 1e-6, 1 - 1e-6] (tanh never reaches +-1) and sigma to at least
        sigma_min + 1e-6 (the floor of the softplus parametrisation).
        """
        self._check_index(j)
        mu_t = torch.as_tensor(float(mu), dtype=torch.float64).clamp(-1.0 + _MU_EPS, 1.0 - _MU_EPS)
        sigma_t = torch.as_tensor(float(sigma), dtype=torch.float64)
        if not torch.isfinite(mu_t) or not torch.isfinite(sigma_t):
            raise ValueError(f"set_mu_sigma: mu={mu}, sigma={sigma} must be finite")
        self.mu_param[j] = torch.atanh(mu_t).to(self.mu_param.dtype)
        excess = (sigma_t - self.sigma_min).clamp(min=1e-6)
        self.sigma_param[j] = _softplus_inverse(excess).to(self.sigma_param.dtype)

    def _check_index(self, j: int) -> None:
        if not 0 <= int(j) < self.num_prototypes:
            raise IndexError(f"prototype index {j} out of range [0, {self.num_prototypes})")

    def extra_repr(self) -> str:
        shared = int((self.prototype_class < 0).sum())
        return (
            f"P={self.num_prototypes}, D={self.dim}, sigma_min={self.sigma_min}, "
            f"truncated={self.truncated}, shared={shared}"
        )
