"""The HyperPG prototype layer: the truncated density, its numerics, and the module's contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import stats

from xpoint.models.prototypes import (
    HyperPGPrototypes,
    truncated_normal_log_normaliser,
    truncated_normal_log_pdf,
    untruncated_log_kernel,
)

MUS = [-3.0, -1.5, -1.0, -0.999, -0.5, 0.0, 0.3, 0.999, 1.0, 1.5, 3.0]
SIGMAS = [0.005, 0.05, 0.5, 5.0]


def _grid() -> np.ndarray:
    """[-1, 1], uniform plus geometrically refined towards both ends (where mass piles up)."""
    uniform = np.linspace(-1.0, 1.0, 400_001)
    tail = np.logspace(-14, 0, 40_000)
    return np.unique(np.concatenate([uniform, -1 + tail, 1 - tail, [-1.0, 1.0]]))


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize("mu", MUS)
def test_density_integrates_to_one(mu: float, sigma: float) -> None:
    s = torch.from_numpy(_grid())
    log_p = truncated_normal_log_pdf(
        s, torch.tensor(mu, dtype=torch.float64), torch.tensor(sigma, dtype=torch.float64)
    )
    assert torch.isfinite(log_p).all()
    total = np.trapezoid(torch.exp(log_p).numpy(), s.numpy())
    assert total == pytest.approx(1.0, abs=2e-6)


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize("mu", MUS)
def test_matches_scipy_truncnorm(mu: float, sigma: float) -> None:
    s = np.linspace(-1.0, 1.0, 101)
    reference = stats.truncnorm.logpdf(s, (-1 - mu) / sigma, (1 - mu) / sigma, loc=mu, scale=sigma)
    ours = truncated_normal_log_pdf(
        torch.from_numpy(s),
        torch.tensor(mu, dtype=torch.float64),
        torch.tensor(sigma, dtype=torch.float64),
    ).numpy()
    finite = np.isfinite(reference)
    # deep in the tails scipy itself loses precision; compare where its value is meaningful
    np.testing.assert_allclose(ours[finite], reference[finite], rtol=1e-9, atol=1e-9)


def test_log_normaliser_upper_tail_does_not_cancel() -> None:
    """Both ends far in the upper tail: Z = Phi(-a) - Phi(-b) must keep its relative precision."""
    mu = torch.tensor([-3.0, -5.0], dtype=torch.float64)
    sigma = torch.tensor([0.5, 0.4], dtype=torch.float64)
    ours = truncated_normal_log_normaliser(mu, sigma)
    a, b = ((-1 - mu) / sigma).numpy(), ((1 - mu) / sigma).numpy()
    reference = np.log(stats.norm.sf(a) - stats.norm.sf(b))
    np.testing.assert_allclose(ours.numpy(), reference, rtol=1e-12)
    # the naive float64 difference of CDFs has cancelled to exactly 0 for the second one
    assert stats.norm.cdf(b[1]) - stats.norm.cdf(a[1]) == 0.0


def test_outside_support_is_minus_inf() -> None:
    log_p = truncated_normal_log_pdf(
        torch.tensor([-1.01, 0.0, 1.01]), torch.tensor(0.2), torch.tensor(0.3)
    )
    assert log_p[0] == -math.inf and log_p[2] == -math.inf and torch.isfinite(log_p[1])


def test_float32_close_to_float64() -> None:
    gen = torch.Generator().manual_seed(0)
    s = torch.rand(500, generator=gen, dtype=torch.float64) * 2 - 1
    mu = torch.rand(500, generator=gen, dtype=torch.float64) * 2 - 1
    sigma = 0.05 + torch.rand(500, generator=gen, dtype=torch.float64) * 2
    exact = truncated_normal_log_pdf(s, mu, sigma)
    single = truncated_normal_log_pdf(s.float(), mu.float(), sigma.float()).double()
    np.testing.assert_allclose(single.numpy(), exact.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("mu", [-1.0, -0.999, 0.999, 1.0, 1.5])
@pytest.mark.parametrize("sigma", [0.005, 5.0, 1e4])
def test_gradients_finite_at_extremes(mu: float, sigma: float) -> None:
    s = torch.tensor([-1.0, -0.5, 0.0, 0.999, 1.0], requires_grad=True)
    mu_t = torch.tensor(mu, requires_grad=True)
    sigma_t = torch.tensor(sigma, requires_grad=True)
    log_p = truncated_normal_log_pdf(s, mu_t, sigma_t)
    assert torch.isfinite(log_p).all()
    log_p.sum().backward()
    for grad in (s.grad, mu_t.grad, sigma_t.grad):
        assert grad is not None and torch.isfinite(grad).all()


def test_untruncated_kernel_formula() -> None:
    s, mu, sigma = torch.tensor(0.3), torch.tensor(0.7), torch.tensor(0.2)
    expected = -((0.3 - 0.7) ** 2) / (2 * 0.2**2 + 1e-6) - math.log(2 * math.pi * 0.2)
    assert untruncated_log_kernel(s, mu, sigma).item() == pytest.approx(expected, rel=1e-6)


def _layer(num: int = 6, dim: int = 8, truncated: bool = True) -> HyperPGPrototypes:
    torch.manual_seed(0)
    owners = torch.arange(num) % 3
    return HyperPGPrototypes(num, dim, owners, sigma_min=0.05, truncated=truncated)


def test_forward_shapes_and_cosine() -> None:
    layer = _layer()
    z = torch.randn(2, 5, 8, generator=torch.Generator().manual_seed(1))
    cosine, log_density, activation = layer(z)
    assert cosine.shape == log_density.shape == activation.shape == (2, 5, 6)
    expected = F.cosine_similarity(
        z.double()[:, :, None, :], layer.anchor_param.double()[None, None], dim=-1
    )
    torch.testing.assert_close(cosine.double(), expected, rtol=1e-5, atol=1e-6)
    reference = truncated_normal_log_pdf(cosine.double(), layer.mu.double(), layer.sigma.double())
    torch.testing.assert_close(log_density.double(), reference, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(activation, torch.exp(log_density))


def test_untruncated_layer_uses_public_kernel() -> None:
    layer = _layer(truncated=False)
    z = torch.randn(1, 4, 8, generator=torch.Generator().manual_seed(2))
    cosine, log_density, _ = layer(z)
    torch.testing.assert_close(log_density, untruncated_log_kernel(cosine, layer.mu, layer.sigma))


def test_parametrisation_ranges_and_init() -> None:
    layer = _layer(num=200)
    assert torch.allclose(layer.anchors.norm(dim=-1), torch.ones(200))
    assert (layer.mu >= 0).all() and (layer.mu < 1).all()
    torch.testing.assert_close(layer.sigma, torch.full((200,), 0.5))
    with torch.no_grad():
        layer.mu_param.fill_(50.0)
        layer.sigma_param.fill_(-50.0)
    assert (layer.mu <= 1).all() and (layer.sigma >= 0.05).all()
    assert layer.prototype_class.tolist()[:4] == [0, 1, 2, 0]
    assert "prototype_class" in dict(layer.named_buffers())


def test_fixed_mu_stays_at_one_under_training() -> None:
    torch.manual_seed(0)
    layer = HyperPGPrototypes(6, 8, torch.arange(6) % 3, learn_mu=False)
    assert not layer.mu_param.requires_grad
    torch.testing.assert_close(layer.mu, torch.ones(6), atol=1e-5, rtol=0)
    optimiser = torch.optim.AdamW([p for p in layer.parameters() if p.requires_grad], lr=0.1)
    before = layer.sigma.detach().clone()
    for _ in range(3):
        _, log_density, _ = layer(torch.randn(2, 5, 8))
        optimiser.zero_grad()
        (-log_density.mean()).backward()
        optimiser.step()
    torch.testing.assert_close(layer.mu, torch.ones(6), atol=1e-5, rtol=0)
    assert not torch.equal(layer.sigma, before)  # sigma and the anchors still learn
    # the density then peaks at the anchor: cosine 1 is the most likely similarity
    cosine = torch.linspace(-1, 1, 21).unsqueeze(-1).expand(-1, 6)
    assert int(layer.log_density(cosine).argmax(0).min()) == 20


def test_gradients_finite_for_saturated_layer() -> None:
    layer = _layer()
    with torch.no_grad():
        layer.mu_param[:3] = 30.0  # mu == 1 in float32
        layer.mu_param[3:] = -30.0
        layer.sigma_param.fill_(-40.0)  # sigma == sigma_min
        layer.anchor_param[0] = torch.ones(8)
    z = torch.ones(1, 3, 8, requires_grad=True)  # cosine exactly 1 with anchor 0
    _, log_density, activation = layer(z)
    assert torch.isfinite(log_density).all() and torch.isfinite(activation).all()
    (activation.sum() + log_density.sum()).backward()
    for p in [z, *layer.parameters()]:
        assert p.grad is not None and torch.isfinite(p.grad).all()


def test_set_anchor_and_mu_sigma_round_trip() -> None:
    layer = _layer()
    vector = torch.arange(8, dtype=torch.float32) - 3.5
    layer.set_anchor(2, vector)
    torch.testing.assert_close(layer.anchors[2], vector / vector.norm())
    layer.set_mu_sigma(4, 0.83, 0.21)
    assert layer.mu[4].item() == pytest.approx(0.83, abs=1e-6)
    assert layer.sigma[4].item() == pytest.approx(0.21, abs=1e-6)
    layer.set_mu_sigma(5, -0.999, 3.0)
    assert layer.mu[5].item() == pytest.approx(-0.999, abs=1e-6)
    assert layer.sigma[5].item() == pytest.approx(3.0, rel=1e-6)
    # out of range: clamped into the valid range
    layer.set_mu_sigma(0, 1.7, 0.0)
    assert 0.999 < layer.mu[0].item() <= 1.0
    assert layer.sigma[0].item() == pytest.approx(0.05, abs=1e-5)
    assert torch.isfinite(layer.mu_param).all() and torch.isfinite(layer.sigma_param).all()
    with pytest.raises(ValueError):
        layer.set_anchor(1, torch.zeros(8))
    with pytest.raises(ValueError):
        layer.set_anchor(1, torch.ones(7))
    with pytest.raises(IndexError):
        layer.set_mu_sigma(6, 0.5, 0.5)


def test_normalised_similarity_peaks_at_mu() -> None:
    layer = _layer()
    layer.set_mu_sigma(0, 0.4, 0.1)
    layer.set_mu_sigma(1, 0.95, 0.3)
    s = torch.linspace(-1, 1, 2001)[:, None].expand(-1, 6)
    sim = layer.normalised_similarity(layer.log_density(s))
    assert (sim > 0).all() and (sim <= 1).all()
    peak = s[sim.argmax(0), torch.arange(6)]
    assert peak[0].item() == pytest.approx(0.4, abs=1e-3)
    assert peak[1].item() == pytest.approx(0.95, abs=1e-3)
    assert sim.max(0).values.min().item() == pytest.approx(1.0, abs=1e-5)


def test_invalid_construction() -> None:
    with pytest.raises(ValueError):
        HyperPGPrototypes(3, 4, torch.tensor([0, 1]))
    with pytest.raises(ValueError):
        HyperPGPrototypes(2, 4, torch.tensor([0, -2]))
    with pytest.raises(ValueError):
        _layer()(torch.randn(1, 2, 5))


def test_sigma_starts_at_sigma_init_and_must_exceed_sigma_min() -> None:
    layer = HyperPGPrototypes(6, 4, torch.zeros(6, dtype=torch.long), sigma_init=0.25)
    torch.testing.assert_close(layer.sigma.detach(), torch.full((6,), 0.25))
    with pytest.raises(ValueError, match="sigma_init"):
        HyperPGPrototypes(6, 4, torch.zeros(6, dtype=torch.long), sigma_min=0.3, sigma_init=0.2)
