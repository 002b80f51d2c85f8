"""Training the up-axis classifier: seeded, a held-out split that never trains, a threshold from
held-out probabilities, and the example script's file loads back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.orientation.model_file import read_up_model
from xpoint.orientation.train import (
    UpTrainConfig,
    holdout_split,
    train_up_model,
    uncertainty_threshold,
)
from xpoint.orientation.views import Augmentation
from xpoint.testing import toy_split

ROOT = Path(__file__).resolve().parents[3]
TINY = UpTrainConfig(
    epochs=2, n_points=32, batch_size=4, widths=(8,), hidden=8, aug=Augmentation(partial=0.5)
)


def test_holdout_split_is_every_kth_shape_and_disjoint() -> None:
    train, held = holdout_split(25, 10)
    assert list(held) == [0, 10, 20] and len(train) == 22 and not set(train) & set(held)


def test_uncertainty_threshold_is_the_smallest_confidence_with_enough_right() -> None:
    probs = np.array([[0.9, 0.1], [0.8, 0.2], [0.6, 0.4], [0.4, 0.6], [0.3, 0.7]])
    labels = np.array([0, 0, 1, 1, 0])  # best 0.9 right, 0.8 right, 0.6 wrong, 0.6 right, 0.7 wrong
    assert uncertainty_threshold(probs, labels, 1.0) == pytest.approx(0.8)
    assert uncertainty_threshold(probs, labels, 0.65) == pytest.approx(0.7)  # 2 of 3 right
    assert uncertainty_threshold(probs, labels, 0.6) == pytest.approx(0.6)  # 3 of 5
    assert uncertainty_threshold(probs[2:3], labels[2:3], 0.95) == 1.0


def test_training_is_seeded_and_records_what_it_did(tmp_path: Path) -> None:
    data = toy_split(tmp_path / "train.h5", 12, seed=0, num_points=64)
    logged: list[str] = []
    net, rec = train_up_model(data, TINY, log=logged.append)
    net2, _ = train_up_model(data, TINY, log=lambda s: None)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values()):
        assert torch.equal(a, b)
    assert len(logged) == 2 and logged[0].startswith("epoch   1")
    assert rec["data"]["train_shapes"] == 10 and rec["data"]["holdout_shapes"] == 2
    assert [h["epoch"] for h in rec["history"]] == [1, 2] and 1 <= rec["best_epoch"] <= 2
    assert 0.0 <= rec["uncertain_below"] <= 1.0 and 0 <= rec["holdout_accuracy_at_use"] <= 1


@pytest.mark.slow
def test_the_example_script_writes_a_loadable_model(tmp_path: Path) -> None:
    data = toy_split(tmp_path / "train.h5", 12, seed=0, num_points=64)
    out = tmp_path / "up.pt"
    cmd = [sys.executable, str(ROOT / "examples/make_up_model.py"), "--data", str(data)]
    done = subprocess.run(
        [*cmd, "--out", str(out), "--epochs", "1"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "held-out accuracy" in done.stdout
    _, meta = read_up_model(out)
    assert (
        meta["training"]["config"]["epochs"] == 1
        and "make_up_model.py" in meta["training"]["command"]
    )
    bad = subprocess.run([*cmd[:2], "--data", str(tmp_path / "no.h5"), "--out", str(out)],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 1 and "no.h5" in bad.stderr and "Traceback" not in bad.stderr
