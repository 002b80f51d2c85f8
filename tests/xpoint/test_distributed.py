"""Distributed training: the shard sampler, gathered evaluation, real 2-process torchrun runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.distributed import DistContext, ShardSampler, _merge, context, init_distributed

REPO = Path(__file__).resolve().parents[2]


def test_shards_depend_only_on_seed_epoch_rank_world() -> None:
    def shard(seed: int, epoch: int, rank: int, world: int) -> list[int]:
        sampler = ShardSampler(11, seed=seed, rank=rank, world_size=world)
        sampler.set_epoch(epoch)
        return list(sampler)

    assert shard(3, 2, 1, 4) == shard(3, 2, 1, 4)
    assert shard(3, 2, 1, 4) != shard(3, 1, 1, 4)
    assert shard(3, 2, 1, 4) != shard(4, 2, 1, 4)
    for world in (1, 2, 3, 4):
        parts = [shard(0, 5, r, world) for r in range(world)]
        assert {len(p) for p in parts} == {-(-11 // world)}  # equal shards, padded by wrapping
        assert sorted({i for p in parts for i in p}) == list(range(11))
    with pytest.raises(ValueError, match="world"):
        ShardSampler(4, seed=0, rank=2, world_size=2)


def test_unshuffled_shards_are_strided() -> None:
    sampler = ShardSampler(5, seed=0, rank=1, world_size=2, shuffle=False)
    assert list(sampler) == [1, 3, 0]  # 1, 3 and the wrap-around pad


def test_merge_restores_dataset_order() -> None:
    scores = np.arange(5, dtype=np.float32)[:, None, None] * np.ones((5, 2, 18), np.float32)
    parts = [
        ([i for i in range(5) if i % 2 == r], scores[r::2], scores[r::2], _extra(r))
        for r in range(2)
    ]
    merged, targets, extra = _merge(parts, 5)
    assert np.array_equal(merged, scores) and np.array_equal(targets, scores)
    assert extra["shape_ids"] == [f"s{i}" for i in range(5)]
    with pytest.raises(RuntimeError, match="cover"):
        _merge(parts[:1], 5)


def _extra(rank: int) -> dict:
    ids = [f"s{i}" for i in range(5) if i % 2 == rank]
    return {"probs": None, "shape_ids": ids, "categories": ids}


def test_single_process_without_a_launcher(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in ("RANK", "WORLD_SIZE"):
        monkeypatch.delenv(key, raising=False)
    ctx, device = init_distributed("cpu")
    assert ctx == DistContext() and not ctx.enabled and ctx.is_main
    assert device == torch.device("cpu") and context() == DistContext()


# --- real torchrun runs -------------------------------------------------------------------------

_KILLER = """
import os, signal, sys
from xpoint.config import resolve_config
from xpoint.distributed import init_distributed
from xpoint.train import train

ctx, device = init_distributed("cpu")

def crash_rank_1_after_epoch_1(record):
    if record["epoch"] == 1 and ctx.rank == 1:
        os.kill(os.getpid(), signal.SIGKILL)

train(resolve_config(None, sys.argv[3]), sys.argv[1], sys.argv[2], device=device,
      progress=False, callback=crash_rank_1_after_epoch_1)
