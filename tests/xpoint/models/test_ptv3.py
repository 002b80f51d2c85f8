"""PointTransformerV3: grid sampling, pooling, patches, attention, and the backbone contract."""

from __future__ import annotations

import pytest
import torch

from xpoint.config import ModelConfig, PTv3Config, resolve_config
from xpoint.models import build_model, create_backbone
from xpoint.models.ptv3 import (
    PTv3,
    SerializedAttention,
    SerializedPooling,
    grid_sample,
    patch_padding,
    reduced_precision_attention,
)
from xpoint.ops.serialization import ORDERS

SMALL = PTv3Config(
    grid_size=0.25,
    enc_depths=[1, 2, 1],
    enc_channels=[8, 16, 16],
    enc_heads=[1, 2, 2],
    enc_patch_size=16,
    dec_depths=[1, 1],
    dec_channels=[8, 16],
    dec_heads=[1, 2],
    dec_patch_size=16,
    drop_path=0.2,
    embed_kernel=3,
)


def _shapes(seed: int, batch: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(batch, n, 3, generator=g)
    return pts / pts.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True)


def _model(seed: int = 0, cfg: PTv3Config = SMALL, out_dim: int = 12) -> PTv3:
    torch.manual_seed(seed)
    return PTv3(out_dim, cfg)


def test_grid_sample_matches_a_per_point_dictionary() -> None:
    xyz = _shapes(0, 2, 200)
    points, inverse = grid_sample(xyz, 0.3, ORDERS, shuffle=False)
    voxels: dict[tuple[int, ...], list[int]] = {}
    for b in range(2):
        cells = torch.floor(xyz[b] / 0.3).long()
        cells -= cells.amin(0)
        for i, cell in enumerate(cells.tolist()):
            voxels.setdefault((b, *cell), []).append(b * 200 + i)
    assert len(voxels) == len(points.batch) == sum(points.counts)
    flat = xyz.reshape(-1, 3)
    for (b, *cell), members in voxels.items():
        v = int(inverse[members[0]])
        assert bool((inverse[members] == v).all())
        assert points.batch[v] == b and points.grid[v].tolist() == cell
        torch.testing.assert_close(points.coord[v], flat[members].mean(0))
    for o in range(len(ORDERS)):  # order and inverse are inverse permutations, shapes contiguous
        order = points.order[o]
        assert torch.equal(points.inverse[o][order], torch.arange(len(order)))
        assert bool((points.batch[order].diff() >= 0).all())


def test_pooling_merges_exactly_the_half_resolution_cells() -> None:
    xyz = _shapes(1, 3, 300)
    points, _ = grid_sample(xyz, 0.1, ORDERS, shuffle=False)
    points.feat = torch.randn(len(points.batch), 4)
    pool = SerializedPooling(4, 5, shuffle_orders=False).eval()
    coarse, cluster = pool(points)
    parent = {}
    for v, (b, cell) in enumerate(zip(points.batch.tolist(), (points.grid >> 1).tolist())):
        parent.setdefault((b, *cell), []).append(v)
    assert len(parent) == len(coarse.batch)
    proj = pool.proj(points.feat)
    for (b, *cell), members in parent.items():
        c = int(cluster[members[0]])
        assert bool((cluster[members] == c).all())
        assert coarse.batch[c] == b and coarse.grid[c].tolist() == cell
        expected = torch.nn.functional.gelu(pool.norm(proj[members].amax(0, keepdim=True)))
        torch.testing.assert_close(coarse.feat[c], expected[0])
    assert coarse.counts == torch.bincount(coarse.batch, minlength=3).tolist()


def test_patch_padding_repeats_the_voxels_before_the_last_patch() -> None:
    pad, unpad, groups = patch_padding([10, 3, 8], patch=4, device=torch.device("cpu"))
    # shape 0: patches [0..3] [4..7] [8, 9, 6, 7]; shape 1 (3 < 4): one patch of 3; shape 2: 2x4
    assert pad.tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 6, 7, 10, 11, 12, *range(13, 21)]
    assert unpad.tolist() == [*range(10), 12, 13, 14, *range(15, 23)]
    assert groups == [(0, 12, 4), (12, 15, 3), (15, 23, 4)]


