"""PointNet++ (MSG, SSG) and DGCNN backbones: layout, exactness of the factorised layers,
shapes, gradients, eval-mode determinism and batch independence, device-agnosticism."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from xpoint.config import ModelConfig
from xpoint.errors import UsageError
from xpoint.models.dgcnn import DGCNN, EdgeConv
from xpoint.models.pointnet2 import (
    FeaturePropagation,
    PointNet2,
    PointwiseLayer,
    SetAbstraction,
    _BatchNormMaxPool,
    batch_norm_max_pool,
    max_pool,
    pool_then_activate,
    scale_channels,
)
from xpoint.models.registry import BACKBONES, available_backbones, create_backbone
from xpoint.ops import farthest_point_sample, gather, multi_ball_query

NAMES = ["pointnet2_msg", "pointnet2_ssg", "dgcnn"]


def _cloud(seed: int, batch: int, n: int, dtype: torch.dtype = torch.float32) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    direction = F.normalize(torch.randn(batch, n, 3, generator=g, dtype=dtype), dim=-1)
    return direction * torch.rand(batch, n, 1, generator=g, dtype=dtype) ** (1 / 3)


def _small(name: str, **kw) -> nn.Module:
    torch.manual_seed(0)
    return create_backbone(ModelConfig(backbone=name, width=0.25, feature_dim=24, **kw))


def _randomise_bn(model: nn.Module, seed: int = 0) -> None:
    """Non-trivial BN statistics and affine parameters, so eval-mode folding is exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm1d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(c, generator=g))  # negative scales included
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)


# ---------------------------------------------------------------- slow, explicit layouts


def _layer(layer: PointwiseLayer, x: Tensor) -> Tensor:
    y = layer.bn(layer.linear(x).reshape(-1, layer.out_channels)).view(*x.shape[:-1], -1)
    return F.relu(y) if layer.activation == "relu" else F.leaky_relu(y, 0.2)


