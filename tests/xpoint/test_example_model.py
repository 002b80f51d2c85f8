"""The shipped example model: its recorded numbers are its own, and its metadata is complete.

`best.pt` of a run on synthetic data records a self-check: the model's metrics on 20 shapes that
`xpoint.data.synth.generate_split` makes from a recorded seed. Here those shapes are made again
and the model re-evaluated; the metrics must match what the file records.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from xpoint.checkpoint import checkpoint_info, load_checkpoint
from xpoint.self_check import verify_self_check

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
MODEL = EXAMPLES / "models" / "xpointnet_pn2_synth.pt"
BASELINE = EXAMPLES / "models" / "baseline_pn2_synth.json"
BASELINE_MODEL = EXAMPLES / "models" / "baseline_pn2_synth.pt"


def test_the_shipped_model_reproduces_its_recorded_self_check() -> None:
    result = verify_self_check(MODEL, device="cpu")
    assert result["same_data"], "the synthetic generator no longer makes the recorded shapes"
    assert result["max_abs_diff"] < 1e-3, result
    assert result["recorded"]["mAP"] > 0.3  # a trained model, not an initialisation


def ckpt_shape_record() -> dict:
    """The shipped model's shape-test calibration (calibration record version 2)."""
    cal = load_checkpoint(MODEL)["projection"]["familiarity_calibration"]
    assert cal["version"] == 2
    return cal["shape"]


def test_the_shipped_model_is_the_documented_one() -> None:
    info = checkpoint_info(MODEL)
    # the stored familiarity calibration's float16 feature bank (16384 x 64) is 2 MB of it, the
    # shape test's float16 bank (1426 x 576, studies/recalibrate_familiarity.py) 1.6 MB
    assert info["size_bytes"] < 7_500_000
    shape = ckpt_shape_record()
    assert shape["shapes"] == 713 and shape["blocks"] == ["feature max", "global"]
    assert info["backbone"].startswith("pointnet2") and not info["baseline"]
    assert info["task"] == "multiclass" and info["prototypes"] > 0
    assert not info["resume_state"]
    ckpt = load_checkpoint(MODEL)
    prov = ckpt["provenance"]
    assert prov["command"].startswith("xpoint train") and "--preset cpu-small" in prov["command"]
    metrics = ckpt["metrics"]
    assert prov["epochs_done"] >= metrics["epoch"] >= 1
    assert metrics["split"] == "selection"  # picked on the training holdout, not on val
    projection = ckpt["projection"]
    assert projection["settings"]["pushed_in_training"]  # the evaluated model is the projected one
    assert projection["source_checkpoint"]["sha256"]
    check = metrics["self_check"]
    assert check["spec"]["shapes"] == 20 and check["spec"]["generator"].startswith("xpoint.data")


def test_the_baseline_numbers_and_the_readme_agree() -> None:
    baseline = json.loads(BASELINE.read_text())
    assert baseline["baseline"] is True and baseline["backbone"].startswith("pointnet2")
    for key in ("mIoU", "mAP", "mAUC", "MSE_mean", "MSE_sum"):
        assert isinstance(baseline[key], float) and math.isfinite(baseline[key]), key
    assert len(baseline["per_class"]) == 18
    readme = (EXAMPLES / "README.md").read_text()
    recorded = load_checkpoint(MODEL)["metrics"]
    shipped_val = recorded["val_annotated"]  # best.pt on val over the annotated points
    assert baseline["points_evaluated"] == shipped_val["points_evaluated"] == "annotated"
    for metrics in (baseline, shipped_val, recorded["self_check"]["metrics"]):
        for key in ("mIoU", "mAP", "mAUC"):
            assert f"{100 * metrics[key]:.1f}" in readme, (key, metrics[key])


def test_the_baseline_twin_ships_as_a_checkpoint() -> None:
    info = checkpoint_info(BASELINE_MODEL)
    assert info["baseline"] and info["size_bytes"] < 5_000_000
    shipped = load_checkpoint(MODEL)["config"]
    twin = load_checkpoint(BASELINE_MODEL)["config"]
    assert twin["model"]["backbone"] == shipped["model"]["backbone"]
    # the same recipe; the push's refit and point choice, the add-on's start and the last-layer
    # phase only apply to prototypes (the twin's file may predate some of those keys)
    only_prototypes = {"push_refit", "push_select", "init_add_on"}

    def shared(train: dict) -> dict:
        return {
            k: v
            for k, v in train.items()
            if k not in only_prototypes and not k.startswith("last_layer_")
        }

    assert shared(twin["train"]) == shared(shipped["train"])
    assert twin["seed"] == shipped["seed"] and twin["data"] == shipped["data"]
