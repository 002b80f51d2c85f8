"""`xpoint train`, `xpoint evaluate` and `xpoint info` through `xpoint.cli.main`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from xpoint.checkpoint import FORMAT_VERSION, load_checkpoint
from xpoint.cli import main
from xpoint.config import dump_yaml
from xpoint.testing import make_synthetic_split, tiny_config
from xpoint.train import train


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A data folder, a tiny config file, and a trained prototypical run and baseline run."""
    root = tmp_path_factory.mktemp("cli")
    data = make_synthetic_split(root, n_train=12, n_val=5, num_points=128, seed=0)
    config = root / "tiny.yaml"
    config.write_text(dump_yaml(tiny_config(train={"epochs": 2})))
    train(tiny_config(train={"epochs": 1}), data, root / "proto", device="cpu", progress=False)
    train(
        tiny_config(prototypes=False, train={"epochs": 1}),
        data,
        root / "base",
        device="cpu",
        progress=False,
    )
    return {
        "root": root,
        "data": data,
        "config": config,
        "proto": root / "proto" / "best.pt",
        "base": root / "base" / "best.pt",
    }


def _one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("xpoint: error:") and "Traceback" not in err[0]
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    return err[0]


def test_train_prints_a_summary_and_applies_flags_last(
    workspace: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    run = workspace["root"] / "cli-run"
    code = main(
        [
            "train",
            "--data",
            str(workspace["data"]),
            "--out",
            str(run),
            "--config",
            str(workspace["config"]),
            "--set",
            "train.epochs=5",
            "--epochs",
            "1",
            "--baseline",
            "--batch-size",
            "3",
            "--seed",
            "7",
            "--device",
            "cpu",
            "-q",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs"] == summary["epochs_done"] == 1 and summary["best_epoch"] == 1
    assert set(summary["best"]) >= {"mAP", "mIoU", "mAUC", "MSE_sum", "MSE_mean"}
    assert Path(summary["checkpoints"]["best"]).is_file()
    ckpt = load_checkpoint(run / "last.pt")
    cfg = ckpt["config"]
    assert cfg["train"]["epochs"] == 1 and cfg["train"]["batch_size"] == 3  # flags beat --set
    assert cfg["model"]["prototypes"] is False and cfg["seed"] == 7
    assert cfg["model"]["backbone"] == "tiny"  # from --config
    assert ckpt["provenance"]["command"].startswith("xpoint train --data ")


def test_train_resume_run_dir(
    workspace: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    run = workspace["root"] / "to-resume"

    def stop(record: dict) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(
            tiny_config(train={"epochs": 2}),
            workspace["data"],
            run,
            device="cpu",
            progress=False,
            callback=stop,
        )
    assert main(["train", "--resume", str(run), "--device", "cpu", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs_done"] == 2
    assert load_checkpoint(run / "last.pt", allow_resume_state=True)["epoch"] == 2
    # a changed key is refused, and named
    assert main(["train", "--resume", str(run), "--set", "train.lr=0.1", "-q"]) == 2
    _one_error_line(capsys, "train.lr")


def test_evaluate_prints_table_2(
    workspace: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(
            [
                "evaluate",
                str(workspace["proto"]),
                "--data",
                str(workspace["data"] / "val.h5"),
                "--device",
                "cpu",
                "-q",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "Affordances" in out and "No Label" in out and "Average" in out and "Grasp" in out

    assert (
        main(
            [
                "evaluate",
                str(workspace["proto"]),
                "--data",
                str(workspace["data"]),
                "--json",
                "--batch-size",
                "2",
                "-q",
            ]
        )
        == 0
    )
    metrics = json.loads(capsys.readouterr().out)
    recorded = load_checkpoint(workspace["proto"])["metrics"]["val_annotated"]
    assert metrics["num_samples"] == 5 and metrics["points_evaluated"] == "annotated"
    assert "mIoU_19" in metrics and "mIoU" in metrics  # both averages
    for key in ("mAP", "mIoU", "mAUC", "MSE_sum"):  # the run's own val numbers (all points)
        # float rounding differs with the batch size (2 here, 32 in training); the recipe's
        # +8/-4 head scales logits, and so rounding, by 8, and AUC counts the reordered ties
        assert metrics[key] == pytest.approx(recorded[key], abs=1e-4), key


def test_evaluate_compare_puts_the_baseline_left(
    workspace: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(
            [
                "evaluate",
                str(workspace["proto"]),
                "--data",
                str(workspace["data"]),
                "--compare",
                str(workspace["base"]),
                "-q",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    header = next(line for line in lines if "Change in" in line)
    assert header.index("Baseline") < header.index("Prototypical")
    assert (
        main(
            [
                "evaluate",
                str(workspace["proto"]),
                "--data",
                str(workspace["data"]),
                "--compare",
                str(workspace["base"]),
                "--json",
                "-q",
            ]
        )
        == 0
    )
    both = json.loads(capsys.readouterr().out)
    assert both["model"]["baseline"] is False and both["compare"]["baseline"] is True
    assert both["change_mIoU"] == pytest.approx(both["model"]["mIoU"] - both["compare"]["mIoU"])


def test_info_human_and_json(
    workspace: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["info", str(workspace["proto"])]) == 0
    out = capsys.readouterr().out
    assert (
        f"xpoint.checkpoint v{FORMAT_VERSION}" in out
        and "tiny multiclass" in out
        and "prototypes" in out
    )
    assert main(["info", str(workspace["proto"]), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "xpoint.checkpoint" and info["backbone"] == "tiny"
    assert info["provenance"]["epochs_done"] == 1 and info["metrics"]["mAP"] is not None


def test_bad_input_is_one_line(
    workspace: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.pt"
    assert main(["info", str(missing)]) == 1
    _one_error_line(capsys, "missing.pt", "no such file")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    assert main(["evaluate", str(foreign), "--data", str(workspace["data"])]) == 1
    _one_error_line(capsys, "foreign.pt", "not an xpoint checkpoint")
    assert main(["evaluate", str(workspace["proto"]), "--data", str(tmp_path / "no.h5")]) == 1
    _one_error_line(capsys, "no.h5")
    assert (
        main(
            [
                "train",
                "--data",
                str(tmp_path / "nothing"),
                "--out",
                str(tmp_path / "r"),
                "--config",
                str(workspace["config"]),
            ]
        )
        == 1
    )
    _one_error_line(capsys, "nothing")
    assert (
        main(
            [
                "train",
                "--data",
                str(workspace["data"]),
                "--out",
                str(tmp_path / "r"),
                "--backbone",
                "resnet",
            ]
        )
        == 2
    )
    _one_error_line(capsys, "resnet", "pointnet2_msg")
    assert main(["train", "--data", str(workspace["data"])]) == 2
    _one_error_line(capsys, "--out")
