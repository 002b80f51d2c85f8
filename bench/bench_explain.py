"""How long `xpoint explain` takes for one 2048-point shape: whole process and per step.

    .venv/bin/python bench/bench_explain.py                        # builds a projected model
    .venv/bin/python bench/bench_explain.py --model examples/models/xpointnet_pn2_synth.pt

Whole process: the wall time of `python -m xpoint explain MODEL SHAPE --json -q` (no PNG/HTML:
`--json` without `--out` writes no files), with torch's default threads and with
`OMP_NUM_THREADS=1`, next to the interpreter's own start-up (`python -c pass`) and
`import torch`, so what xpoint adds beyond start-up can be read off. For the in-process numbers
at one thread, run the script itself under `OMP_NUM_THREADS=1`.
In process: the first ("cold", lazy imports included) and the median of the following ("warm")
calls of each step: load_model, load_shape, preprocess, forward, explanation assembly, and, apart,
write_explanation_files (the PNG and HTML that the plain command also writes).

Without `--model`, an untrained model of `--preset` (default cpu-small, the shipped example's
preset) is built and projected onto a few random shapes, so its checkpoint carries a projection
record of the size a real one has. Timings do not depend on the weights.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _fixtures import projected_model

ROOT = Path(__file__).resolve().parents[1]


def _shape(folder: Path, points: int, seed: int) -> Path:
    """A synthetic mug of `points` points (unit-sphere normalised), as `.npy`."""
    from xpoint.data.synth import generate_shape

    path = folder / "mug.npy"
    np.save(path, generate_shape("Mug", seed, num_points=points).points)
    return path


def _wall(cmd: list[str], repeat: int, **env_extra: str) -> list[float]:
    times = []
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **env_extra}
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
        times.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return times


def _in_process(model_path: Path, shape: Path, repeat: int, folder: Path) -> dict[str, Any]:
    steps: dict[str, list[float]] = {}

    def add(name: str, seconds: float) -> None:
        steps.setdefault(name, []).append(seconds)

    for i in range(repeat + 1):
        from xpoint.explain.explanation import explain_shape, summary_text
        from xpoint.reports.explanation_page import write_explanation_files

        from xpoint.checkpoint import load_model
        from xpoint.data.shapes import load_shape

        t0 = time.perf_counter()
        model, ckpt = load_model(model_path)
        add("load_model", time.perf_counter() - t0)
        t0 = time.perf_counter()
        loaded = load_shape(shape)
        add("load_shape", time.perf_counter() - t0)
        t0 = time.perf_counter()
        expl = explain_shape(model, ckpt, loaded)
        total = time.perf_counter() - t0
        for key in ("preprocess", "forward", "explain"):
            add(key, expl.data["provenance"]["timing_s"][key])
        add("explain_shape (total)", total)
        t0 = time.perf_counter()
        json.dumps(summary_text(expl))
        add("summary_text", time.perf_counter() - t0)
        t0 = time.perf_counter()
        write_explanation_files(expl, folder / f"out{i}")
        add("write_explanation_files (png+html)", time.perf_counter() - t0)
    return {
        name: {
            "cold": values[0],
            "warm_median": statistics.median(values[1:]) if len(values) > 1 else None,
        }
        for name, values in steps.items()
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table (or JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="a checkpoint to time")
    parser.add_argument("--shape", type=Path, default=None, help="a shape file to explain")
    parser.add_argument("--preset", default="cpu-small", help="preset of the built model")
    parser.add_argument("--points", type=int, default=2048, help="points of the built shape")
    parser.add_argument("--repeat", type=int, default=5, help="timed repetitions")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        model = args.model or projected_model(folder, args.preset, seed=0)
        shape = args.shape or _shape(folder, args.points, seed=0)
        py = sys.executable
        explain = [py, "-m", "xpoint", "explain", str(model), str(shape), "--json", "-q"]
        whole = {
            "python -c pass": _wall([py, "-c", "pass"], args.repeat),
            "python -c 'import torch'": _wall([py, "-c", "import torch"], args.repeat),
            "xpoint explain --json": _wall(explain, args.repeat),
            "xpoint explain --json, OMP_NUM_THREADS=1": _wall(
                explain, args.repeat, OMP_NUM_THREADS="1"
            ),
        }
        steps = _in_process(model, shape, args.repeat, folder)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    import torch

    report = {
        "model": str(args.model or f"untrained {args.preset}, projected"),
        "torch_threads": torch.get_num_threads(),
        "shape_points": args.points if args.shape is None else None,
        "cpus": os.cpu_count(),
        "load_average_1min": load,
        "whole_process_s": {
            k: {"median": statistics.median(v), "min": min(v)} for k, v in whole.items()
        },
        "in_process_s": steps,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"model: {report['model']}; cpus {report['cpus']}, torch threads in process "
        f"{report['torch_threads']}, load average {load:.1f}"
    )
    print(f"{'whole process':<40} {'median s':>9} {'min s':>8}")
    for name, v in report["whole_process_s"].items():
        print(f"{name:<40} {v['median']:>9.3f} {v['min']:>8.3f}")
    print(f"{'in process (step)':<40} {'cold s':>9} {'warm s':>8}")
    for name, v in steps.items():
        warm = "-" if v["warm_median"] is None else f"{v['warm_median']:.4f}"
        print(f"{name:<40} {v['cold']:>9.4f} {warm:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
