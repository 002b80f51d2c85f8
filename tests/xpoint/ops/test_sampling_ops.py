"""The fast point ops against their slow loop references (xpoint.ops.reference)."""

from __future__ import annotations

import pytest
import torch

from xpoint.ops import (
    ball_query,
    farthest_point_sample,
    gather,
    knn,
    multi_ball_query,
    square_distance,
    three_nn,
    three_nn_interpolate,
)
from xpoint.ops.reference import (
    ball_query_ref,
    farthest_point_sample_ref,
    gather_ref,
    knn_distances_ref,
    three_nn_interpolate_ref,
)


def _cloud(seed: int, batch: int, n: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Points in the unit ball, (B, N, 3)."""
    g = torch.Generator().manual_seed(seed)
    direction = torch.nn.functional.normalize(
        torch.randn(batch, n, 3, generator=g, dtype=dtype), dim=-1
    )
    return direction * torch.rand(batch, n, 1, generator=g, dtype=dtype) ** (1 / 3)


# ---------------------------------------------------------------- farthest point sampling


@pytest.mark.parametrize(
    ("seed", "batch", "n", "npoint"),
    [(0, 1, 64, 16), (1, 3, 200, 50), (2, 2, 37, 37), (3, 2, 10, 1)],
)
def test_fps_matches_reference(seed: int, batch: int, n: int, npoint: int) -> None:
    xyz = _cloud(seed, batch, n)
    idx = farthest_point_sample(xyz, npoint)
    assert idx.dtype == torch.int64 and idx.shape == (batch, npoint)
    assert torch.equal(idx, farthest_point_sample_ref(xyz, npoint))
    assert (idx[:, 0] == 0).all()


def test_fps_float32_and_batch_independent() -> None:
    xyz = _cloud(4, 4, 300, torch.float32)
    idx = farthest_point_sample(xyz, 64)
    assert torch.equal(idx, farthest_point_sample_ref(xyz, 64))
    for b in range(4):
        assert torch.equal(idx[b : b + 1], farthest_point_sample(xyz[b : b + 1], 64))


def test_fps_batch_chunks_on_cpu_agree() -> None:
    """B * 3 * N above PyTorch's grain size: the CPU path samples the batch in chunks."""
    xyz = _cloud(22, 7, 2048, torch.float32)
    idx = farthest_point_sample(xyz, 6)
    assert torch.equal(idx, torch.cat([farthest_point_sample(xyz[b : b + 1], 6) for b in range(7)]))
    assert torch.equal(idx[:2], farthest_point_sample_ref(xyz[:2], 6))


def test_fps_with_duplicates_picks_distinct_points_first() -> None:
    base = _cloud(5, 1, 20)
    xyz = torch.cat([base, base, base], dim=1)  # every point three times
    idx = farthest_point_sample(xyz, 20)
    assert torch.equal(idx, farthest_point_sample_ref(xyz, 20))
    assert len({tuple(p) for p in xyz[0, idx[0]].tolist()}) == 20


def test_fps_of_fps_points_is_their_prefix() -> None:
    """What PointNet++'s second level relies on to skip its own sampling."""
    xyz = _cloud(21, 2, 500, torch.float32)
    picked = gather(xyz, farthest_point_sample(xyz, 128))
    assert torch.equal(farthest_point_sample(picked, 32), torch.arange(32).expand(2, 32))


def test_fps_rejects_bad_npoint() -> None:
    with pytest.raises(ValueError, match="npoint"):
        farthest_point_sample(_cloud(0, 1, 10), 11)


# ---------------------------------------------------------------- ball query


@pytest.mark.parametrize(
    ("seed", "batch", "n", "s", "radius", "nsample"),
    [
        (0, 1, 128, 32, 0.3, 8),
        (1, 2, 256, 64, 0.2, 32),  # most balls hold fewer than nsample points: padding
        (2, 3, 300, 20, 0.6, 16),  # most balls overflow: the first 16 in index order
        (3, 2, 100, 100, 1e-3, 4),  # only the centre itself
    ],
)
def test_ball_query_matches_reference(
    seed: int, batch: int, n: int, s: int, radius: float, nsample: int
) -> None:
    xyz = _cloud(seed, batch, n)
    centres = xyz[:, torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:s]]
    idx = ball_query(radius, nsample, xyz, centres)
    assert idx.dtype == torch.int64 and idx.shape == (batch, s, nsample)
    assert torch.equal(idx, ball_query_ref(radius, nsample, xyz, centres))


