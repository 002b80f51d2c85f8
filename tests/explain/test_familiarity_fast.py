"""The fast familiarity statistics against the plain implementations they replaced (oracles)."""

from __future__ import annotations

import pytest
import torch

from xpoint.explain import familiarity as F


def _knn_reference(xyz: torch.Tensor, k: int) -> torch.Tensor:
    k = min(k, xyz.shape[1])
    return torch.cdist(xyz, xyz).topk(k, dim=-1, largest=False).indices


def surface_reference(xyz: torch.Tensor) -> torch.Tensor:
    """surface_statistic before the shared neighbourhoods."""
    xyz = xyz.double()
    nb = F._gather(xyz, _knn_reference(xyz, F.SURFACE_K))
    nb = nb - nb.mean(dim=2, keepdim=True)
    cov = nb.transpose(-1, -2) @ nb / nb.shape[2]
    ev = torch.linalg.eigvalsh(cov)
    variation = ev[..., 0] / ev.sum(-1).clamp_min(1e-18)
    return F._gather(variation, _knn_reference(xyz, F.SMOOTH_K)).median(dim=-1).values


def feature_reference(xyz: torch.Tensor, features: torch.Tensor, bank: torch.Tensor):
    """feature_statistic before `kth_bank_distance`: cdist and top-k in blocks of 4096."""
    flat = features.reshape(-1, features.shape[-1]).float()
    bank = bank.to(flat.device, torch.float32)
    k = min(F.FEATURE_K, bank.shape[0])
    dist = torch.cat(
        [torch.cdist(c, bank).topk(k, largest=False).values[:, -1] for c in flat.split(4096)]
    ).view(features.shape[:-1])
    return F._gather(dist.double(), _knn_reference(xyz.double(), F.SMOOTH_K)).mean(dim=-1)


@pytest.mark.parametrize(
    "rows,bank_rows,dim",
    [
        (700, 16384 // 8, 64),
        (300, 1000, 32),
        (20, 20, 8),
        (40, 20, 8),
        (129, 256 * 3, 16),
        # short last blocks and a lone short block, at the shipped model's feature size
        (128 * 3 + 15, 2048, 64),
        (128 + 2, 2048, 64),
        (11, 2048, 64),
        (128 * 2 + 11, 1000, 64),
    ],
)
def test_kth_bank_distance_is_cdist_topk_bit_for_bit(rows: int, bank_rows: int, dim: int) -> None:
    g = torch.Generator().manual_seed(rows + bank_rows)
    feats = torch.randn(rows, dim, generator=g)
    bank = torch.randn(bank_rows, dim, generator=g)
    bank[1::7] = bank[::7][: len(bank[1::7])]  # duplicated bank rows: ties
    feats[:5] = bank[:5]  # distance 0 to several rows
    for k in (1, 5):
        want = torch.cdist(feats, bank).topk(k, largest=False).values[:, -1]
        assert torch.equal(F.kth_bank_distance(feats, bank, k), want)


def test_kth_bank_distance_is_the_same_with_two_threads() -> None:
    g = torch.Generator().manual_seed(7)
    feats = torch.randn(128 * 4 + 20, 64, generator=g)
    bank = torch.randn(4096, 64, generator=g)
    want = torch.cdist(feats, bank).topk(5, largest=False).values[:, -1]
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            assert torch.equal(F.kth_bank_distance(feats, bank, 5), want), threads
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_kth_bank_distance_is_the_same_on_search_threads(threads: int) -> None:
    g = torch.Generator().manual_seed(11)
    feats = torch.randn(128 * 9 + 40, 64, generator=g)
    bank = torch.randn(16384 // 4, 64, generator=g)
    want = torch.cdist(feats, bank).topk(5, largest=False).values[:, -1]
    assert torch.equal(F.kth_bank_distance(feats, bank, 5, threads=threads), want)


def test_search_pool_is_made_again_in_a_forked_child() -> None:
    first = F._search_pool(2)
    assert F._search_pool(2) is first
    F._forget_pool_in_child()  # what the at-fork handler does in a child
    assert F._POOL is None and not F._POOL_LOCK.locked()
    child = F._search_pool(2)
    assert child is not first
    assert child.submit(lambda: 3).result() == 3
    other = F._search_pool(3)  # another thread count: a pool of its own
    assert other is not child and other.submit(lambda: 4).result() == 4


def test_kth_bank_distance_with_nan_falls_back() -> None:
    feats = torch.randn(64, 8)
    feats[3, 2] = float("nan")
    bank = torch.randn(512, 8)
    want = torch.cdist(feats, bank).topk(5, largest=False).values[:, -1]
    torch.testing.assert_close(F.kth_bank_distance(feats, bank, 5), want, equal_nan=True)


@pytest.mark.parametrize("case", ["distinct", "duplicates", "grid", "few points"])
def test_neighbourhoods_are_the_plain_top_k(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(3)
    xyz = torch.randn(2, 300, 3, generator=g)
    if case == "duplicates":
        xyz[0, 150:] = xyz[0, :150]
    elif case == "grid":  # equal distances everywhere
        axis = torch.arange(7, dtype=torch.float64)
        grid = torch.cartesian_prod(axis, axis, axis)
        xyz = grid[torch.randperm(len(grid), generator=g)[:300]].unsqueeze(0)
    elif case == "few points":
        xyz = xyz[:, :40]
    second: list[int] = []  # calls of the surface neighbourhoods' own top-k
    plain = F._knn_indices
    monkeypatch.setattr(F, "_knn_indices", lambda *a: second.append(1) or plain(*a))
    nbrs = F.Neighbours.of(xyz)
    assert len(second) == (case in ("duplicates", "grid"))  # ties: the top-k of their own
    assert torch.equal(nbrs.surface, _knn_reference(xyz.double(), F.SURFACE_K))
    assert torch.equal(nbrs.smooth, _knn_reference(xyz.double(), F.SMOOTH_K))


def test_statistics_equal_the_plain_implementations() -> None:
    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(3, 256, 3, generator=g)
    xyz[1, 128:] = xyz[1, :128]  # duplicated points (a resampled shape): distance ties
    features = torch.randn(3, 256, 24, generator=g)
    bank = torch.randn(2048, 24, generator=g)
    nbrs = F.Neighbours.of(xyz)
    assert torch.equal(F.surface_statistic(xyz), surface_reference(xyz))
    assert torch.equal(F.surface_statistic(xyz, nbrs), surface_reference(xyz))
    want = feature_reference(xyz, features, bank)
    assert torch.equal(F.feature_statistic(xyz, features, bank), want)
    assert torch.equal(F.feature_statistic(xyz, features, bank, nbrs), want)
