"""The Python front door (`xpoint.api`, exported lazily from `xpoint`): every entry takes a
Checkpoint or a path and device="auto", builds its own model, records its own provenance, and
leaves the caller's objects and the process as they were."""

from __future__ import annotations

import gc
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import xpoint
from xpoint.checkpoint import load_checkpoint, load_model
from xpoint.cli import main
from xpoint.errors import UsageError
from xpoint.explain.explanation import explain_shape
from xpoint.records import AuditSummary, Checkpoint, ProjectionRecord
from xpoint.runtime import file_sha256, placed, resolve_device
from xpoint.testing import make_synthetic_split, make_tiny_checkpoint

SELF_CHECK = {
    "generator": "xpoint.data.synth.generate_split",
    "shapes": 4,
    "seed": 0,
    "split": "val",
    "num_points": 128,
    "categories": None,
}


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("api")
    split = make_synthetic_split(root, n_train=8, n_val=4, num_points=128, seed=0)
    tiny = make_tiny_checkpoint(root / "tiny.pt", seed=1)
    ckpt = load_checkpoint(tiny)
    ckpt["metrics"] = {"mIoU": 0.1, "self_check": {"spec": SELF_CHECK, "metrics": {"mIoU": 0.1}}}
    checked = Checkpoint(ckpt).save(root / "checked.pt").path
    assert checked is not None
    return {"root": root, "split": split, "tiny": tiny, "checked": checked}


