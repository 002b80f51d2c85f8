"""The refit pass's arithmetic, rewritten with fewer temporaries, gives the old code's bits:
the old prototypes' log activations and the cap/match histograms."""

from __future__ import annotations

import math

import pytest
import torch

from xpoint.models.prototypes import truncated_normal_log_pdf, untruncated_log_kernel
from xpoint.models.push import old_log_density
from xpoint.models.refit import MATCH_BINS, RefitStatistics


def _inputs(seed: int):
    g = torch.Generator().manual_seed(seed)
    unit = torch.nn.functional.normalize(torch.randn(3, 40, 8, generator=g).double(), dim=-1)
    anchors = torch.nn.functional.normalize(torch.randn(5, 8, generator=g).double(), dim=-1)
    anchors[0] = unit[0, 0]  # a cosine of exactly 1 (the support's edge)
    anchors[1] = -unit[1, 2]
    mu = torch.rand(5, generator=g).double() * 2 - 1
    sigma = torch.rand(5, generator=g).double() * 0.6 + 0.05
    return unit, anchors, mu, sigma


@pytest.mark.parametrize("truncated", [True, False])
def test_old_log_density_equals_the_library_functions(truncated: bool) -> None:
    for seed in range(4):
        unit, anchors, mu, sigma = _inputs(seed)
        s = (unit @ anchors.T).clamp(-1.0, 1.0)
        ref = (truncated_normal_log_pdf if truncated else untruncated_log_kernel)(s, mu, sigma)
        assert torch.equal(old_log_density(unit, anchors, mu, sigma, truncated), ref)
    unit[0, 1, 0] = math.nan  # NaN features: -inf there, as the library function gives
    s = (unit @ anchors.T).clamp(-1.0, 1.0)
    got = old_log_density(unit, anchors, mu, sigma, True)
    assert torch.equal(got.nan_to_num(1.5), truncated_normal_log_pdf(s, mu, sigma).nan_to_num(1.5))


def _old_update(stats: RefitStatistics, old_log: torch.Tensor, new_cosine: torch.Tensor) -> None:
    """The cap/match update as it was."""
    p = stats.num_prototypes
    s = new_cosine.double().clamp(-1.0, 1.0)
    bins = ((s + 1.0) * (MATCH_BINS / 2)).long().clamp(0, MATCH_BINS - 1)
    flat = (bins + stats._offsets).flatten()
    old = old_log.double().exp()
    stats.counts += torch.bincount(flat, minlength=p * MATCH_BINS).double()
    stats._sums["sums"].add_(torch.bincount(flat, weights=old.flatten(), minlength=p * MATCH_BINS))
    stats._sums["sum_sq"].add_((old * old).sum((0, 1)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cap_histograms_equal_the_old_update(dtype: torch.dtype) -> None:
    new, ref = RefitStatistics("cap", 5), RefitStatistics("cap", 5)
    for seed in range(3):
        unit, anchors, mu, sigma = _inputs(seed)
        cosine = (unit @ anchors.T).to(dtype)
        cosine[0, :3, 0] = torch.tensor([1.0, -1.0, 1.0000001], dtype=dtype)  # edges, clamped
        kept = cosine.clone()
        old_log = old_log_density(unit, anchors, mu, sigma)
        new.update(torch.ones_like(cosine, dtype=torch.bool), old_log, cosine)
        _old_update(ref, old_log, cosine)
        assert torch.equal(cosine, kept)  # the caller's cosines are not changed
    assert torch.equal(new.counts, ref.counts)
    assert torch.equal(new.sums, ref.sums) and torch.equal(new.sum_sq, ref.sum_sq)