def test_ball_query_only_centre_in_radius_repeats_it() -> None:
    xyz = _cloud(6, 2, 50)
    idx = ball_query(1e-4, 5, xyz, xyz)
    expected = torch.arange(50).view(1, 50, 1).expand(2, 50, 5)
    assert torch.equal(idx, expected)


def test_ball_query_is_strict_and_empty_balls_are_zero() -> None:
    xyz = torch.tensor([[[0.0, 0, 0], [0.5, 0, 0], [0.2, 0, 0], [2.0, 0, 0]]], dtype=torch.float64)
    centres = torch.tensor([[[0.0, 0, 0], [5.0, 5, 5]]], dtype=torch.float64)
    idx = ball_query(0.5, 4, xyz, centres)  # |x1| = 0.5 is not inside (strict)
    assert idx.tolist() == [[[0, 2, 0, 0], [0, 0, 0, 0]]]
    assert torch.equal(idx, ball_query_ref(0.5, 4, xyz, centres))


def test_ball_query_duplicates_are_all_counted() -> None:
    base = _cloud(7, 1, 30)
    xyz = torch.cat([base, base], dim=1)
    idx = ball_query(0.4, 12, xyz, base)
    assert torch.equal(idx, ball_query_ref(0.4, 12, xyz, base))


@pytest.mark.parametrize("block_size", [1, 7, 1000])
def test_ball_query_blocked_equals_unblocked(block_size: int) -> None:
    xyz = _cloud(8, 2, 400)
    centres = xyz[:, :90]
    full = ball_query(0.3, 24, xyz, centres)
    assert torch.equal(full, ball_query(0.3, 24, xyz, centres, block_size=block_size))


def test_multi_ball_query_equals_single_scales() -> None:
    xyz = _cloud(9, 2, 256, torch.float32)
    centres = xyz[:, :40]
    radii, nsamples = [0.1, 0.2, 0.4], [8, 16, 32]
    multi = multi_ball_query(radii, nsamples, xyz, centres, block_size=16)
    for r, k, idx in zip(radii, nsamples, multi):
        assert torch.equal(idx, ball_query(r, k, xyz, centres))
        assert torch.equal(idx, ball_query_ref(r, k, xyz, centres))


def test_ball_query_nsample_larger_than_n() -> None:
    xyz = _cloud(10, 1, 6)
    assert torch.equal(
        ball_query(3.0, 10, xyz, xyz[:, :2]), ball_query_ref(3.0, 10, xyz, xyz[:, :2])
    )


# ---------------------------------------------------------------- kNN


@pytest.mark.parametrize(
    ("seed", "batch", "n", "c", "k"), [(0, 1, 64, 3, 8), (1, 2, 150, 3, 20), (2, 3, 90, 16, 5)]
)
def test_knn_matches_reference(seed: int, batch: int, n: int, c: int, k: int) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, n, c, generator=g, dtype=torch.float64)
    idx = knn(x, k)
    assert idx.dtype == torch.int64 and idx.shape == (batch, n, k)
    assert torch.equal(idx[..., 0], torch.arange(n).expand(batch, n))  # itself first
    dist = ((gather(x, idx) - x.unsqueeze(2)) ** 2).sum(-1)
    torch.testing.assert_close(dist, knn_distances_ref(x, k))


def test_knn_with_queries_and_blocks() -> None:
    g = torch.Generator().manual_seed(11)
    x = torch.randn(2, 120, 3, generator=g, dtype=torch.float64)
    q = torch.randn(2, 33, 3, generator=g, dtype=torch.float64)
    idx = knn(x, 7, q)
    assert idx.shape == (2, 33, 7)
    assert torch.equal(idx, knn(x, 7, q, block_size=5))
    dist = ((gather(x, idx) - q.unsqueeze(2)) ** 2).sum(-1)
    torch.testing.assert_close(dist, knn_distances_ref(x, 7, q))


@pytest.mark.parametrize(("n", "k"), [(704, 16), (1024, 20), (2048, 40)])
def test_knn_strided_block_path_is_exact(n: int, k: int) -> None:
    """Large N and k >= 16 take the block-minima path; compare with sorted full rows."""
    g = torch.Generator().manual_seed(n + k)
    x = torch.randn(2, n, 8, generator=g, dtype=torch.float64)
    q = x[:, :96]
    idx = knn(x, k, q)
    dist = ((gather(x, idx) - q.unsqueeze(2)) ** 2).sum(-1)
    brute = (torch.cdist(q, x) ** 2).sort(dim=-1).values[..., :k]
    torch.testing.assert_close(dist, brute)
    assert torch.equal(idx[..., 0], torch.arange(96).expand(2, 96))
    assert all(len(set(row)) == k for row in idx.reshape(-1, k).tolist())  # distinct