def test_the_front_door_is_lazy_and_complete() -> None:
    import subprocess
    import sys

    code = "import sys, xpoint; print('torch' in sys.modules, 'xpoint.api' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]  # `import xpoint` loads neither
    code = (
        "import contextlib, io, sys\nfrom xpoint.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n    main(['--help'])\n"
        "heavy = ('torch', 'matplotlib', 'open3d', 'trimesh', 'scipy', 'xpoint.api')\n"
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # `xpoint --help` stays fast (NumPy, ~0.05 s, may load)
    for name in ("load", "Explainer", "project", "audit", "build_report", "train", "resume"):
        assert callable(getattr(xpoint, name)), name
    assert callable(xpoint.evaluate) and callable(xpoint.train)  # also the submodules' names
    import xpoint.train as train_module  # still the module

    assert hasattr(train_module, "holdout_split")
    listed = dir(xpoint)
    assert set(xpoint.__all__) <= set(listed)
    assert not {"Any", "TYPE_CHECKING", "annotations"} & set(listed)  # its own typing names


def test_checkpoint(setup: dict[str, Path], tmp_path: Path) -> None:
    ckpt = xpoint.load(setup["tiny"])
    assert ckpt.path == setup["tiny"] and ckpt.sha256 == file_sha256(setup["tiny"])
    assert ckpt.config.model.backbone == "tiny" and ckpt.provenance["seed"] == 1
    assert ckpt.projection is None and not ckpt.projected and ckpt.metrics == {}
    a, b = ckpt.model("cpu"), ckpt.model(device="auto")
    assert a is not b and not a.training  # a fresh model each call, in eval mode
    assert next(b.parameters()).device == resolve_device("auto")
    copy = ckpt.save(tmp_path / "copy.pt")
    assert copy.path == tmp_path / "copy.pt"
    assert Checkpoint.of(tmp_path / "copy.pt").config == ckpt.config
    assert "unprojected" in repr(ckpt)


def test_device_auto_and_the_callers_model(setup: dict[str, Path]) -> None:
    model, ckpt = load_model(setup["tiny"])
    model.train()
    expl = explain_shape(model, ckpt, np.random.default_rng(0).normal(size=(90, 3)), device="auto")
    assert expl.points.shape == (90, 3)
    assert model.training and next(model.parameters()).device.type == "cpu"
    with placed(model, "cpu") as device:
        assert device == torch.device("cpu") and not model.training
    assert model.training
    with pytest.raises(UsageError, match="device 'nope'") as err:
        resolve_device("nope")
    assert isinstance(err.value, ValueError) and err.value.parameter == "device"


def test_explainer(setup: dict[str, Path]) -> None:
    explainer = xpoint.Explainer(setup["tiny"], device="auto", top_k=2)
    assert explainer.device == resolve_device("auto")
    shape = f"{setup['split'] / 'val.h5'}#1"
    expl = explainer.explain(shape)
    assert isinstance(expl, xpoint.Explanation) and expl.labels is not None
    assert expl.data["model"]["sha256"] == file_sha256(setup["tiny"])
    assert xpoint.explain.__name__ == "xpoint.explain"  # the name is the explain layer
    again = xpoint.Explainer(setup["tiny"], device="cpu", top_k=2).explain(shape)
    np.testing.assert_allclose(expl.probabilities, again.probabilities, atol=1e-5)
    assert explainer.explain(shape, up="z").data["input"]["up"] == "z"  # orientation passes through
    assert xpoint.load_shape(setup["split"] / "val.h5", index=1, up="z").points.shape[1] == 3
    with pytest.raises(ValueError, match="^top_k must be >= 1, got 0$"):
        xpoint.Explainer(setup["tiny"], top_k=0).explain(shape)


def test_project_records_its_provenance(setup: dict[str, Path], tmp_path: Path) -> None:
    source = xpoint.load(setup["checked"])
    projected = xpoint.project(source, setup["split"], val=setup["split"], top_k=2, device="auto")
    assert source.projection is None and projected.path is None  # the input is not changed
    record = projected.projection
    assert isinstance(record, ProjectionRecord)
    assert record.projection_set.sha256 == file_sha256(setup["split"] / "train.h5")
    assert record.validation_set is not None
    assert record.validation_set.sha256 == file_sha256(setup["split"] / "val.h5")
    assert record.source_checkpoint is not None
    assert record.source_checkpoint.sha256 == file_sha256(setup["checked"])
    assert record.settings.top_k == 2 and len(record.prototypes) == 38
    assert all(len(p.examples) <= 2 for p in record.prototypes)
    # the self-check the source recorded is measured again on the projected weights
    check = projected.metrics["self_check"]
    assert check["spec"] == SELF_CHECK and "mIoU" in check["metrics"]
    assert projected.metrics["before_projection"]["self_check"]["metrics"] == {"mIoU": 0.1}
    # the typed record writes back what it read
    saved = load_checkpoint(projected.save(tmp_path / "p.pt").path)["projection"]
    assert ProjectionRecord.from_dict(saved).to_dict().keys() == saved.keys()
    again = xpoint.load(tmp_path / "p.pt").projection
    assert again is not None and again.projection_set == record.projection_set
    assert [p.source.shape_id for p in again.prototypes if p.source] == [
        p.source.shape_id for p in record.prototypes if p.source
    ]


def test_project_cli_is_the_library(setup: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli.pt"
    args = ["project", str(setup["checked"]), "--data", str(setup["split"]), "--top-k", "2"]
    assert main([*args, "--out", str(out), "--device", "cpu", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "self-check after projection: mIoU" in printed and f"wrote {out}" in printed
    via_cli = xpoint.load(out)
    via_api = xpoint.project(setup["checked"], setup["split"], top_k=2, device="cpu")
    for a, b in zip(via_cli.projection.prototypes, via_api.projection.prototypes, strict=True):
        assert (a.source and a.source.shape_id) == (b.source and b.source.shape_id)
        assert a.mu_after == pytest.approx(b.mu_after) and a.sigma_after == pytest.approx(
            b.sigma_after
        )
    # a library check, said about the flag
    assert main([*args[:4], "--top-k", "0", "--out", str(tmp_path / "x.pt"), "-q"]) == 2
    assert capsys.readouterr().err.strip() == "xpoint: error: --top-k must be >= 1, got 0"


def test_audit_records_its_inputs(setup: dict[str, Path]) -> None:
    off = {"stability": False, "faithfulness": False, "suppression": False}
    result = xpoint.audit(setup["tiny"], setup["split"], device="auto", top_k=2, **off)
    prov = result.summary["provenance"]
    assert prov["model_sha256"] == file_sha256(setup["tiny"])
    assert prov["data_sha256"] == file_sha256(setup["split"] / "val.h5")
    record = result.record
    assert isinstance(record, AuditSummary) and record.counts["prototypes"] == 38
    assert record.model["num_prototypes"] == 38 and record.passed
    in_memory = xpoint.audit(
        Checkpoint(load_checkpoint(setup["tiny"]), path=None),
        setup["split"] / "val.h5",
        thresholds={"max_dead": 100},
        top_k=2,
        **off,
    )
    assert in_memory.summary["provenance"]["model_sha256"] is None
    assert [t.name for t in in_memory.record.thresholds] == ["max_dead"]


def test_evaluate_is_what_the_cli_prints(setup: dict[str, Path], capsys) -> None:
    metrics = xpoint.evaluate(setup["tiny"], setup["split"], device="auto")
    assert main(["evaluate", str(setup["tiny"]), "--data", str(setup["split"]), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    for key in ("mIoU", "mAP", "mAUC", "MSE_mean", "backbone", "baseline"):
        assert printed[key] == pytest.approx(metrics[key]), key
    with pytest.raises(ValueError, match="^batch_size must be >= 1"):
        xpoint.evaluate(setup["tiny"], setup["split"], batch_size=0)


def test_build_report_leaves_gc_as_it_was(setup: dict[str, Path], tmp_path: Path) -> None:
    gc.unfreeze()  # whatever an earlier test left
    ckpt = Checkpoint(load_checkpoint(setup["tiny"]), path=None)  # in memory only
    summary = xpoint.build_report(
        ckpt, setup["split"] / "val.h5", tmp_path / "r", limit=1, png=False
    )
    assert summary.rendered == 1 and (tmp_path / "r" / "index.html").is_file()
    assert gc.get_freeze_count() == 0


def test_train_and_resume(setup: dict[str, Path], tmp_path: Path) -> None:
    from xpoint.testing import TINY_OVERRIDES

    config = {**TINY_OVERRIDES, "train": {**TINY_OVERRIDES["train"], "epochs": 1}}
    torch.manual_seed(123)
    np.random.seed(123)  # noqa: NPY002 - the legacy global state must be given back too
    expected = torch.rand(3), np.random.rand(3)  # noqa: NPY002
    torch.manual_seed(123)
    np.random.seed(123)  # noqa: NPY002
    summary = xpoint.train(config, setup["split"], tmp_path / "run", device="cpu")
    assert torch.equal(torch.rand(3), expected[0])  # the caller's random streams are as they were
    assert np.array_equal(np.random.rand(3), expected[1])  # noqa: NPY002
    assert summary["epochs_done"] == 1
    best = xpoint.load(summary["checkpoints"]["best"])
    assert (
        best.config.train.epochs == 1 and best.provenance["command"] == "python API: xpoint.train"
    )
    again = xpoint.resume(tmp_path / "run", device="cpu")  # nothing left to do: it says so
    assert again["epochs_done"] == 1
    with pytest.raises(UsageError, match="no config.yaml"):
        xpoint.resume(tmp_path)
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(UsageError, match="nothing to resume"):
        xpoint.resume(tmp_path)
    with pytest.raises(ValueError, match="^config must be"):
        xpoint.train(3, setup["split"], tmp_path / "bad")


def test_a_dataset_object_is_data_too(setup: dict[str, Path]) -> None:
    from xpoint.data.h5 import ShapeDataset

    train = ShapeDataset(setup["split"] / "train.h5", num_points=128)
    projected = xpoint.project(setup["tiny"], train, top_k=1, device="cpu")
    record = projected.projection
    assert record is not None and record.projection_set.shapes == 8
    assert record.projection_set.sha256 == file_sha256(setup["split"] / "train.h5")
    with pytest.raises(ValueError, match="^data must be an .h5 path, a folder or a dataset"):
        xpoint.project(setup["tiny"], 3)


def test_the_readme_session_uses_the_front_door_as_it_is() -> None:
    """The README's Python API block compiles, and every `xpoint.<name>` it calls exists with the
    keywords it passes."""
    import ast
    import importlib
    import inspect
    import re

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Python API", 1)[1]
    block = re.search(r"```python\n(.*?)```", section, re.S)
    assert block is not None
    tree = ast.parse(block.group(1))
    calls = [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id == "xpoint"
    ]
    assert {c.func.attr for c in calls} >= {"load", "Explainer", "project", "audit", "train"}
    for call in calls:
        target = getattr(importlib.import_module("xpoint.api"), call.func.attr)
        params = inspect.signature(target).parameters
        for keyword in call.keywords:
            assert keyword.arg in params, f"xpoint.{call.func.attr}({keyword.arg}=...)"
