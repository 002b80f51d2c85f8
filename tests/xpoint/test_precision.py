"""Mixed precision: only the backbone autocasts; prototypes, losses, neighbour search stay fp32."""

from __future__ import annotations

import pytest
import torch

from xpoint.errors import UsageError
from xpoint.models import build_model
from xpoint.ops.sampling import knn, square_distance
from xpoint.precision import grad_scaler, optimizer_step, set_precision
from xpoint.testing import tiny_config


def _model(precision: str, backbone: str = "tiny"):
    torch.manual_seed(0)
    cfg = tiny_config(model={"backbone": backbone, "width": 0.25})
    return set_precision(build_model(cfg.model), precision), cfg


def _xyz(n: int = 64) -> torch.Tensor:
    return torch.nn.functional.normalize(
        torch.randn(2, n, 3, generator=torch.Generator().manual_seed(1)), dim=-1
    )


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_backbone_runs_reduced_and_the_rest_fp32(precision: str) -> None:
    model, _ = _model(precision)
    seen = []
    model.backbone.out.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    out = model(_xyz())
    assert seen == [{"bf16": torch.bfloat16, "fp16": torch.float16}[precision]]
    for tensor in (out.features, out.activations, out.cosine, out.log_density, out.logits):
        assert tensor.dtype == torch.float32


def test_fp32_is_the_default_and_unchanged() -> None:
    model, _ = _model("fp32")
    plain, _ = _model("fp32")
    del plain.precision  # the class default
    assert model(_xyz()).logits.equal(plain(_xyz()).logits)


def test_prototypes_stay_fp32_under_an_outer_autocast() -> None:
    model, _ = _model("fp32")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(_xyz())
    assert out.activations.dtype == torch.float32 and out.logits.dtype == torch.float32


def test_bf16_outputs_stay_close_to_fp32() -> None:
    fp32, _ = _model("fp32", "pointnet2_ssg")
    bf16, _ = _model("bf16", "pointnet2_ssg")
    fp32.eval(), bf16.eval()
    with torch.no_grad():
        a = fp32.affordance_probabilities(fp32(_xyz(128)).logits)
        b = bf16.affordance_probabilities(bf16(_xyz(128)).logits)
    assert float((a - b).abs().max()) < 0.05


def test_neighbour_searches_are_fp32_under_autocast() -> None:
    x = torch.randn(2, 50, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        d = square_distance(x, x)
        idx = knn(x, 8)
    assert d.dtype == torch.float32
    torch.testing.assert_close(d, square_distance(x, x))
    assert torch.equal(idx, knn(x, 8))


def test_fp16_training_step_uses_the_grad_scaler() -> None:
    assert not grad_scaler("bf16", "cpu").is_enabled()
    scaler = grad_scaler("fp16", "cpu")
    assert scaler.is_enabled()
    model, _ = _model("fp16")
    before = [p.detach().clone() for p in model.parameters()]
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(20):  # steps whose fp16 gradients overflow are skipped and the scale halves
        opt.zero_grad()
        loss = model(_xyz()).logits.square().mean()
        optimizer_step(loss, opt, model.parameters(), scaler, grad_clip=1.0)
    changed = [not torch.equal(a, p) for a, p in zip(before, model.parameters())]
    assert any(changed) and all(bool(torch.isfinite(p).all()) for p in model.parameters())


def test_unknown_precision_is_refused() -> None:
    model, _ = _model("fp32")
    with pytest.raises(UsageError, match="--precision 'fp8'"):
        set_precision(model, "fp8")


@pytest.mark.slow
def test_train_in_bf16_records_it_and_resume_keeps_it(tmp_path) -> None:
    from xpoint.checkpoint import load_checkpoint
    from xpoint.testing import make_synthetic_split
    from xpoint.train import train

    data = make_synthetic_split(tmp_path, n_train=8, n_val=4, num_points=64)
    cfg = tiny_config(data={"num_points": 64}, train={"epochs": 2})
    stop = {"n": 0}

    def interrupt(record: dict) -> None:
        stop["n"] += 1
        if stop["n"] == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, tmp_path / "run", progress=False, precision="bf16", callback=interrupt)
    summary = train(cfg, data, tmp_path / "run", progress=False, resume=True)
    assert summary["epochs_done"] == 2
    prov = load_checkpoint(tmp_path / "run" / "last.pt")["provenance"]
    assert prov["precision"] == "bf16"


@pytest.mark.parametrize("backbone", ["pointnet2_msg", "dgcnn"])
def test_bf16_fused_pooling_gradients_match_the_unfused_bf16_layers(backbone, monkeypatch) -> None:
    """A bf16 training step with the fused BatchNorm + max pool gives the gradients of the same
    step through BatchNorm then `max_pool` (the path before the fusion) to within bf16 rounding:
    per parameter tensor, cosine > 0.999. (Against fp32 a bf16 step of this tiny model differs
    far more, before and after the fusion alike: bf16 itself.)"""
    import xpoint.models.pointnet2 as pointnet2

    def unfused(bn, x):
        return pointnet2.max_pool(bn(x.reshape(-1, x.shape[-1])).view(x.shape), 2)

    fused_layer, calls = pointnet2.batch_norm_max_pool, []

    def spy(bn, x):
        calls.append(x.dtype)
        return fused_layer(bn, x)

    grads = []
    for fused in (True, False):
        monkeypatch.setattr(pointnet2, "batch_norm_max_pool", spy if fused else unfused)
        torch.manual_seed(0)
        cfg = tiny_config(model={"backbone": backbone, "width": 0.25, "knn": 8})
        model = set_precision(build_model(cfg.model), "bf16").train()
        out = model(_xyz(128))
        (out.features.square().mean() + out.logits.logsumexp(-1).mean()).backward()
        grads.append(
            {n: p.grad.double() for n, p in model.named_parameters() if p.grad is not None}
        )
    assert calls and set(calls) == {torch.bfloat16}  # the fused layer ran, in bf16
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[1].items():
        if float(g.norm()) > 0:
            cos = torch.nn.functional.cosine_similarity(
                grads[0][name].flatten(), g.flatten(), dim=0
            )
            assert float(cos) > 0.999, name
