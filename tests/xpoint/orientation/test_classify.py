"""The up-axis classifier at use: probabilities over the six candidates, the uncertainty flag,
resolving `up_model` settings, and the shipped model file."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.data.orient import CANDIDATE_UPS
from xpoint.errors import CheckpointError, UsageError
from xpoint.orientation import classify
from xpoint.orientation.classify import (
    DEFAULT_UP_MODEL,
    UpClassifier,
    check_up_setting,
    load_up_classifier,
    resolve_up_classifier,
)
from xpoint.orientation.model_file import read_up_model, save_up_model
from xpoint.orientation.net import UpScorer
from xpoint.orientation.views import to_file_frame


def _tiny(path: Path, uncertain_below: float = 0.5) -> Path:
    torch.manual_seed(0)
    record = {"config": {"n_points": 64}, "uncertain_below": uncertain_below}
    return save_up_model(path, UpScorer((8, 16), 8), record)


def _cloud(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(300, 3)) * [0.3, 1.0, 0.5]


def test_probabilities_are_in_candidate_order_and_sum_to_one(tmp_path: Path) -> None:
    clf = load_up_classifier(_tiny(tmp_path / "up.pt"))
    p = clf.probabilities(_cloud())
    assert p.shape == (6,) and np.isclose(p.sum(), 1.0) and (p > 0).all()
    choice = clf.choose(_cloud())
    assert list(choice.probabilities) == list(CANDIDATE_UPS)
    assert choice.up == CANDIDATE_UPS[int(np.argmax(p))] and choice.margin >= 0
    assert choice.model == str(tmp_path / "up.pt")
    assert np.array_equal(clf.probabilities(_cloud(), seed=3), clf.probabilities(_cloud(), seed=3))


def test_uncertain_below_the_files_threshold(tmp_path: Path) -> None:
    assert load_up_classifier(_tiny(tmp_path / "a.pt", 1.0)).choose(_cloud()).uncertain
    assert not load_up_classifier(_tiny(tmp_path / "b.pt", 0.0)).choose(_cloud()).uncertain


def test_loading_is_cached_per_file_version(tmp_path: Path) -> None:
    path = _tiny(tmp_path / "up.pt")
    assert load_up_classifier(path) is load_up_classifier(path)


def test_resolving_up_model_settings(tmp_path: Path, monkeypatch, caplog) -> None:
    path = _tiny(tmp_path / "up.pt")
    assert resolve_up_classifier("none") is None
    clf = resolve_up_classifier(str(path))
    assert isinstance(clf, UpClassifier) and resolve_up_classifier(clf) is clf
    with pytest.raises(UsageError, match="up_model must be a path"):
        resolve_up_classifier(3)
    with pytest.raises(CheckpointError, match="missing.pt: refuses to load: no such file"):
        resolve_up_classifier(tmp_path / "missing.pt")
    monkeypatch.setattr(classify, "DEFAULT_UP_MODEL", tmp_path / "gone.pt")
    with caplog.at_level(logging.WARNING, logger="xpoint"):
        assert resolve_up_classifier(None) is None
    assert "is not there" in caplog.text


def test_check_up_setting(tmp_path: Path) -> None:
    check_up_setting("y", None)
    check_up_setting("auto", str(_tiny(tmp_path / "up.pt")))
    with pytest.raises(UsageError, match="up_model is used only with up='auto'"):
        check_up_setting("z", "none")
    (tmp_path / "bad.pt").write_text("not a model")
    with pytest.raises(CheckpointError, match="bad.pt: refuses to load"):
        check_up_setting("auto", tmp_path / "bad.pt")


def test_the_shipped_model_loads_safely_and_records_its_training() -> None:
    assert DEFAULT_UP_MODEL.is_file(), "examples/make_up_model.py writes it"
    data = torch.load(DEFAULT_UP_MODEL, map_location="cpu", weights_only=True)
    _, meta = read_up_model(DEFAULT_UP_MODEL)
    training = meta["training"]
    assert len(training["data"]["sha256"]) == 64 and training["data"]["holdout_shapes"] == 80
    assert 0.0 < meta["uncertain_below"] < 1.0 and data["config"] == meta["config"]
    assert 1 <= training["best_epoch"] <= training["config"]["epochs"]


def test_the_shipped_model_finds_the_up_of_synthetic_mugs_and_bottles() -> None:
    """Generated shapes the model has not seen (seeds past the training split's); on held-out
    training shapes of these categories it was right every time."""
    from xpoint.data.synth import generate_shape

    clf = load_up_classifier()
    hits = total = 0
    for k, cat in enumerate(("Mug", "Bottle", "Vase")):
        pts = generate_shape(cat, 10_000 + k, num_points=1024).points
        for up in CANDIDATE_UPS:
            hits += clf.choose(to_file_frame(pts, up)).up == up
            total += 1
    assert hits >= total - 2, f"{hits} of {total}"
