"""Training: the loss goes down, the run folder, exact resume, refusals, the single-file holdout."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch
import yaml

from xpoint.checkpoint import load_checkpoint, load_model
from xpoint.config import from_dict, replace, to_dict
from xpoint.data.h5 import ShapeDataset
from xpoint.errors import DataError, UsageError
from xpoint.losses import total_loss
from xpoint.models import build_model
from xpoint.self_check import record_self_check, verify_self_check
from xpoint.testing import make_synthetic_split, tiny_config
from xpoint.train import config_differences, holdout_split, train


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # four categories, so 10 % of each (at least one shape) can be held out for selection
    return make_synthetic_split(
        tmp_path_factory.mktemp("data"),
        n_train=16,
        n_val=6,
        num_points=128,
        seed=0,
        categories=["Bag", "Bottle", "Chair", "Mug"],
    )


def _timeless(record):
    """A log record without its wall times (at any depth)."""
    if isinstance(record, dict):
        return {k: _timeless(v) for k, v in record.items() if k != "seconds"}
    return record


class _Interrupt(Exception):
    pass


def _stop_after(epoch: int):
    def callback(record: dict) -> None:
        if record["epoch"] == epoch:
            raise _Interrupt

    return callback


def _fixed_batch_loss(model, cfg, data: Path) -> float:
    ds = ShapeDataset(data / "train.h5", num_points=cfg.data.num_points)
    batch = torch.utils.data.default_collate([ds[i] for i in range(8)])
    model.eval()
    with torch.no_grad():
        return float(total_loss(model(batch["points"]), batch["labels"], model, cfg.loss)["loss"])


@pytest.fixture(scope="module")
def run3(data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, object]:
    """A 3-epoch tiny run (shared by the tests that only read it)."""
    cfg = tiny_config(train={"epochs": 3})
    run = tmp_path_factory.mktemp("run3") / "run"
    summary = train(cfg, data, run, device="cpu", progress=False, command="xpoint train ...")
    return run, summary, cfg


def test_training_lowers_the_loss(data: Path, run3: tuple[Path, dict, object]) -> None:
    run, summary, cfg = run3
    torch.manual_seed(cfg.seed)  # train() seeds the same way, so this is its initial model
    initial = _fixed_batch_loss(build_model(cfg.model), cfg, data)
    trained, _ = load_model(run / "unprojected.pt")  # what the epochs trained, before the push
    after = _fixed_batch_loss(trained, cfg, data)
    assert after < 0.96 * initial, (initial, after)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["train"]["loss"] < records[0]["train"]["loss"]
    assert records[-1]["train"]["ce"] < 0.9 * records[0]["train"]["ce"]


def test_the_run_folder(run3: tuple[Path, dict, object]) -> None:
    run, summary, cfg = run3
    assert sorted(p.name for p in run.iterdir()) == [
        "best.pt",
        "config.yaml",
        "last.pt",
        "metrics.jsonl",
        "unprojected.pt",  # the model before the final push
    ]
    assert from_dict(yaml.safe_load((run / "config.yaml").read_text())) == cfg
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2, 3]
    for r in records:
        assert set(r) >= {"epoch", "train", "selection", "health", "val", "seconds", "lr", "best"}
        assert set(r["train"]) >= {"loss", "ce", "dice", "cluster", "separation"}
        for split in ("selection", "val"):
            assert set(r[split]) >= {"mAP", "mIoU", "mAUC", "MSE_sum", "MSE_mean", "mIoU_19"}
        assert set(r["health"]) >= {"dead", "duplicate_clusters", "flat", "purity", "prototypes"}
    # the default schedule pushes after the last epoch only: best.pt is that pushed state
    assert "push" in records[-1] and all("push" not in r for r in records[:-1])
    assert summary["best_epoch"] == 3 and records[-1]["best"]
    best = load_checkpoint(run / "best.pt")
    assert best["metrics"]["epoch"] == 3 and best["metrics"]["split"] == "selection"
    assert best["metrics"]["mAP"] == records[-1]["selection"]["mAP"]
    assert best["metrics"]["val_annotated"]["points_evaluated"] == "annotated"
    assert "optimizer" not in load_checkpoint(run / "best.pt", allow_resume_state=True)
    last = load_checkpoint(run / "last.pt", allow_resume_state=True)
    assert last["epoch"] == 3 and "optimizer" in last and "rng" in last
    prov = last["provenance"]
    assert prov["epochs_done"] == 3 and prov["seed"] == cfg.seed
    assert prov["command"] == "xpoint train ..."
    assert len(prov["data"]["train"]["sha256"]) == 64 and prov["data"]["val"]["shapes"] == 6
    assert summary["checkpoints"]["best"] == str(run / "best.pt")


def test_selection_holdout_is_carved_from_train_and_recorded(run3) -> None:
    run, summary, cfg = run3
    prov = load_checkpoint(run / "last.pt", allow_resume_state=True)["provenance"]["data"]
    sel = prov["selection"]
    assert sel["split"] == "selection" and sel["selection_shapes"] >= 1
    assert sel["train_shapes"] + sel["selection_shapes"] == 16
    assert sel["selection_shapes"] == 4  # one per category
    assert prov["train"]["shapes"] == sel["train_shapes"]  # never trained on
    assert summary["selection_split"] == "selection"


def test_without_pushes_best_is_the_best_selection_score(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 3, "push_at_end": False, "val_every": 0})
    summary = train(cfg, data, tmp_path / "run", device="cpu", progress=False)
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    scores = [r["selection_score"] for r in records]
    for r in records:
        assert r["selection_score"] == pytest.approx(
            0.5 * (r["selection"]["mIoU"] + r["selection"]["mAP"])
        )
        assert r["val"] is None  # val_every 0: val only for best.pt, at the end
    best_epoch = max(i for i, v in enumerate(scores, 1) if v == max(scores))
    assert summary["best_epoch"] == best_epoch
    assert not (tmp_path / "run" / "unprojected.pt").exists()
    assert summary["val"]["mIoU"] is not None


def test_pushed_best_pt_anchors_sit_on_training_points(run3) -> None:
    from xpoint.models.push import candidate_mask
    from xpoint.train import projection_set

    run, summary, cfg = run3
    model, _ = load_model(run / "best.pt")
    data = Path(load_checkpoint(run / "best.pt")["provenance"]["data_source"])
    dataset = projection_set(cfg, data)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
    with torch.no_grad():
        out = model(batch["points"])
    mask = candidate_mask(batch["labels"], model.prototypes.prototype_class, model.task)
    best = out.cosine.masked_fill(~mask, -2.0).amax(dim=(0, 1))
    has = mask.any(dim=1).any(dim=0)
    assert bool(has.any())
    assert torch.allclose(best[has], torch.ones_like(best[has]), atol=1e-5)


def test_a_tied_joint_phase_keeps_best_pt_projected(tmp_path: Path, data: Path) -> None:
    from xpoint.train import projection_set

    cfg = tiny_config(train={"epochs": 2, "tied_epochs": 1, "tied_purity": 1.0})
    run = tmp_path / "run"
    train(cfg, data, run, device="cpu", progress=False, command="xpoint train ...")
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    push = records[-1]["push"]
    assert len(push["tied_joint"]) == 1 and push["last_layer_after_tied"]
    model, _ = load_model(run / "best.pt")
    dataset = projection_set(cfg, data)
    shapes, points = push["sources"]["shape"], push["sources"]["point"]
    with torch.no_grad():
        for j in range(len(shapes)):
            if j in push["unprojected"]:
                continue
            z = model(dataset[shapes[j]]["points"][None]).features[0, points[j]]
            cos = torch.nn.functional.normalize(z, dim=0) @ model.prototypes.anchors[j]
            assert float(cos) > 1 - 1e-5, j  # every anchor on the source the push named


def test_a_head_only_phase_moves_the_head_and_nothing_else(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 2})
    train(cfg, data, tmp_path / "plain", device="cpu", progress=False)
    more = replace(cfg, train=replace(cfg.train, head_epochs=2))
    train(more, data, tmp_path / "head", device="cpu", progress=False)

    def last_push(run: str) -> dict:
        lines = (tmp_path / run / "metrics.jsonl").read_text().splitlines()
        return json.loads(lines[-1])["push"]

    assert len(last_push("head")["head_only"]) == 2
    assert "head_only" not in last_push("plain")
    a, _ = load_model(tmp_path / "plain" / "best.pt")
    b, _ = load_model(tmp_path / "head" / "best.pt")
    sa, sb = a.state_dict(), b.state_dict()
    moved = {k for k in sa if not torch.equal(sa[k], sb[k])}
    assert moved and moved <= {"head.weight", "head.bias"}, moved


def test_warm_up_keeps_the_head_at_its_initialisation(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 1, "warmup_epochs": 1, "push_at_end": False})
    train(cfg, data, tmp_path / "run", device="cpu", progress=False)
    model, _ = load_model(tmp_path / "run" / "last.pt")
    fresh = build_model(cfg.model)
    assert torch.equal(model.head.weight, fresh.head.weight)
    assert not torch.equal(model.prototypes.anchor_param, fresh.prototypes.anchor_param)


def test_resume_is_bit_identical(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 2})
    straight = train(cfg, data, tmp_path / "straight", device="cpu", progress=False)
    with pytest.raises(_Interrupt):
        train(cfg, data, tmp_path / "cut", device="cpu", progress=False, callback=_stop_after(1))
    assert load_checkpoint(tmp_path / "cut" / "last.pt", allow_resume_state=True)["epoch"] == 1
    torch.manual_seed(12345)  # whatever the process did in between must not matter
    resumed = train(cfg, data, tmp_path / "cut", device="cpu", progress=False, resume=True)
    a = load_checkpoint(tmp_path / "straight" / "last.pt", allow_resume_state=True)
    b = load_checkpoint(tmp_path / "cut" / "last.pt", allow_resume_state=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for name in a["state_dict"]:
        assert torch.equal(a["state_dict"][name], b["state_dict"][name]), name
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    la = (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()
    lb = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert [_timeless(json.loads(x)) for x in la] == [_timeless(json.loads(x)) for x in lb]
    assert straight["best_epoch"] == resumed["best_epoch"]


def test_refusals(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 1})
    run = tmp_path / "run"
    with pytest.raises(UsageError, match="nothing to resume"):
        train(cfg, data, run, device="cpu", progress=False, resume=True)
    train(cfg, data, run, device="cpu", progress=False)
    with pytest.raises(UsageError, match="already holds a run of this config.*--resume"):
        train(cfg, data, run, device="cpu", progress=False)
    other = tiny_config(train={"epochs": 1, "lr": 1e-2})
    with pytest.raises(UsageError, match="different config"):
        train(other, data, run, device="cpu", progress=False)
    with pytest.raises(UsageError, match=r"train\.lr: 0\.003 -> 0\.01"):
        train(other, data, run, device="cpu", progress=False, resume=True)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="is not empty"):
        train(cfg, data, stray, device="cpu", progress=False)
    with pytest.raises(DataError, match="missing train.h5, val.h5"):
        train(cfg, tmp_path / "stray", tmp_path / "r2", device="cpu", progress=False)
    assert (
        config_differences(
            to_dict(cfg), to_dict(tiny_config(train={"epochs": 1}, data={"workers": 2}))
        )
        == []
    )  # workers change speed, not results


def test_resume_refuses_changed_data(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 2})
    run = tmp_path / "run"
    with pytest.raises(_Interrupt):
        train(cfg, data, run, device="cpu", progress=False, callback=_stop_after(1))
    changed = make_synthetic_split(tmp_path, n_train=16, n_val=6, num_points=128, seed=1)
    with pytest.raises(DataError, match="differs from the train data"):
        train(cfg, changed, run, device="cpu", progress=False, resume=True)


def test_holdout_split_is_stratified_disjoint_and_seeded() -> None:
    categories = ["Mug"] * 20 + ["Chair"] * 10 + ["Knife"] * 3 + ["Hat"]
    tr, va = holdout_split(categories, 0.1, seed=0)
    assert sorted(tr + va) == list(range(len(categories))) and not set(tr) & set(va)
    held = Counter(categories[i] for i in va)
    assert held == {"Mug": 2, "Chair": 1, "Knife": 1}  # the single Hat stays in train
    assert holdout_split(categories, 0.1, seed=0) == (tr, va)
    assert holdout_split(categories, 0.1, seed=1) != (tr, va)
    with pytest.raises(UsageError, match="val_fraction"):
        holdout_split(categories, 1.0, seed=0)


def test_one_file_holds_out_validation(tmp_path: Path) -> None:
    two = make_synthetic_split(
        tmp_path, n_train=12, n_val=0, num_points=128, seed=0, categories=["Mug", "Chair"]
    )
    cfg = tiny_config(train={"epochs": 1}, data={"val_fraction": 0.25})
    train(cfg, two / "train.h5", tmp_path / "run", device="cpu", progress=False)
    prov = load_checkpoint(tmp_path / "run" / "last.pt")["provenance"]
    holdout = prov["data"]["holdout"]
    assert holdout["train_shapes"] + holdout["val_shapes"] == 12
    counts = Counter(ShapeDataset(two / "train.h5").categories)
    expected = sum(min(n - 1, max(1, round(0.25 * n))) for n in counts.values())
    assert holdout["val_shapes"] == prov["data"]["val"]["shapes"] == expected >= 2
    assert prov["data"]["train"]["sha256"] == prov["data"]["val"]["sha256"]


def test_best_pt_records_a_self_check_that_reproduces(tmp_path: Path, data: Path) -> None:
    cfg = tiny_config(train={"epochs": 1, "self_check": 4})
    summary = train(cfg, data, tmp_path / "run", device="cpu", progress=False)
    best = tmp_path / "run" / "best.pt"
    record = load_checkpoint(best)["metrics"]["self_check"]
    assert record["spec"]["shapes"] == 4 and record["spec"]["split"] == "val"
    assert record["metrics"]["num_samples"] == 4 and summary["self_check"]["spec"] == record["spec"]
    result = verify_self_check(best)
    assert result["same_data"] and result["max_abs_diff"] < 1e-6
    # other weights, same recorded numbers: the check notices
    raw = torch.load(best, weights_only=True)
    raw["state_dict"]["head.bias"] = raw["state_dict"]["head.bias"] + 2 * torch.randn(19)
    torch.save(raw, best)
    assert verify_self_check(best)["max_abs_diff"] > 1e-3
    record_self_check(best)  # re-measured for the new weights
    assert verify_self_check(best)["max_abs_diff"] < 1e-6