def _naive_sa(sa: SetAbstraction, xyz: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
    new_xyz = gather(xyz, farthest_point_sample(xyz, sa.centres(xyz.shape[1])))
    pooled = []
    for branch, idx in zip(sa.branches, multi_ball_query(sa.radii, sa.nsamples, xyz, new_xyz)):
        grouped = torch.cat([gather(feats, idx), gather(xyz, idx) - new_xyz.unsqueeze(2)], -1)
        for layer in branch:
            grouped = _layer(layer, grouped)
        pooled.append(grouped.max(dim=2).values)
    return new_xyz, torch.cat(pooled, -1)


def _naive_fp(
    fp: FeaturePropagation, xyz: Tensor, coarse_xyz: Tensor | None, skip: Tensor, coarse: Tensor
) -> Tensor:
    if coarse_xyz is None:
        interp = coarse.expand(-1, xyz.shape[1], -1)
    else:
        d2 = torch.cdist(xyz, coarse_xyz) ** 2
        d2, idx = d2.topk(min(3, coarse_xyz.shape[1]), dim=-1, largest=False)
        w = 1.0 / (d2 + 1e-8)
        w = w / w.sum(-1, keepdim=True)
        interp = (gather(coarse, idx) * w.unsqueeze(-1)).sum(2)
    h = torch.cat([skip, interp], -1)
    for layer in fp.layers:
        h = _layer(layer, h)
    return h


def _naive_pointnet2(model: PointNet2, xyz: Tensor) -> Tensor:
    l1_xyz, l1 = _naive_sa(model.sa1, xyz, xyz)
    l2_xyz, l2 = _naive_sa(model.sa2, l1_xyz, l1)
    h = torch.cat([l2_xyz, l2], -1)
    for layer in model.sa3.layers:
        h = _layer(layer, h)
    l3 = h.max(dim=1, keepdim=True).values
    l2 = _naive_fp(model.fp3, l2_xyz, None, l2, l3)
    l1 = _naive_fp(model.fp2, l1_xyz, l2_xyz, l1, l2)
    return _naive_fp(model.fp1, xyz, l1_xyz, torch.cat([xyz, xyz], -1), l1)


def _graph_feature(x: Tensor, k: int) -> Tensor:
    """DGCNN's explicit edge tensor [x_j - x_i, x_i]: (B, N, k, 2C)."""
    idx = (-(torch.cdist(x, x) ** 2)).topk(k, dim=-1).indices
    centre = x.unsqueeze(2).expand(-1, -1, k, -1)
    return torch.cat([gather(x, idx) - centre, centre], -1)


def _naive_edge(edge: EdgeConv, x: Tensor, k: int) -> Tensor:
    h = _graph_feature(x, k)
    for layer in edge.layers:
        h = _layer(layer, h)
    return h.max(dim=2).values


def _naive_dgcnn(model: DGCNN, xyz: Tensor) -> Tensor:
    t = model.transform_net
    h = _layer(t.conv, _naive_edge(t.edge, xyz, model.k)).max(dim=1).values
    transform = t.transform(_layer(t.fc2, _layer(t.fc1, h))).view(-1, 3, 3)
    x0 = torch.bmm(xyz, transform)
    x1 = _naive_edge(model.edge1, x0, model.k)
    x2 = _naive_edge(model.edge2, x1, model.k)
    x3 = _naive_edge(model.edge3, x2, model.k)
    local = torch.cat([x1, x2, x3], -1)
    g = _layer(model.global_conv, local).max(dim=1, keepdim=True).values
    fused = torch.cat([g.expand(-1, xyz.shape[1], -1), local], -1)  # 1216 channels at width 1
    return _layer(model.output, _layer(model.fusion, fused))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("training", [True, False])
def test_factorised_layers_equal_the_explicit_layout(name: str, training: bool) -> None:
    model = _small(name).double()
    _randomise_bn(model)
    model.train(training)
    xyz = _cloud(1, 2, 128, torch.float64)
    naive = _naive_dgcnn if name == "dgcnn" else _naive_pointnet2
    with torch.no_grad():
        fast = model(xyz)
        slow = naive(model, xyz)
    torch.testing.assert_close(fast, slow, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- layout and registry


def test_msg_channel_counts_are_the_benchmarks() -> None:
    m = PointNet2("msg", 128, 1.0)
    assert [br[0].in_channels for br in m.sa1.branches] == [6, 6, 6]
    assert [[layer.out_channels for layer in br] for br in m.sa1.branches] == [
        [32, 32, 64],
        [64, 64, 128],
        [64, 96, 128],
    ]
    assert m.sa1.out_channels == 320 and m.sa1.radii == (0.1, 0.2, 0.4)
    assert m.sa1.nsamples == (32, 64, 128) and m.sa1.centres(2048) == 512
    assert [br[0].in_channels for br in m.sa2.branches] == [323, 323]
    assert [[layer.out_channels for layer in br] for br in m.sa2.branches] == [
        [128, 128, 256],
        [128, 196, 256],
    ]
    assert m.sa2.radii == (0.4, 0.8) and m.sa2.nsamples == (64, 128)
    assert m.sa2.centres(512) == 128
    assert [(la.in_channels, la.out_channels) for la in m.sa3.layers] == [
        (515, 256),
        (256, 512),
        (512, 1024),
    ]
    assert [(la.in_channels, la.out_channels) for la in m.fp3.layers] == [(1536, 256), (256, 256)]
    assert [(la.in_channels, la.out_channels) for la in m.fp2.layers] == [(576, 256), (256, 128)]
    assert [(la.in_channels, la.out_channels) for la in m.fp1.layers] == [(134, 128), (128, 128)]


def test_dgcnn_channel_counts_are_the_benchmarks() -> None:
    m = DGCNN(128, k=40)
    t = m.transform_net
    assert [(la.in_channels, la.out_channels) for la in t.edge.layers] == [(6, 64), (64, 128)]
    assert (t.conv.in_channels, t.conv.out_channels) == (128, 1024)
    assert (t.fc1.out_channels, t.fc2.out_channels, t.transform.out_features) == (512, 256, 9)
    assert [(la.in_channels, la.out_channels) for la in m.edge1.layers] == [(6, 64), (64, 64)]
    assert [(la.in_channels, la.out_channels) for la in m.edge2.layers] == [(128, 64), (64, 64)]
    assert [(la.in_channels, la.out_channels) for la in m.edge3.layers] == [(128, 64)]
    assert (m.global_conv.in_channels, m.global_conv.out_channels) == (192, 1024)
    assert (m.fusion.in_channels, m.fusion.out_channels) == (1216, 256)
    assert (m.output.in_channels, m.output.out_channels) == (256, 128)
    assert m.k == 40


def test_max_pool_matches_amax_with_a_sparse_exact_gradient() -> None:
    g = torch.Generator().manual_seed(9)
    x = torch.randn(2, 5, 7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    out = max_pool(x, 2)
    torch.testing.assert_close(out, x.amax(dim=2), rtol=0, atol=0)
    assert torch.autograd.gradcheck(lambda t: max_pool(t, 2), (x,))
    with torch.no_grad():
        torch.testing.assert_close(max_pool(x, 2), x.amax(dim=2), rtol=0, atol=0)
    flat = torch.randn(2, 9, 4, generator=g, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(max_pool(flat, 1), flat.amax(dim=1), rtol=0, atol=0)
    assert torch.autograd.gradcheck(lambda t: max_pool(t, 1), (flat,))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_max_pool_reduced_precision_gradient_is_exact(dtype: torch.dtype) -> None:
    """The 2-byte backward (an int16 scatter of the bits) routes each gradient to its argmax
    unchanged: the same values as amax's backward on the same tensor, with a non-contiguous
    incoming gradient too."""
    g = torch.Generator().manual_seed(3)
    # distinct values along K (amax splits the gradient between ties, the argmax does not)
    x = torch.rand(2, 6, 9, 5, generator=g).argsort(dim=2).to(dtype).requires_grad_(True)
    ref = x.detach().clone().requires_grad_(True)
    grad = torch.randn(2, 5, 6, generator=g).to(dtype).transpose(1, 2)  # (2, 6, 5), strided
    out = max_pool(x, 2)
    torch.testing.assert_close(out, ref.amax(dim=2), rtol=0, atol=0)
    out.backward(grad)
    ref.amax(dim=2).backward(grad)
    assert x.grad is not None and x.grad.dtype == dtype
    torch.testing.assert_close(x.grad, ref.grad, rtol=0, atol=0)


def _unfused_bn_pool(bn: torch.nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    return max_pool(bn(x.reshape(-1, x.shape[-1])).view(x.shape), 2)


@pytest.mark.parametrize("momentum", [0.1, None])
def test_batch_norm_max_pool_matches_the_unfused_layers_in_float64(momentum) -> None:
    """The fused BatchNorm + max's output, every gradient (input, weight, bias) and the running
    statistics equal BatchNorm then `max_pool` (float64 oracle)."""
    g = torch.Generator().manual_seed(5)
    x = (torch.randn(3, 4, 6, 5, generator=g, dtype=torch.float64) * 2 + 1).requires_grad_(True)
    ref_x = x.detach().clone().requires_grad_(True)
    bn = torch.nn.BatchNorm1d(5, momentum=momentum).double().train()
    with torch.no_grad():
        bn.weight.copy_(torch.randn(5, generator=g, dtype=torch.float64))  # negative scales too
        bn.bias.copy_(torch.randn(5, generator=g, dtype=torch.float64))
    ref_bn = copy.deepcopy(bn)
    grad = torch.randn(3, 4, 5, generator=g, dtype=torch.float64)
    for _ in range(2):  # twice: the running statistics and the counter advance alike
        out = batch_norm_max_pool(bn, x)
        ref = _unfused_bn_pool(ref_bn, ref_x)
        torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)
        out.backward(grad)
        ref.backward(grad)
    torch.testing.assert_close(x.grad, ref_x.grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(bn.weight.grad, ref_bn.weight.grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(bn.bias.grad, ref_bn.bias.grad, rtol=1e-10, atol=1e-12)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(bn, name), getattr(ref_bn, name), rtol=0, atol=1e-15)
    assert torch.autograd.gradcheck(
        lambda t, w, b: _BatchNormMaxPool.apply(t, w, b, None, None, 0.0, 1e-5),
        (x, bn.weight, bn.bias),
    )


def test_batch_norm_max_pool_in_bf16_stays_close_to_the_unfused_layers() -> None:
    """In bf16 (where `PointwiseLayer.pool` uses it) the fused layer pools the same bf16
    BatchNorm output, so the same argmax as BatchNorm then `max_pool` in bf16; its gradients
    are within bf16 rounding of theirs (its arithmetic is fp32 inside, rounded once)."""
    g = torch.Generator().manual_seed(6)
    x16 = (torch.randn(4, 16, 32, 24, generator=g) * 3 + 2).to(torch.bfloat16)
    grad16 = torch.randn(4, 16, 24, generator=g).to(torch.bfloat16)
    bn = torch.nn.BatchNorm1d(24).train()
    with torch.no_grad():
        bn.weight.copy_(torch.rand(24, generator=g) * 4 - 2)
    grads, outs = [], []
    for fused in (True, False):
        layer_bn = copy.deepcopy(bn)
        x = x16.clone().requires_grad_(True)
        out = batch_norm_max_pool(layer_bn, x) if fused else _unfused_bn_pool(layer_bn, x)
        assert out.dtype == torch.bfloat16
        out.backward(grad16)
        assert x.grad is not None and x.grad.dtype == torch.bfloat16
        outs.append(out.detach())
        grads.append((x.grad.double(), layer_bn.weight.grad.double(), layer_bn.bias.grad.double()))
    assert torch.equal(outs[0], outs[1])
    for a, b in zip(*grads):
        assert float((a - b).abs().max()) < 0.01 * float(b.abs().max())


def test_pointwise_pool_is_unchanged_in_fp32_and_eval() -> None:
    """fp32 training and eval take the unfused path, bit for bit."""
    torch.manual_seed(0)
    layer = PointwiseLayer(6, 8)
    x = torch.randn(2, 5, 7, 6)
    for train in (True, False):
        layer.train(train)
        a = copy.deepcopy(layer)
        b = copy.deepcopy(layer)
        out = a.pool(a.linear(x) if train else F.linear(x, *a.affine()), 2)
        ref = pool_then_activate(
            b, b.finish(b.linear(x) if train else F.linear(x, *b.affine()), False), 2
        )
        assert torch.equal(out, ref)


def test_scale_channels() -> None:
    assert scale_channels(196, 1.0) == 196
    assert scale_channels(196, 0.5) == 96
    assert scale_channels(32, 0.1) == 8
    assert scale_channels(64, 1.5) == 96
    with pytest.raises(ValueError):
        scale_channels(64, 0.0)


def test_registry() -> None:
    assert set(NAMES) <= set(available_backbones())
    assert set(NAMES) <= set(BACKBONES)
    with pytest.raises(UsageError, match="pointnet2_msg"):
        create_backbone(ModelConfig(backbone="no_such_net"))
    m = create_backbone(ModelConfig(backbone="dgcnn", knn=40, feature_dim=64, width=0.5))
    assert isinstance(m, DGCNN) and m.k == 40 and m.out_dim == 64


# ---------------------------------------------------------------- behaviour


@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_gradients_reach_every_parameter(name: str) -> None:
    model = _small(name).train()
    if isinstance(model, DGCNN):  # its transform starts at zero weights, which stops gradients
        nn.init.normal_(model.transform_net.transform.weight, std=0.01)
    xyz = _cloud(2, 2, 256).requires_grad_(True)
    out = model(xyz)
    assert out.shape == (2, 256, 24) and model.out_dim == 24
    assert torch.isfinite(out).all()
    (out * torch.randn_like(out)).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing
    zero = [n for n, p in model.named_parameters() if not p.grad.abs().sum() > 0]
    assert not zero, zero
    assert xyz.grad is not None and torch.isfinite(xyz.grad).all()


@pytest.mark.parametrize("name", NAMES)
def test_eval_is_deterministic_and_batch_independent(name: str) -> None:
    model = _small(name).double()
    _randomise_bn(model, seed=3)
    model.eval()
    xyz = _cloud(4, 3, 128, torch.float64)
    with torch.no_grad():
        batched = model(xyz)
        again = model(xyz)
        alone = torch.cat([model(xyz[i : i + 1]) for i in range(3)])
        swapped = model(xyz[[2, 0, 1]])
    assert torch.equal(batched, again)
    torch.testing.assert_close(alone, batched, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(swapped, batched[[2, 0, 1]], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_small_and_odd_point_counts(name: str) -> None:
    model = _small(name).eval()
    with torch.no_grad():
        for n in (64, 300):
            assert model(_cloud(5, 1, n)).shape == (1, n, 24)


def test_dgcnn_k40_and_batch_one_training_is_refused() -> None:
    model = _small("dgcnn", knn=40).train()
    assert model(_cloud(6, 2, 128)).shape == (2, 128, 24)
    with pytest.raises(ValueError, match="at least 2 shapes"):
        model(_cloud(6, 1, 128))


def test_bad_input_shape_is_refused() -> None:
    model = _small("pointnet2_ssg")
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        model(torch.zeros(2, 100, 6))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("training", [True, False])
def test_runs_on_the_meta_device(name: str, training: bool) -> None:
    """Every tensor is created on the input's device: a CPU tensor made by mistake would
    meet the meta tensors and fail, as it would on CUDA."""
    model = _small(name).to("meta").train(training)
    out = model(torch.empty(2, 256, 3, device="meta"))
    assert out.device.type == "meta" and out.shape == (2, 256, 24)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", NAMES)
def test_cuda_matches_cpu(name: str) -> None:
    model = _small(name).double().eval()
    _randomise_bn(model)
    xyz = _cloud(7, 2, 256, torch.float64)
    with torch.no_grad():
        cpu = model(xyz)
        gpu = model.cuda()(xyz.cuda()).cpu()
    torch.testing.assert_close(gpu, cpu, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("name", NAMES)
def test_real_layout_at_2048_points(name: str) -> None:
    torch.manual_seed(0)
    model = create_backbone(ModelConfig(backbone=name, width=1.0, feature_dim=128)).eval()
    with torch.no_grad():
        out = model(_cloud(8, 1, 2048))
    assert out.shape == (1, 2048, 128) and torch.isfinite(out).all()
