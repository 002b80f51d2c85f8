"""Checkpoints: round trip, weights_only loading, refusals (foreign, newer, malicious)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from xpoint import checkpoint as ckpt_mod
from xpoint.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    checkpoint_info,
    load_checkpoint,
    load_model,
    save_checkpoint,
    with_projection,
    write_checkpoint_dict,
)
from xpoint.cli import main
from xpoint.config import to_dict
from xpoint.errors import CheckpointError
from xpoint.models import build_model
from xpoint.testing import make_tiny_checkpoint, tiny_config


class _Payload:
    """Unpickling this creates `marker`: the kind of code a hostile .pt would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _model(task: str = "multiclass", prototypes: bool = True, seed: int = 0):
    cfg = tiny_config(task, prototypes)
    torch.manual_seed(seed)
    return build_model(cfg.model), cfg


@pytest.mark.parametrize(
    "task,prototypes", [("multiclass", True), ("multilabel", True), ("multiclass", False)]
)
def test_round_trip_rebuilds_the_same_model(tmp_path: Path, task: str, prototypes: bool) -> None:
    model, cfg = _model(task, prototypes)
    path = save_checkpoint(
        tmp_path / "m.pt",
        model,
        cfg,
        metrics={"mAP": 0.5},
        provenance={"seed": 0, "epochs_done": 3},
    )
    raw = torch.load(path, map_location="cpu", weights_only=True)  # the contract, verbatim
    assert raw["format"] == FORMAT and raw["format_version"] == FORMAT_VERSION
    for key in (
        "versions",
        "created",
        "config",
        "affordances",
        "class_names",
        "state_dict",
        "metrics",
        "provenance",
    ):
        assert key in raw, key
    assert raw["config"] == to_dict(cfg)
    assert len(raw["affordances"]) == 18
    assert len(raw["class_names"]) == (19 if task == "multiclass" else 18)
    assert type(raw["versions"]["torch"]) is str
    assert not any(key in raw for key in ("optimizer", "epoch", "rng"))

    rebuilt, ckpt = load_model(path)
    assert not rebuilt.training
    state, original = rebuilt.state_dict(), model.state_dict()
    assert state.keys() == original.keys()
    assert all(torch.equal(state[k], original[k]) for k in state)
    model.eval()
    xyz = torch.randn(2, 64, 3)
    with torch.no_grad():
        assert torch.equal(rebuilt(xyz).logits, model(xyz).logits)
    assert ckpt["metrics"] == {"mAP": 0.5} and ckpt["provenance"]["epochs_done"] == 3


def test_resume_state_is_kept_only_when_asked(tmp_path: Path) -> None:
    model, cfg = _model()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(2, 32, 3)).logits.sum().backward()
    opt.step()
    path = save_checkpoint(
        tmp_path / "last.pt",
        model,
        cfg,
        optimizer=opt,
        epoch=4,
        rng_state={"torch": torch.get_rng_state()},
    )
    plain = load_checkpoint(path)
    assert not any(key in plain for key in ("optimizer", "epoch", "rng"))
    full = load_checkpoint(path, allow_resume_state=True)
    assert full["epoch"] == 4 and torch.equal(full["rng"]["torch"], torch.get_rng_state())
    fresh = torch.optim.AdamW(model.parameters(), lr=1e-3)
    fresh.load_state_dict(full["optimizer"])
    assert fresh.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]