"""


def _torchrun(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    return subprocess.run(
        cmd + args, cwd=tmp, env=env, capture_output=True, text=True, timeout=300, check=False
    )


@pytest.mark.slow
def test_two_process_torchrun_training_evaluates_like_one_process_and_resumes(
    tmp_path: Path,
) -> None:
    from xpoint.checkpoint import load_checkpoint, load_model
    from xpoint.config import dump_yaml
    from xpoint.data.h5 import ShapeDataset
    from xpoint.evaluate import evaluate_model
    from xpoint.prototype_schedule import has_pushes
    from xpoint.testing import make_synthetic_split, tiny_config

    data = make_synthetic_split(tmp_path, n_train=16, n_val=7, num_points=128)
    config = tmp_path / "tiny.yaml"
    cfg = tiny_config(train={"epochs": 2, "batch_size": 4})
    config.write_text(dump_yaml(cfg))
    run = tmp_path / "run"
    train_args = ["-m", "xpoint", "train", "--data", str(data), "--config", str(config)]
    done = _torchrun([*train_args, "--out", str(run), "--device", "cpu"], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)  # exactly one JSON summary: only rank 0 prints
    assert summary["epochs_done"] == 2
    assert done.stderr.count("epoch 2/2") == 1  # only rank 0 logs
    expected = ["best.pt", "config.yaml", "last.pt", "metrics.jsonl"]
    expected += ["unprojected.pt"] if has_pushes(cfg) else []  # the push ran under DDP too
    assert sorted(p.name for p in run.iterdir()) == sorted(expected)
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    last = load_checkpoint(run / "last.pt", allow_resume_state=True)
    assert last["provenance"]["world_size"] == 2 and len(last["extra"]["rank_rng"]) == 2

    # the gathered val evaluation of best.pt (7 shapes over 2 ranks, on the annotated points:
    # all 128 here) equals a 1-process evaluation
    model, best = load_model(run / "best.pt")
    val = ShapeDataset(data / "val.h5", num_points=128, seed=0)
    single = evaluate_model(model, val, batch_size=3, progress=False)
    gathered = best["metrics"]["val_annotated"]
    for key in ("mAP", "mIoU", "mAUC", "MSE_sum", "num_samples"):
        # other batches round differently; the +8/-4 prototype head scales logits (and that) by 8
        assert single[key] == pytest.approx(gathered[key], abs=1e-4), key
    # and so does `xpoint evaluate` under torchrun (one JSON document, from rank 0)
    evaluated = _torchrun(
        ["-m", "xpoint", "evaluate", str(run / "best.pt"), "--data", str(data), "--json", "-q"],
        tmp_path,
    )
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    sharded = json.loads(evaluated.stdout)
    for key in ("mAP", "mIoU", "mAUC", "MSE_sum", "num_samples"):
        assert sharded[key] == pytest.approx(single[key], abs=1e-4), key  # rounding, as above

    # rank 1 dies after epoch 1; the resumed 2-process run ends where the uninterrupted one did
    script = tmp_path / "crash.py"
    script.write_text(textwrap.dedent(_KILLER))
    crashed = tmp_path / "crashed"
    killed = _torchrun([str(script), str(data), str(crashed), str(config)], tmp_path)
    assert killed.returncode != 0
    assert load_checkpoint(crashed / "last.pt", allow_resume_state=True)["epoch"] == 1
    resumed = _torchrun(
        ["-m", "xpoint", "train", "--resume", str(crashed), "--device", "cpu"], tmp_path
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads(resumed.stdout)["epochs_done"] == 2
    a = load_checkpoint(run / "last.pt")["state_dict"]
    b = load_checkpoint(crashed / "last.pt")["state_dict"]
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.slow
def test_two_process_training_with_a_warm_up_and_a_mid_run_push(tmp_path: Path) -> None:
    """The head frozen for warm-up (DDP with unused parameters) and a push after epoch 1 (run
    on every rank, rank 0's model broadcast): the ranks stay in step and the run finishes."""
    from xpoint.checkpoint import load_checkpoint
    from xpoint.config import dump_yaml
    from xpoint.testing import make_synthetic_split, tiny_config

    data = make_synthetic_split(tmp_path, n_train=16, n_val=5, num_points=128)
    config = tmp_path / "tiny.yaml"
    cfg = tiny_config(train={"epochs": 2, "batch_size": 4, "warmup_epochs": 1, "push_epochs": [1]})
    config.write_text(dump_yaml(cfg))
    run = tmp_path / "run"
    args = ["-m", "xpoint", "train", "--data", str(data), "--config", str(config)]
    done = _torchrun([*args, "--out", str(run), "--device", "cpu", "-q"], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["epochs_done"] == 2
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in records] == ["warmup", "joint"]
    assert "push" in records[0] and "push" in records[1]
    assert load_checkpoint(run / "last.pt", allow_resume_state=True)["epoch"] == 2