def test_attention_matches_a_per_patch_loop() -> None:
    xyz = _shapes(2, 2, 150)
    points, _ = grid_sample(xyz, 0.2, ORDERS, shuffle=False)
    v = len(points.batch)
    feat = torch.randn(v, 8, dtype=torch.float64)
    attn = SerializedAttention(8, 2, patch_size=7, order_index=2).double().eval()
    out = attn(feat, points)
    qkv = attn.qkv(feat)
    expected = torch.zeros_like(feat)
    order = points.order[2]
    start = 0
    for n in points.counts:
        seq = order[start : start + n].tolist()
        k = min(7, n)
        for p in range(0, n, k):  # the last patch is completed with the voxels before it
            members = seq[p : p + k] if p + k <= n else seq[n - k : n]
            q, key, val = qkv[members].reshape(len(members), 3, 2, 4).unbind(1)
            weights = torch.softmax(torch.einsum("ihc,jhc->hij", q, key) / 2.0, dim=-1)
            res = torch.einsum("hij,jhc->ihc", weights, val).reshape(len(members), 8)
            for row, voxel in enumerate(members):
                if p + k > n and row < k - (n - p):
                    continue  # a padded duplicate: its own patch already wrote it
                expected[voxel] = res[row]
        start += n
    torch.testing.assert_close(out, attn.proj(expected))


def test_reduced_precision_attention_is_sdpa() -> None:
    """The explicit-products attention against SDPA in float64 (the same function), and in bf16
    within bf16's rounding of its forward and its gradients."""
    g = torch.Generator().manual_seed(4)
    q, k, v = (torch.randn(5, 2, 16, 8, generator=g, dtype=torch.float64) for _ in range(3))
    leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
    ref_leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
    out = reduced_precision_attention(*leaves)
    ref = torch.nn.functional.scaled_dot_product_attention(*ref_leaves)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    grad = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    out.backward(grad)
    ref.backward(grad)
    for a, b in zip(leaves, ref_leaves):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-10)
    low = [t.to(torch.bfloat16).requires_grad_(True) for t in (q, k, v)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out16 = reduced_precision_attention(*low)
    assert out16.dtype == torch.bfloat16
    out16.backward(grad.to(torch.bfloat16))
    err = float((out16.detach().double() - ref.detach()).abs().max())
    assert err < 0.03 * float(ref.detach().abs().max())
    for a, b in zip(low, ref_leaves):
        assert a.grad is not None and a.grad.dtype == torch.bfloat16
        err = float((a.grad.double() - b.grad).abs().max())
        assert err < 0.05 * float(b.grad.abs().max())


def test_attention_trains_with_explicit_products_under_bf16(monkeypatch) -> None:
    """Under bf16 autocast with gradients, attention runs `reduced_precision_attention`; without
    gradients (and in fp32) the fused SDPA as before."""
    import xpoint.models.ptv3 as ptv3_module

    calls: list[torch.dtype] = []

    def spy(q, k, v, dropout_p=0.0):
        calls.append(q.dtype)
        return reduced_precision_attention(q, k, v, dropout_p)

    monkeypatch.setattr(ptv3_module, "reduced_precision_attention", spy)
    model = _model().train()
    xyz = _shapes(3, 2, 120)
    model(xyz)
    assert calls == []  # fp32: SDPA
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(xyz)
        with torch.no_grad():
            model(xyz)
    n = len(calls)
    assert n > 0 and set(calls) == {torch.bfloat16}
    out.float().square().mean().backward()
    assert len(calls) == n


def test_forward_shape_gradients_reach_every_parameter() -> None:
    model = _model().train()
    out = model(_shapes(3, 3, 256))
    assert out.shape == (3, 256, 12)
    out.square().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert not missing


def test_eval_is_deterministic_and_batch_independent() -> None:
    model = _model().eval()
    xyz = _shapes(4, 3, 256)
    with torch.no_grad():
        together = model(xyz)
        again = model(xyz)
        alone = torch.cat([model(xyz[i : i + 1]) for i in range(3)])
    assert torch.equal(together, again)
    torch.testing.assert_close(together, alone, atol=1e-5, rtol=1e-5)


def test_training_forward_is_reproducible_under_a_seed() -> None:
    model = _model().train()
    xyz = _shapes(5, 2, 200)
    torch.manual_seed(3)
    a = model(xyz)
    torch.manual_seed(3)
    b = model(xyz)
    assert torch.equal(a, b)


def test_map_back_every_point_and_permutation_equivariance() -> None:
    model = _model().eval()
    xyz = _shapes(6, 2, 200)
    xyz[:, 1] = xyz[:, 0]  # a duplicated point shares its voxel, so its feature
    perm = torch.randperm(200)
    with torch.no_grad():
        out = model(xyz)
        out_perm = model(xyz[:, perm])
    torch.testing.assert_close(out[:, 0], out[:, 1])
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=1e-5)