@pytest.mark.parametrize(
    "content,expected",
    [
        ("state_dict", "not an xpoint checkpoint"),
        ("no_format", "not an xpoint checkpoint"),
        ("other_format", "not an xpoint checkpoint"),
        ("tensor", "not an xpoint checkpoint"),
    ],
)
def test_foreign_files_are_refused(tmp_path: Path, content: str, expected: str) -> None:
    model, _ = _model()
    obj = (
        {"state_dict": model.state_dict(), "config": {}}
        if content == "no_format"
        else {"format": "timm", "state_dict": {}}
        if content == "other_format"
        else torch.zeros(3)
        if content == "tensor"
        else model.state_dict()
    )
    path = tmp_path / "foreign.pt"
    torch.save(obj, path)
    with pytest.raises(CheckpointError, match=expected) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_non_torch_and_missing_files_are_refused(tmp_path: Path) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError, match="refuses to load: not a torch file"):
        load_checkpoint(text)
    with pytest.raises(CheckpointError, match="refuses to load: no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path)


def test_newer_format_is_refused_with_upgrade_hint(tmp_path: Path) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = FORMAT_VERSION + 1
    torch.save(raw, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(info.value) == (
        f"{path}: checkpoint format {FORMAT_VERSION + 1} is newer than "
        f"this xpoint supports ({FORMAT_VERSION}); upgrade xpoint"
    )


def test_older_formats_are_migrated_step_by_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = 1
    raw.pop("class_names")  # pretend v1 lacked it and v2 added it
    torch.save(raw, path)

    def v1_to_v2(ckpt: dict) -> dict:
        return {**ckpt, "class_names": ["migrated"]}

    monkeypatch.setattr(ckpt_mod, "FORMAT_VERSION", 2)
    monkeypatch.setattr(ckpt_mod, "_MIGRATIONS", {1: v1_to_v2})
    loaded = load_checkpoint(path)
    assert loaded["format_version"] == 2 and loaded["class_names"] == ["migrated"]
    monkeypatch.setattr(ckpt_mod, "_MIGRATIONS", {})
    with pytest.raises(CheckpointError, match="no migration from checkpoint format 1"):
        load_checkpoint(path)


def test_a_version_1_checkpoint_keeps_the_recipe_it_was_made_with(tmp_path: Path) -> None:
    from xpoint.checkpoint import (
        V1_CONFIG_DEFAULTS,
        V2_CONFIG_DEFAULTS,
        checkpoint_config,
        load_model,
    )

    path = make_tiny_checkpoint(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = 1
    lacks = [*V1_CONFIG_DEFAULTS.items(), *V2_CONFIG_DEFAULTS.items()]
    for section, values in lacks:  # what a version-1 file lacks
        for key in values:
            raw["config"][section].pop(key)
    raw["state_dict"] = {k: v for k, v in raw["state_dict"].items() if not k.startswith("add_on")}
    torch.save(raw, path)
    loaded = load_checkpoint(path)
    assert loaded["format_version"] == FORMAT_VERSION == 5
    cfg = checkpoint_config(loaded)
    assert cfg.train.push_select == "nearest"
    assert cfg.model.add_on is False and cfg.model.learn_mu is True
    assert cfg.model.head_init == 1.0 and cfg.loss.cluster_form == "paper"
    assert cfg.train.init_anchors == "random" and cfg.train.last_layer_sigma is False
    model, _ = load_model(path)  # strict: the v1 weights fit the v1 layout
    assert model.add_on is None


@pytest.mark.parametrize(("version", "push"), [(2, "nearest"), (3, "distinct"), (4, "pure")])
def test_an_older_checkpoint_keeps_the_push_it_was_made_with(
    tmp_path: Path, version: int, push: str
) -> None:
    from xpoint.checkpoint import checkpoint_config

    path = make_tiny_checkpoint(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = version
    raw["config"]["train"].pop("push_select")
    torch.save(raw, path)
    loaded = load_checkpoint(path)
    assert loaded["format_version"] == 5
    assert checkpoint_config(loaded).train.push_select == push
    fresh = load_checkpoint(make_tiny_checkpoint(tmp_path / "new.pt"))
    assert checkpoint_config(fresh).train.push_select == "alive"


def test_a_malicious_pickle_is_refused_and_never_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Control: the payload is real, an unsafe load would run it.
    control = tmp_path / "control-ran"
    torch.save({"format": FORMAT, "x": _Payload(control)}, tmp_path / "control.pt")
    torch.load(tmp_path / "control.pt", weights_only=False)["x"].close()
    assert control.exists()

    marker = tmp_path / "payload-ran"
    evil = tmp_path / "evil.pt"
    torch.save(
        {
            "format": FORMAT,
            "format_version": 1,
            "config": {},
            "state_dict": {},
            "x": _Payload(marker),
        },
        evil,
    )
    with pytest.raises(CheckpointError, match="refuses to load") as info:
        load_checkpoint(evil)
    assert str(evil) in str(info.value) and "unsupported" in str(info.value).lower()
    assert not marker.exists()

    assert main(["info", str(evil)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xpoint: error:") and "refuses to load" in err[0]
    assert not marker.exists()


def test_write_refuses_unsafe_objects_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    before = path.read_bytes()
    ckpt = load_checkpoint(path)
    ckpt["extra"] = {"obj": _Payload(tmp_path / "never")}
    with pytest.raises(CheckpointError, match="weights_only loading refuses"):
        write_checkpoint_dict(path, ckpt)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]  # no temporary left behind
    with pytest.raises(CheckpointError, match="not an xpoint checkpoint"):
        write_checkpoint_dict(tmp_path / "x.pt", {"state_dict": {}})


def test_with_projection_round_trips_through_weights_only(tmp_path: Path) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    ckpt = load_checkpoint(path)
    projected = with_projection(ckpt, {"shape_ids": ["a", "b"], "points": torch.arange(4)})
    out = write_checkpoint_dict(tmp_path / "p.pt", projected)
    raw = torch.load(out, map_location="cpu", weights_only=True)
    assert raw["projection"]["shape_ids"] == ["a", "b"]
    assert torch.equal(raw["projection"]["points"], torch.arange(4))
    assert "path" not in raw
    assert checkpoint_info(out)["projected"] is True
    assert raw["metrics"] == ckpt["metrics"]  # same weights: the numbers still hold
    # new weights: the old numbers describe another model, so they are set aside
    ckpt["metrics"] = {"mAP": 0.5, "self_check": {"spec": {}}}
    moved = with_projection(ckpt, {"shape_ids": []}, state_dict=ckpt["state_dict"])
    assert moved["metrics"] == {"before_projection": {"mAP": 0.5, "self_check": {"spec": {}}}}
    again = with_projection(
        {**moved, "metrics": {**moved["metrics"], "mAP": 0.4}}, {}, state_dict=ckpt["state_dict"]
    )
    assert again["metrics"] == moved["metrics"]  # the first projection's "before" is kept


def test_load_model_refuses_weights_that_do_not_fit(tmp_path: Path) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    raw["state_dict"].pop("head.bias")
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="weights do not fit"):
        load_model(path)


def test_checkpoint_info_is_json_and_counts_the_model(tmp_path: Path) -> None:
    path = make_tiny_checkpoint(tmp_path / "m.pt")
    info = checkpoint_info(path)
    json.dumps(info)
    model, _ = load_model(path)
    assert info["parameters"] == sum(p.numel() for p in model.parameters())
    assert info["prototypes"] == model.prototypes.prototype_class.numel()
    assert info["task"] == "multiclass" and info["backbone"] == "tiny"
    assert info["baseline"] is False and info["projected"] is False
    assert info["size_bytes"] == path.stat().st_size and len(info["sha256"]) == 64
    baseline = checkpoint_info(make_tiny_checkpoint(tmp_path / "b.pt", prototypes=False))
    assert baseline["baseline"] is True and baseline["prototypes"] == 0
