"""A ptv3 model goes through project, explain (bf16 too) and audit like the other backbones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from xpoint.cli import main
from xpoint.testing import make_synthetic_split, make_tiny_checkpoint

SMALL_PTV3 = {
    "backbone": "ptv3",
    "ptv3": {
        "grid_size": 0.2,
        "enc_depths": [1, 1],
        "enc_channels": [8, 16],
        "enc_heads": [1, 2],
        "enc_patch_size": 16,
        "dec_depths": [1],
        "dec_channels": [8],
        "dec_heads": [1],
        "dec_patch_size": 16,
        "embed_kernel": 3,
    },
}


@pytest.mark.slow
def test_ptv3_projects_explains_and_audits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = make_synthetic_split(tmp_path, n_train=6, n_val=4, num_points=128)
    model = make_tiny_checkpoint(tmp_path / "ptv3.pt", model=SMALL_PTV3)
    projected = tmp_path / "projected.pt"
    args = ["project", str(model), "--data", str(data / "train.h5"), "--out", str(projected)]
    assert main([*args, "-q", "--top-k", "2"]) == 0
    shape = tmp_path / "shape.npy"
    np.save(shape, np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32))
    capsys.readouterr()
    assert main(["explain", str(projected), str(shape), "--json", "-q", "--precision", "bf16"]) == 0
    explanation = json.loads(capsys.readouterr().out)
    assert explanation["model"]["backbone"] == "ptv3" and explanation["model"]["projected"]
    assert explanation["input"]["original_points"] == 300
    assert sum(explanation["prediction"]["classes"].values()) == 300  # every original point
    out = tmp_path / "audit"
    audit = ["audit", str(projected), "--data", str(data / "val.h5"), "--out", str(out), "-q"]
    code = main([*audit, "--no-stability", "--faithfulness-shapes", "2"])
    assert code in (0, 3)  # 3: ran, but an untrained model fails a purity threshold
    assert (out / "audit.json").is_file()
