"""CUDA smoke tests (skipped without CUDA): ptv3, mixed precision, DDP with nccl on one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_ptv3_trains_a_step_on_cuda(precision: str) -> None:
    from xpoint.config import resolve_config
    from xpoint.losses import total_loss
    from xpoint.models import build_model
    from xpoint.precision import grad_scaler, optimizer_step, set_precision

    cfg = resolve_config("ptv3-cpu-small")
    torch.manual_seed(0)
    model = set_precision(build_model(cfg.model).cuda(), precision)
    xyz = torch.nn.functional.normalize(torch.randn(4, 512, 3, device="cuda"), dim=-1)
    labels = (torch.rand(4, 512, 18, device="cuda") > 0.8).float()
    optimizer = torch.optim.AdamW(model.parameters())
    scaler = grad_scaler(precision, "cuda")
    for _ in range(3):
        optimizer.zero_grad()
        out = model(xyz)
        assert out.activations.dtype == torch.float32
        loss = total_loss(out, labels, model, cfg.loss)["loss"]
        assert torch.isfinite(loss)
        optimizer_step(loss, optimizer, model.parameters(), scaler, 1.0)
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())


def test_ddp_nccl_single_process_training(tmp_path: Path) -> None:
    from xpoint.config import dump_yaml
    from xpoint.testing import make_synthetic_split, tiny_config

    data = make_synthetic_split(tmp_path, n_train=8, n_val=4, num_points=128)
    config = tmp_path / "c.yaml"
    config.write_text(dump_yaml(tiny_config(model={"backbone": "ptv3"}, train={"epochs": 1})))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=1",
        "-m",
        "xpoint",
        "train",
        "--data",
        str(data),
        "--config",
        str(config),
        "--out",
        str(tmp_path / "run"),
        "--device",
        "cuda",
        "--precision",
        "bf16",
        "--sync-bn",
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["epochs_done"] == 1
    from xpoint.checkpoint import load_checkpoint

    prov = load_checkpoint(tmp_path / "run" / "best.pt")["provenance"]
    assert prov["world_size"] == 1 and prov["precision"] == "bf16"
    assert prov["device"].startswith("cuda")
