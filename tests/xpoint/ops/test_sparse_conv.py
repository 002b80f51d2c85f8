"""The submanifold sparse convolution against the dense-Conv3d oracle (and spconv when present)."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from xpoint.ops.reference import submanifold_conv3d_ref
from xpoint.ops.sparse_conv import (
    SubMConv3d,
    _ReducedSubmanifoldConv,
    build_neighbours,
    kernel_offsets,
    submanifold_conv3d,
)


def _sparse_grid(seed: int, batch: int, extent: int, density: float) -> torch.Tensor:
    """(V, 4) distinct random active sites (batch, x, y, z), shuffled, with negative coords."""
    g = torch.Generator().manual_seed(seed)
    occupied = torch.rand(batch, extent, extent, extent, generator=g) < density
    coords = occupied.nonzero()
    coords[:, 1:] -= extent // 2
    return coords[torch.randperm(len(coords), generator=g)]


def _neighbour_ref(coords: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """The neighbour table by a dict lookup per site and offset."""
    site = {tuple(c): i for i, c in enumerate(coords.tolist())}
    offsets = kernel_offsets(kernel_size).tolist()
    table = torch.full((len(offsets), len(coords)), -1, dtype=torch.long)
    for v, (b, x, y, z) in enumerate(coords.tolist()):
        for o, (dx, dy, dz) in enumerate(offsets):
            table[o, v] = site.get((b, x + dx, y + dy, z + dz), -1)
    return table


def test_kernel_offsets_order() -> None:
    offsets = kernel_offsets(3)
    assert offsets.shape == (27, 3)
    assert offsets[0].tolist() == [-1, -1, -1]
    assert offsets[1].tolist() == [-1, -1, 0]  # z fastest
    assert offsets[13].tolist() == [0, 0, 0]  # the centre
    assert offsets[3].tolist() == [-1, 0, -1]
    assert offsets[9].tolist() == [0, -1, -1]  # x slowest
    with pytest.raises(ValueError, match="odd"):
        kernel_offsets(4)


@pytest.mark.parametrize(("seed", "kernel_size"), [(0, 3), (1, 3), (2, 5)])
def test_neighbour_table_matches_dict_lookup(seed: int, kernel_size: int) -> None:
    coords = _sparse_grid(seed, batch=2, extent=7, density=0.3)
    assert torch.equal(build_neighbours(coords, kernel_size), _neighbour_ref(coords, kernel_size))


def test_neighbour_table_refuses_duplicates_and_bad_shapes() -> None:
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]])
    with pytest.raises(ValueError, match="duplicate"):
        build_neighbours(coords)
    with pytest.raises(ValueError, match=r"\(V, 4\)"):
        build_neighbours(torch.zeros(3, 3, dtype=torch.long))


@pytest.mark.parametrize(
    ("seed", "batch", "extent", "density", "c_in", "c_out", "kernel_size"),
    [
        (0, 1, 6, 0.2, 3, 5, 3),
        (1, 3, 8, 0.1, 4, 6, 3),
        (2, 2, 5, 0.6, 2, 3, 3),
        (3, 2, 6, 0.3, 3, 2, 5),
    ],
)
def test_forward_and_gradients_match_dense_oracle(
    seed: int, batch: int, extent: int, density: float, c_in: int, c_out: int, kernel_size: int
) -> None:
    g = torch.Generator().manual_seed(100 + seed)
    coords = _sparse_grid(seed, batch, extent, density)
    k = kernel_size**3
    feats = torch.randn(len(coords), c_in, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(k, c_in, c_out, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(c_out, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(len(coords), c_out, generator=g, dtype=torch.float64)

    fast = submanifold_conv3d(feats, build_neighbours(coords, kernel_size), weight, bias)
    grads_fast = torch.autograd.grad((fast * upstream).sum(), (feats, weight, bias))
    slow = submanifold_conv3d_ref(coords, feats, weight, bias)
    grads_slow = torch.autograd.grad((slow * upstream).sum(), (feats, weight, bias))

    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=0)
    for a, b in zip(grads_fast, grads_slow):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_float32_forward_matches_oracle_to_1e5() -> None:
    coords = _sparse_grid(7, batch=2, extent=10, density=0.15)
    layer = SubMConv3d(8, 16, kernel_size=3)
    feats = torch.randn(len(coords), 8)
    out = layer(feats, build_neighbours(coords))
    ref = submanifold_conv3d_ref(coords, feats.double(), layer.weight.double(), layer.bias.double())
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


def test_gradcheck_small_grid() -> None:
    coords = _sparse_grid(4, batch=1, extent=4, density=0.4)
    table = build_neighbours(coords)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(len(coords), 2, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(27, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: submanifold_conv3d(f, table, w), (feats, weight))


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
def test_scatter_free_backward_matches_the_dense_oracle_in_float64(
    kernel_size: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The reduced-precision path's backward (the input gradient as a convolution of the output
    gradient with the flipped, transposed weight through the same table), run in float64: the
    oracle's output and gradients, also with one site per chunk."""
    coords = _sparse_grid(11, batch=2, extent=6, density=0.35)
    g = torch.Generator().manual_seed(12)
    k = kernel_size**3
    feats = torch.randn(len(coords), 3, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(k, 3, 4, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(len(coords), 4, generator=g, dtype=torch.float64)
    table = build_neighbours(coords, kernel_size)
    index = torch.where(table < 0, len(coords), table).t()
    slow = submanifold_conv3d_ref(coords, feats, weight, None)
    grads_slow = torch.autograd.grad((slow * upstream).sum(), (feats, weight))
    for elements in (None, 1):
        if elements is not None:
            monkeypatch.setattr("xpoint.ops.sparse_conv._GATHER_ELEMENTS", elements)
        fast = _ReducedSubmanifoldConv.apply(feats, index, weight, torch.float64)
        grads_fast = torch.autograd.grad((fast * upstream).sum(), (feats, weight))
        torch.testing.assert_close(fast, slow, atol=1e-10, rtol=0)
        for a, b in zip(grads_fast, grads_slow):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    assert torch.autograd.gradcheck(
        lambda f, w: _ReducedSubmanifoldConv.apply(f, index, w, torch.float64), (feats, weight)
    )


def test_bf16_autocast_training_path_stays_close(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under bf16 autocast with gradients the layer takes the scatter-free path: bf16 output and
    input gradient, fp32 weight gradient, all within bf16 rounding of the fp32 layer's; without
    gradients, or in fp32, the plain path (unchanged)."""
    import xpoint.ops.sparse_conv as sparse_conv

    calls = []
    original = sparse_conv._ReducedSubmanifoldConv.apply
    monkeypatch.setattr(
        sparse_conv._ReducedSubmanifoldConv,
        "apply",
        lambda *a: calls.append(a[3]) or original(*a),
    )
    coords = _sparse_grid(13, batch=2, extent=8, density=0.3)
    table = build_neighbours(coords)
    torch.manual_seed(0)
    layer = SubMConv3d(8, 16)
    g = torch.Generator().manual_seed(14)
    x = torch.randn(len(coords), 8, generator=g)
    upstream = torch.randn(len(coords), 16, generator=g)
    ref_x = x.clone().requires_grad_(True)
    ref = layer(ref_x, table)
    (ref * upstream).sum().backward()
    ref_w = layer.weight.grad.clone()
    layer.weight.grad = None
    assert calls == []
    low_x = x.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(low_x, table)
        with torch.no_grad():
            layer(x, table)
    assert calls == [torch.bfloat16] and out.dtype == torch.bfloat16
    (out.float() * upstream).sum().backward()
    assert low_x.grad is not None and layer.weight.grad is not None
    assert layer.weight.grad.dtype == torch.float32
    for a, b in ((out.detach().float(), ref.detach()), (low_x.grad, ref_x.grad)):
        assert float((a - b).abs().max()) < 0.02 * float(b.abs().max())
    assert float((layer.weight.grad - ref_w).abs().max()) < 0.02 * float(ref_w.abs().max())


def test_isolated_site_sees_only_itself_and_chunks_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    coords = torch.tensor([[0, 0, 0, 0], [0, 5, 5, 5], [0, 5, 5, 6], [1, 0, 0, 0]])
    layer = SubMConv3d(3, 4, bias=False)
    feats = torch.randn(4, 3)
    table = build_neighbours(coords)
    out = layer(feats, table)
    centre = layer.weight[13]
    torch.testing.assert_close(out[0], feats[0] @ centre)
    torch.testing.assert_close(out[3], feats[3] @ centre)  # same xyz, other batch: no mixing
    monkeypatch.setattr("xpoint.ops.sparse_conv._GATHER_ELEMENTS", 1)  # one site per chunk
    torch.testing.assert_close(layer(feats, table), out)


def test_empty_grid() -> None:
    table = build_neighbours(torch.zeros(0, 4, dtype=torch.long))
    assert table.shape == (27, 0)
    assert SubMConv3d(3, 4)(torch.zeros(0, 3), table).shape == (0, 4)


@pytest.mark.skipif(importlib.util.find_spec("spconv") is None, reason="spconv not installed")
def test_matches_spconv_cpu_forward() -> None:
    spconv = pytest.importorskip("spconv.pytorch")
    torch.manual_seed(0)  # features and weights independent of the tests that ran before
    coords = _sparse_grid(11, batch=2, extent=12, density=0.1)
    coords[:, 1:] -= coords[:, 1:].amin(0)  # spconv wants non-negative indices
    feats = torch.randn(len(coords), 4)
    layer = SubMConv3d(4, 6, bias=True)
    conv = spconv.SubMConv3d(4, 6, 3, bias=True, algo=spconv.ConvAlgo.Native)
    with torch.no_grad():
        # spconv 2.x stores (C_out, kx, ky, kz, C_in)
        conv.weight.copy_(layer.weight.reshape(3, 3, 3, 4, 6).permute(4, 0, 1, 2, 3))
        conv.bias.copy_(layer.bias)
    shape = (coords[:, 1:].amax(0) + 1).tolist()
    tensor = spconv.SparseConvTensor(feats, coords.int(), shape, batch_size=2)
    with torch.no_grad():
        theirs = conv(tensor).features
        ours = layer(feats, build_neighbours(coords))
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    coords = _sparse_grid(5, batch=2, extent=9, density=0.2)
    layer = SubMConv3d(4, 5)
    feats = torch.randn(len(coords), 4, requires_grad=True)
    out = layer(feats, build_neighbours(coords))
    out.square().sum().backward()
    gpu = SubMConv3d(4, 5).cuda()
    gpu.load_state_dict(layer.state_dict())
    feats_gpu = feats.detach().cuda().requires_grad_()
    out_gpu = gpu(feats_gpu, build_neighbours(coords.cuda()))
    out_gpu.square().sum().backward()
    torch.testing.assert_close(out_gpu.cpu(), out, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(feats_gpu.grad.cpu(), feats.grad, atol=1e-4, rtol=1e-4)
