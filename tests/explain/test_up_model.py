"""`--up auto` with the up-axis classifier: explain, the CLI, report and the Python API choose the
up the classifier says, record its probabilities and uncertainty, keep the familiarity score
reachable (`up_model="none"`), and refuse bad up-axis models in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.checkpoint import load_model
from xpoint.cli import main
from xpoint.data.orient import CANDIDATE_UPS
from xpoint.errors import CheckpointError, UsageError
from xpoint.explain.explanation import explain_shape, explain_shapes
from xpoint.explain.types import Explanation
from xpoint.orientation.model_file import save_up_model
from xpoint.orientation.net import UpScorer
from xpoint.testing import make_tiny_checkpoint


@pytest.fixture(autouse=True)
def _cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XPOINT_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("up")
    torch.manual_seed(0)
    up = save_up_model(
        d / "up.pt", UpScorer((8, 16), 8), {"config": {"n_points": 64}, "uncertain_below": 0.5}
    )
    np.save(d / "a.npy", np.random.default_rng(0).normal(size=(300, 3)) * [0.3, 1.0, 0.5])
    return {"ckpt": make_tiny_checkpoint(d / "tiny.pt"), "up": up, "shape": d / "a.npy"}


@pytest.fixture(scope="module")
def loaded(files):
    return load_model(files["ckpt"], "cpu")


def test_auto_takes_the_classifiers_choice_and_records_it(loaded, files) -> None:
    model, ckpt = loaded
    pts = np.load(files["shape"])
    e = explain_shape(model, ckpt, pts, up="auto", up_model=str(files["up"]))
    o = e.data["orientation"]
    assert o["method"] == "classifier" and o["up_model"] == str(files["up"])
    assert list(o["probabilities"]) == list(CANDIDATE_UPS)
    assert np.isclose(sum(o["probabilities"].values()), 1.0) and o["scores"] == o["probabilities"]
    assert o["up"] == max(o["probabilities"], key=o["probabilities"].get)
    assert o["uncertain"] == (max(o["probabilities"].values()) < 0.5)
    assert e.data["input"]["up"] == o["up"]
    assert "up-axis classifier" in e.summary and "--up auto" in e.summary
    again = Explanation(data=json.loads(json.dumps(e.data)), points=e.points)
    assert again.orientation.probabilities == o["probabilities"]
    assert again.to_json() == json.loads(json.dumps(e.data)) and again.summary == e.summary


def test_a_classifier_choice_equals_asking_for_that_axis(loaded, files) -> None:
    model, ckpt = loaded
    pts = np.load(files["shape"])
    auto = explain_shape(model, ckpt, pts, up="auto", up_model=str(files["up"]))
    fixed = explain_shape(model, ckpt, pts, up=auto.orientation.up)
    np.testing.assert_allclose(auto.probabilities, fixed.probabilities, atol=1e-6)


def test_none_keeps_the_familiarity_score(loaded, files) -> None:
    model, ckpt = loaded
    e = explain_shape(model, ckpt, np.load(files["shape"]), up="auto", up_model="none")
    o = e.data["orientation"]
    assert o["method"] == "familiarity" and set(o["scores"]) == set(CANDIDATE_UPS)
    assert o["probabilities"] == {} and o["up_model"] is None


def test_batched_auto_equals_one_at_a_time(loaded, files) -> None:
    model, ckpt = loaded
    rng = np.random.default_rng(1)
    shapes = [rng.normal(size=(200, 3)) * s for s in ([1, 0.2, 0.5], [0.3, 1, 1], [1, 1, 0.1])]
    batch = explain_shapes(model, ckpt, shapes, up="auto", up_model=str(files["up"]))
    for s, b in zip(shapes, batch):
        one = explain_shape(model, ckpt, s, up="auto", up_model=str(files["up"]))
        assert one.orientation.up == b.orientation.up
        np.testing.assert_allclose(one.probabilities, b.probabilities, atol=1e-6)


def test_up_model_needs_auto_and_a_usable_file(loaded, files, tmp_path: Path) -> None:
    model, ckpt = loaded
    pts = np.load(files["shape"])
    with pytest.raises(UsageError, match="up_model is used only with up='auto'"):
        explain_shape(model, ckpt, pts, up="z", up_model=str(files["up"]))
    with pytest.raises(CheckpointError, match="tiny.pt: not a usable up-axis model"):
        explain_shape(model, ckpt, pts, up="auto", up_model=str(files["ckpt"]))
    with pytest.raises(UsageError, match="up_model must be a path"):
        explain_shape(model, ckpt, pts, up="auto", up_model=1.5)


def test_cli_up_model(files, tmp_path: Path, capsys) -> None:
    argv = ["explain", str(files["ckpt"]), str(files["shape"]), "--json", "-q", "--up", "auto"]
    assert main([*argv, "--up-model", str(files["up"])]) == 0
    o = json.loads(capsys.readouterr().out)["orientation"]
    assert o["method"] == "classifier" and o["up_model"] == str(files["up"])
    assert main([*argv, "--up-model", "none"]) == 0
    assert json.loads(capsys.readouterr().out)["orientation"]["method"] == "familiarity"
    (tmp_path / "cut.pt").write_bytes(files["up"].read_bytes()[:200])
    for flags, code, message in [
        (["--up-model", str(tmp_path / "cut.pt")], 1, "cut.pt: refuses to load"),
        (["--up-model", str(tmp_path / "no.pt")], 1, "no.pt: refuses to load: no such file"),
        (["--up-model", str(files["ckpt"])], 1, "tiny.pt: not a usable up-axis model"),
    ]:
        assert main([*argv, *flags]) == code
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    argv_z = ["explain", str(files["ckpt"]), str(files["shape"]), "--json", "--up", "z"]
    assert main([*argv_z, "--up-model", str(files["up"])]) == 2
    err = capsys.readouterr().err.strip()
    assert "--up-model is used only with up='auto'" in err and "Traceback" not in err


def test_report_cli_passes_up_model_and_refuses_a_bad_one(files, tmp_path: Path, capsys) -> None:
    shapes = tmp_path / "shapes"
    shapes.mkdir()
    np.save(shapes / "a.npy", np.load(files["shape"]))
    argv = ["report", str(files["ckpt"]), "--data", str(shapes), "--workers", "0", "--no-png"]
    bad = [
        *argv,
        "--out",
        str(tmp_path / "r0"),
        "--up",
        "auto",
        "--up-model",
        str(tmp_path / "x.pt"),
    ]
    assert main(bad) == 1
    assert "x.pt: refuses to load: no such file" in capsys.readouterr().err
    assert not (tmp_path / "r0").exists()
    ok = [*argv, "--out", str(tmp_path / "r1"), "--up", "auto", "--up-model", str(files["up"])]
    assert main(ok) == 0
    capsys.readouterr()
    data = json.loads(next((tmp_path / "r1").rglob("explanation.json")).read_text())
    assert data["orientation"]["method"] == "classifier"


def test_api_explainer_up_model(files, tmp_path: Path) -> None:
    import xpoint

    with pytest.raises(CheckpointError, match="no.pt: refuses to load"):
        xpoint.Explainer(files["ckpt"], device="cpu", up_model=tmp_path / "no.pt")
    ex = xpoint.Explainer(files["ckpt"], device="cpu", up_model=files["up"])
    o = ex.explain(np.load(files["shape"]), up="auto").data["orientation"]
    assert o["method"] == "classifier" and o["up_model"] == str(files["up"])
    assert ex.explain(np.load(files["shape"]), up="y").data["orientation"]["method"] is None
