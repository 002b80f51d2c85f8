"""Distributed training: the shard sampler, gathered evaluation, real 2-process torchrun runs."""

from __future__ import annotations

import json
import os
import re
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


def test_evaluation_shards_are_whole_batches_of_one_process() -> None:
    from xpoint.distributed import _shard

    def ranks(size: int, world: int, batch: int) -> list[list[int]]:
        return [_shard(size, DistContext(r, world, r, "gloo"), batch) for r in range(world)]

    assert ranks(9, 2, 2) == [[0, 1, 4, 5, 8], [2, 3, 6, 7]]
    assert ranks(5, 2, 1) == [[0, 2, 4], [1, 3]]  # batch 1: shape i on rank i % W
    assert ranks(3, 4, 2) == [[0, 1], [2], [], []]  # ranks without shapes
    for size, world, batch in ((17, 3, 4), (8, 2, 8), (1, 2, 3)):
        parts = ranks(size, world, batch)
        assert sorted(i for p in parts for i in p) == list(range(size))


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


# --- distributed projection ---------------------------------------------------------------------


def _python(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    """One plain process, with the environment `_torchrun` gives its ranks."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    return subprocess.run(
        [sys.executable, *args], cwd=tmp, env=env, capture_output=True, text=True, timeout=300
    )


def _differences(a: object, b: object, path: str = "") -> list[tuple[str, object]]:
    """Where two nested records differ: exact for everything but floats, which are listed with
    their absolute difference (tensors too)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [(path, sorted(set(a) ^ set(b)))]
        return [d for k in a for d in _differences(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [(path, "length")]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        if a.dtype != b.dtype or a.shape != b.shape:
            return [(path, "dtype/shape")]
        return [] if torch.equal(a, b) else [(path, (a.double() - b.double()).abs().max().item())]
    if isinstance(a, float) and isinstance(b, float):
        return [] if a == b or (a != a and b != b) else [(path, abs(a - b))]
    return [] if a == b else [(path, (a, b))]


@pytest.mark.slow
@pytest.mark.parametrize(
    "options",
    [
        ["--refit", "cap", "--val", "val.h5", "--finetune-epochs", "1"],
        ["--refit", "owned"],
        ["--no-push"],
    ],
    ids=["cap-val-finetune", "owned", "no-push"],
)
def test_two_process_projection_equals_one_process(tmp_path: Path, options: list[str]) -> None:
    """`torchrun -m xpoint project` (each rank streams a shard; top-k merged, statistics
    summed) writes the checkpoint one process writes: the same weights bit for bit (anchors,
    mu, sigma, head), the same sources, cases, heatmaps, patches, fit records, familiarity and
    metrics; only the record's creation time differs."""
    from xpoint.checkpoint import load_checkpoint
    from xpoint.testing import make_tiny_checkpoint, toy_split

    toy_split(tmp_path / "train.h5", shapes=9, seed=0)  # odd: the ranks' shards differ in size
    toy_split(tmp_path / "val.h5", shapes=3, seed=9)
    make_tiny_checkpoint(tmp_path / "tiny.pt")
    # batches of 2: rank 0 runs batches {0, 1}, {4, 5}, {8}, rank 1 {2, 3}, {6, 7}: each a
    # batch one process runs (`shard`), so even batch-dependent rounding could not differ
    common = ["tiny.pt", "--data", "train.h5", "--top-k", "3", "--batch-size", "2", "-q"]
    common += ["--device", "cpu", *options]
    one = _python(["-m", "xpoint", "project", *common, "--out", "one.pt"], tmp_path)
    assert one.returncode == 0, one.stderr[-3000:]
    two = _torchrun(["-m", "xpoint", "project", *common, "--out", "two.pt"], tmp_path)
    assert two.returncode == 0, two.stderr[-3000:]
    # rank 0 alone prints (and writes): the same summary
    assert two.stdout.replace("two.pt", "one.pt") == one.stdout
    a, b = load_checkpoint(tmp_path / "one.pt"), load_checkpoint(tmp_path / "two.pt")
    assert _differences(a["state_dict"], b["state_dict"]) == []
    a["projection"].pop("created"), b["projection"].pop("created")
    assert _differences(a["projection"], b["projection"]) == []
    assert _differences(a["metrics"], b["metrics"]) == []
    assert sum(r["source"] is not None for r in a["projection"]["prototypes"]) >= 4


_PUSH = """
import sys, torch
from xpoint import distributed as dist, prototype_schedule as schedule
from xpoint.checkpoint import load_model, checkpoint_config
from xpoint.config import replace
from xpoint.data.h5 import ShapeDataset

ctx, device = dist.init_distributed("cpu")
model, ckpt = load_model(sys.argv[1])
cfg = checkpoint_config(ckpt)
refit, select = sys.argv[3].split("/")
train = replace(cfg.train, push_refit=refit, push_select=select, eval_batch_size=2)
train = replace(train, reseed_dead=True)
cfg = replace(cfg, train=train)
data = ShapeDataset(sys.argv[2])
# what `xpoint.train` does at a push epoch (`_push_phase`): push, last layer, rank 0 broadcast
info = schedule.push(model, data, cfg, device=device, dead=[1, 3])
info["last_layer"] = schedule.last_layer(model, data, cfg, device=device, epoch=1)
dist.broadcast_module(model)
if ctx.is_main:
    torch.save({"state": model.state_dict(), "info": info}, sys.argv[4])
dist.shutdown()
"""


@pytest.mark.slow
@pytest.mark.parametrize("refit", ["cap/nearest", "match/nearest", "cap/distinct"])
def test_two_process_push_of_training_equals_one_process(tmp_path: Path, refit: str) -> None:
    """The prototype schedule's push (re-seeding two dead prototypes, the sharded push, the
    last-layer phase) under a 2-process torchrun leaves the model one process leaves, bit for
    bit, and reports the same sources. The match refit (mu free) is ill-conditioned near
    mu = 1: with plain float sums merged in another order its mu moved by 3e-5; the refit's
    `ExactSum`s make it exact."""
    from xpoint.testing import make_tiny_checkpoint, toy_split

    toy_split(tmp_path / "train.h5", shapes=7, seed=0)
    make_tiny_checkpoint(tmp_path / "tiny.pt")
    script = tmp_path / "push.py"
    script.write_text(textwrap.dedent(_PUSH))
    args = [str(script), "tiny.pt", "train.h5", refit]
    one = _python([*args, "one.pt"], tmp_path)
    assert one.returncode == 0, one.stderr[-3000:]
    two = _torchrun([*args, "two.pt"], tmp_path)
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = (torch.load(tmp_path / f, weights_only=False) for f in ("one.pt", "two.pt"))
    assert _differences(a["state"], b["state"]) == []
    assert a["info"] == b["info"] and a["info"]["reseeded"]  # the dead were re-seeded
    before = torch.load(tmp_path / "tiny.pt", weights_only=False)["state_dict"]
    moved = [k for k in a["state"] if not torch.equal(a["state"][k], before[k])]
    assert any("anchor" in k for k in moved), moved  # the push moved anchors


# --- report and audit under torchrun -----------------------------------------------------------


_TIMED = re.compile(
    r'((?:"|&#34;)(?:render_s|explain_s|load_shape|preprocess|forward|explain|seconds'
    r'|explain_seconds)(?:"|&#34;): )[-0-9.e]+'
)
_WHEN = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[-+:0-9Z]*")


def _tree(root: Path) -> dict[str, str]:
    """Every file of a report, with what differs between any two runs blanked: timings,
    creation times, this run's seconds in the index."""
    out = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and path.name != ".xpoint-report.lock":
            text = _WHEN.sub("WHEN", _TIMED.sub(r"\1T", path.read_text(errors="replace")))
            out[str(path.relative_to(root))] = re.sub(r"failed, [0-9.]+ s<", "failed, T s<", text)
    return out


@pytest.mark.slow
def test_two_process_report_equals_one_process(tmp_path: Path) -> None:
    """`torchrun -m xpoint report`: rank 0 holds the folder and writes the index, each rank
    explains and renders its batches of shapes (18 shapes: batch 0-15 on rank 0, 16-17 on
    rank 1). Every file (each shape's page, explanation and done.json, the gallery, the
    manifest, index.html, report.json) equals one process's but for what differs between any
    two runs (timings, creation times) and report.json's `run.world_size`."""
    from xpoint.testing import make_tiny_checkpoint, toy_split

    toy_split(tmp_path / "val.h5", shapes=18, seed=9)
    make_tiny_checkpoint(tmp_path / "tiny.pt")
    for where in ("one", "two"):  # the same files (their hashes are in the report)
        (tmp_path / where).mkdir()
        for name in ("val.h5", "tiny.pt"):
            (tmp_path / where / name).write_bytes((tmp_path / name).read_bytes())
    common = ["-m", "xpoint", "report", "tiny.pt", "--data", "val.h5", "--workers", "0"]
    common += ["--no-png", "-q", "--out", "out"]
    one = _python(common, tmp_path / "one")
    assert one.returncode == 0, one.stderr[-3000:]
    two = _torchrun(common, tmp_path / "two")
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = json.loads(one.stdout), json.loads(two.stdout)  # rank 0 alone prints
    for summary in (a, b):
        assert summary["shapes"] == summary["rendered"] == 18 and summary["failed"] == []
        summary.pop("seconds"), summary.pop("explain_seconds")
    assert a == b
    files_a, files_b = _tree(tmp_path / "one" / "out"), _tree(tmp_path / "two" / "out")
    assert sorted(files_a) == sorted(files_b) and len(files_a) > 18 * 3
    files_a.pop("report.json"), files_b.pop("report.json")
    assert [k for k in files_a if files_a[k] != files_b[k]] == []
    ra, rb = (
        json.loads((tmp_path / w / "out" / "report.json").read_text()) for w in ("one", "two")
    )
    assert (ra["run"].pop("world_size"), rb["run"].pop("world_size")) == (1, 2)
    for record in (ra, rb):
        record["run"].pop("seconds"), record["run"].pop("explain_seconds")
        record["provenance"].pop("created")
        for row in record["shapes"]:
            row.pop("render_s"), row.pop("explain_s")
    assert ra == rb


_COUNTING_AUDIT = """
import json, os, sys
from xpoint.cli import main
from xpoint.explain.audit import run as audit_run

seen = []
add = audit_run._StreamingPass.add
audit_run._StreamingPass.add = lambda self, batch: (seen.append(batch["index"]), add(self, batch))
code = main(sys.argv[1:])
with open(f"batches-{os.environ.get('RANK', 'single')}.json", "w") as f:
    json.dump(seen, f)
sys.exit(code)
"""


@pytest.mark.slow
def test_two_process_audit_equals_one_process(tmp_path: Path) -> None:
    """`torchrun -m xpoint audit` (stability, faithfulness on the first 16 shapes, suppression
    all on): rank 0 measures batches 0, 2, 4 and rank 1 batches 1, 3 of 18 shapes; the merged
    pass gives the audit one process gives: audit.csv byte for byte, audit.json and audit.html
    but for their creation time."""
    from xpoint.testing import make_tiny_checkpoint, toy_split

    toy_split(tmp_path / "val.h5", shapes=18, seed=9)
    make_tiny_checkpoint(tmp_path / "tiny.pt")
    script = tmp_path / "audit.py"
    script.write_text(textwrap.dedent(_COUNTING_AUDIT))
    common = [str(script), "audit", "tiny.pt", "--data", "val.h5", "--batch-size", "4", "-q"]
    one = _python([*common, "--out", "one"], tmp_path)
    assert one.returncode == 0, one.stderr[-3000:]
    two = _torchrun([*common, "--out", "two"], tmp_path)
    assert two.returncode == 0, two.stderr[-3000:]
    assert two.stdout.replace("two/", "one/") == one.stdout  # rank 0 alone prints
    batches = {r: json.loads((tmp_path / f"batches-{r}.json").read_text()) for r in "01"}
    assert [b[0] for b in batches["0"]] == [0, 8, 16] and [b[0] for b in batches["1"]] == [4, 12]
    assert (tmp_path / "one" / "audit.csv").read_bytes() == (
        tmp_path / "two/audit.csv"
    ).read_bytes()
    html = [_WHEN.sub("WHEN", (tmp_path / w / "audit.html").read_text()) for w in ("one", "two")]
    assert html[0] == html[1]
    a, b = (json.loads((tmp_path / w / "audit.json").read_text()) for w in ("one", "two"))
    a["provenance"].pop("created"), b["provenance"].pop("created")
    assert a == b and a["data"]["shapes"] == 18 and a["faithfulness"]["overall"]["pairs"] > 0