def test_registry_presets_and_xpointnet() -> None:
    small = resolve_config("ptv3-cpu-small")
    model = build_model(small.model).train()
    logits = model(_shapes(7, 2, small.data.num_points)).logits
    assert logits.shape == (2, small.data.num_points, 19)
    paper = resolve_config("ptv3")
    assert paper.model.backbone == "ptv3"
    assert paper.model.ptv3.enc_channels == [32, 64, 128, 256, 512]
    assert paper.model.ptv3.enc_patch_size == 1024
    backbone = create_backbone(ModelConfig(backbone="ptv3", feature_dim=128))
    assert sum(p.numel() for p in backbone.parameters()) > 40_000_000  # PTv3's ~46M
    assert backbone.out_dim == 128


def test_bad_layouts_are_refused() -> None:
    with pytest.raises(ValueError, match="one entry per stage"):
        PTv3(8, PTv3Config(enc_depths=[1, 1], enc_channels=[8], enc_heads=[1]))
    with pytest.raises(ValueError, match="orders"):
        PTv3(8, PTv3Config(orders=["peano"]))
    with pytest.raises(ValueError, match="divisible"):
        SerializedAttention(10, 3, 4, 0)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        _model()(torch.zeros(2, 5))


def test_single_point_and_tiny_shapes() -> None:
    model = _model().eval()
    with torch.no_grad():
        assert model(torch.zeros(2, 1, 3)).shape == (2, 1, 12)
        assert model(_shapes(8, 1, 5)).shape == (1, 5, 12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    model = _model().eval()
    xyz = _shapes(9, 2, 256)
    with torch.no_grad():
        cpu = model(xyz)
        gpu = model.cuda()(xyz.cuda()).cpu()
    torch.testing.assert_close(gpu, cpu, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_forward_and_backward(dtype: torch.dtype) -> None:
    model = _model().train()
    xyz = _shapes(10, 2, 200)
    with torch.autocast("cpu", dtype=dtype):
        out = model(xyz)
    assert out.dtype == dtype  # the output Linear ran in the autocast dtype
    out.float().square().mean().backward()
    assert all(
        p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in model.parameters()
    )
    with torch.no_grad():
        reference = _model().eval()(xyz)
        with torch.autocast("cpu", dtype=dtype):
            reduced = _model().eval()(xyz).float()
    assert float((reduced - reference).abs().max()) < 0.1 * float(reference.abs().max())


def test_builds_on_the_meta_device() -> None:
    """The checkpoint loader sizes a config's backbone on meta before allocating it."""
    with torch.device("meta"):
        backbone = create_backbone(ModelConfig(backbone="ptv3", feature_dim=16))
    assert sum(t.numel() for t in backbone.state_dict().values()) > 40_000_000
