"""What the bench scripts share: a model to time, and running a command against this checkout or
an older one side by side (run them as `python bench/<script>.py`, which puts this folder on
sys.path).

An older checkout to compare with, e.g. the commit before the job speed-ups:

    git worktree add /tmp/old d33dc02        # or: git archive d33dc02 | tar -x -C /tmp/old
    .venv/bin/python bench/bench_audit.py --old /tmp/old
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _tools import ROOT


def projected_model(folder: Path, preset: str, seed: int, points: int | None = None) -> Path:
    """An untrained `preset` model (at `points` points, default the preset's) projected onto 8
    random shapes (top-k 5): the cost of explaining and reporting, without training first."""
    import torch

    from xpoint.checkpoint import load_checkpoint, save_checkpoint, write_checkpoint_dict
    from xpoint.config import resolve_config
    from xpoint.data.h5 import ShapeDataset, write_dataset
    from xpoint.explain.projection import apply_projection, project_prototypes
    from xpoint.models import build_model

    overrides = [] if points is None else [f"data.num_points={points}"]
    cfg = resolve_config(preset, overrides=overrides)
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    path = save_checkpoint(folder / "model.pt", model, cfg)
    rng = np.random.default_rng(seed)
    n = cfg.data.num_points
    labels = (rng.random((8, n, 18)) > 0.9).astype(np.float32)
    split = write_dataset(
        folder / "proj.h5",
        rng.normal(size=(8, n, 3)).astype(np.float32),
        labels,
        [f"s{i}" for i in range(8)],
        ["Mug"] * 8,
    )
    result = project_prototypes(model, ShapeDataset(split), top_k=5, batch_size=8, progress=False)
    write_checkpoint_dict(path, apply_projection(load_checkpoint(path), result))
    return path


def synth_split(folder: Path, split: str, shapes: int) -> Path:
    """`xpoint data synth` (seed 0, 2048 points) with `shapes` shapes in `split` ("train" or
    "val") and one in the other, under `folder/synth`; the path of `split`'s .h5 file."""
    counts = {"train": "1", "val": "1", split: str(shapes)}
    synth = ["-m", "xpoint", "data", "synth", "--out", str(folder / "synth")]
    run_in(ROOT, [*synth, "--train", counts["train"], "--val", counts["val"], "-q"])
    return folder / "synth" / f"{split}.h5"


def checkouts(old: Path | None) -> list[tuple[str, Path]]:
    """[("new", this checkout)] plus ("old", `old`) when given."""
    roots = [("new", ROOT)]
    if old is not None:
        old = Path(old).resolve()
        if not (old / "xpoint" / "__init__.py").is_file():
            raise SystemExit(f"{old}: not an xpoint checkout (no xpoint/__init__.py)")
        roots.append(("old", old))
    return roots


def run_in(
    root: Path, args: list[str], env: dict[str, str] | None = None, check: bool = True
) -> tuple[float, subprocess.CompletedProcess]:
    """Run `python ARGS` with `root`'s code (PYTHONPATH and working folder); (wall s, result).

    The process's CPU seconds (user + system, its children included) are in `result.cpu_s`:
    on a shared machine they are the steadier number.
    """
    import resource

    full_env = {**os.environ, "PYTHONWARNINGS": "ignore", "PYTHONPATH": str(root), **(env or {})}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, env=full_env, cwd=root
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc.cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if check and proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} in {root} failed ({proc.returncode}): {proc.stderr}")
    return wall, proc


def thread_env(threads: str) -> dict[str, str]:
    """'default' -> {} (torch's own choice); a number -> OMP_NUM_THREADS."""
    return {} if threads == "default" else {"OMP_NUM_THREADS": str(int(threads))}


def explanation_docs_equal(a: Any, b: Any) -> tuple[bool, bool]:
    """Two explanation.json documents: (identical apart from timings, creation times, the
    command line and xpoint's version string, and identical apart from those and the
    scene-check warnings). The older
    code's open3d RANSAC ran on several threads and found a slightly different dominant plane
    from run to run (so its "a single plane holds N%" warning varied between two runs of the
    same code); the second answer compares everything else."""

    def strip(obj: Any, warnings: bool) -> Any:
        if isinstance(obj, dict):
            out = {}
            for k, v in obj.items():
                if k in ("timing_s", "created", "command") or (not warnings and k == "warnings"):
                    continue  # "command": provenance's command line names the output folder
                if k == "versions" and isinstance(v, dict):
                    v = {name: ver for name, ver in v.items() if name != "xpoint"}
                if not warnings and k == "summary" and isinstance(v, str):
                    v = "\n".join(x for x in v.splitlines() if not x.startswith("Warning: "))
                out[k] = strip(v, warnings)
            return out
        if isinstance(obj, list):
            return [strip(v, warnings) for v in obj]
        return obj

    return (
        json.dumps(strip(a, True)) == json.dumps(strip(b, True)),
        json.dumps(strip(a, False)) == json.dumps(strip(b, False)),
    )


def load_average() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
