"""The checkpoint loader sizes backbones on the meta device; that must not import torch's
compiler (`torch._dynamo`, seconds of start-up for every command that loads a model)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from xpoint.ops.sparse_conv import SubMConv3d

_SCRIPT = """
import sys, torch
from xpoint.config import resolve_config
from xpoint.models.xpointnet import create_backbone
for backbone in ("pointnet2_ssg", "pointnet2_msg", "dgcnn", "ptv3"):
    cfg = resolve_config("cpu-small", overrides=[f"model.backbone={backbone}"])
    with torch.device("meta"):
        create_backbone(cfg.model)
    assert "torch._dynamo" not in sys.modules, backbone
print("ok")
"""


def test_sizing_backbones_on_meta_imports_no_compiler() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_off_meta_the_initial_values_are_still_set() -> None:
    import torch

    from xpoint.models.dgcnn import _TransformNet

    torch.manual_seed(0)
    net = _TransformNet(0.25)
    assert torch.equal(net.transform.bias, torch.eye(3).flatten())
    conv = SubMConv3d(4, 8, 3)
    bound = 1.0 / (27 * 4) ** 0.5
    assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.5 * bound
    with pytest.raises(ValueError, match="positive odd"):
        SubMConv3d(4, 8, 2)