def test_knn_duplicates_give_zero_distances() -> None:
    base = torch.randn(1, 40, 3, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    x = torch.cat([base, base], dim=1)
    idx = knn(x, 2)
    dist = ((gather(x, idx) - x.unsqueeze(2)) ** 2).sum(-1)
    assert dist.abs().max() < 1e-12  # each point and its twin
    torch.testing.assert_close(dist, knn_distances_ref(x, 2))


# ---------------------------------------------------------------- gather


def test_gather_matches_reference_and_backprops() -> None:
    g = torch.Generator().manual_seed(13)
    points = torch.randn(3, 20, 5, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 20, (3, 4, 6), generator=g)
    out = gather(points, idx)
    assert out.shape == (3, 4, 6, 5)
    torch.testing.assert_close(out, gather_ref(points.detach(), idx), rtol=0, atol=0)
    out.sum().backward()
    counts = torch.stack([torch.bincount(idx[b].reshape(-1), minlength=20) for b in range(3)])
    torch.testing.assert_close(points.grad, counts.unsqueeze(-1).double().expand(3, 20, 5))
    assert torch.autograd.gradcheck(lambda p: gather(p, idx), (points,))


def test_gather_of_a_column_slice_and_batch_one() -> None:
    g = torch.Generator().manual_seed(14)
    wide = torch.randn(1, 12, 9, generator=g)
    view = wide[..., 2:6]
    idx = torch.randint(0, 12, (1, 30), generator=g)
    torch.testing.assert_close(
        gather(view, idx), gather_ref(view.contiguous(), idx), rtol=0, atol=0
    )


# ---------------------------------------------------------------- interpolation


@pytest.mark.parametrize(
    ("seed", "batch", "n", "s", "c"), [(0, 1, 50, 10, 4), (1, 2, 128, 32, 8), (2, 2, 30, 2, 3)]
)
def test_three_nn_interpolate_matches_reference(
    seed: int, batch: int, n: int, s: int, c: int
) -> None:
    xyz = _cloud(seed, batch, n)
    known = _cloud(seed + 100, batch, s)
    feats = torch.randn(
        batch, s, c, generator=torch.Generator().manual_seed(seed), dtype=torch.float64
    )
    out = three_nn_interpolate(xyz, known, feats)
    assert out.shape == (batch, n, c)
    torch.testing.assert_close(out, three_nn_interpolate_ref(xyz, known, feats))
    torch.testing.assert_close(out, three_nn_interpolate(xyz, known, feats, block_size=3))


def test_three_nn_interpolate_single_known_point_repeats() -> None:
    xyz = _cloud(15, 2, 9)
    feats = torch.randn(2, 1, 4, dtype=torch.float64)
    out = three_nn_interpolate(xyz, _cloud(16, 2, 1), feats)
    torch.testing.assert_close(out, feats.expand(2, 9, 4))


def test_three_nn_interpolate_at_known_points_returns_their_features() -> None:
    known = _cloud(17, 1, 12)
    feats = torch.randn(1, 12, 3, dtype=torch.float64)
    # the other two neighbours keep a weight of about 1e-8 / d², hence the tolerance
    torch.testing.assert_close(three_nn_interpolate(known, known, feats), feats, rtol=0, atol=1e-5)


def test_three_nn_distances_are_sorted_and_exact() -> None:
    xyz, known = _cloud(18, 2, 40), _cloud(19, 2, 15)
    d2, idx = three_nn(xyz, known)
    assert idx.shape == (2, 40, 3) and (d2[..., 1:] >= d2[..., :-1]).all()
    exact = ((gather(known, idx) - xyz.unsqueeze(2)) ** 2).sum(-1)
    torch.testing.assert_close(d2, exact)


def test_square_distance_and_shape_errors() -> None:
    a, b = _cloud(20, 2, 7), _cloud(21, 2, 5)
    torch.testing.assert_close(square_distance(a, b), torch.cdist(a, b) ** 2)
    with pytest.raises(ValueError, match="batch"):
        ball_query(0.2, 4, a, b[:1])
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        ball_query(0.2, 4, a[..., :2], b)
    with pytest.raises(ValueError, match="k must be"):
        knn(a, 8)
