"""Throughput of `xpoint report`: shapes per second with and without PNGs, 1 and K workers.

    .venv/bin/python bench/bench_report.py                     # builds a model and a split
    .venv/bin/python bench/bench_report.py --model examples/models/xpointnet_pn2_synth.pt \\
        --data val.h5 --shapes 24

Each configuration runs the exact command

    python -m xpoint report MODEL --data VAL.h5 --out DIR --limit S -q [--no-png] [--workers K]

into a fresh folder, and is timed as a whole process (wall clock, so interpreter start-up, model
loading and the index are included); shapes/s = S / wall. The report's own summary gives the
time spent explaining (the model forward and the explanation, main process) apart from
rendering. A last run repeats the first configuration into its folder, where every shape is
already done: the cost of a resumed run. Apart, `render_explanation_png` of the first shape is
timed in process (median of 3, wall and CPU seconds, and per panel), since the machine may be
shared and CPU time is the steadier number.

Without `--model`, an untrained model of `--preset` (default cpu-small) at `--points` points
(default 2048) is projected onto 8 random shapes (top-k 5), so its checkpoint carries a
projection record of realistic size;
without `--data`, S synthetic labelled shapes of the model's point count are written. Timings
do not depend on the weights.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _fixtures import projected_model

ROOT = Path(__file__).resolve().parents[1]


def _split(folder: Path, model: Path, shapes: int, seed: int) -> Path:
    """`shapes` labelled mugs-like clouds (cylinder + handle) of the model's point count."""
    from xpoint.checkpoint import load_checkpoint
    from xpoint.data.h5 import write_dataset

    n = int(load_checkpoint(model)["config"]["data"]["num_points"])
    rng = np.random.default_rng(seed)
    coords = np.empty((shapes, n, 3), np.float32)
    labels = np.zeros((shapes, n, 18), np.float32)
    for s in range(shapes):
        handle = rng.random(n) < 0.2
        t = rng.uniform(0, 2 * np.pi, n)
        y = rng.uniform(-0.5, 0.5, n)
        r = 0.3 + 0.2 * rng.random()
        coords[s] = np.stack([r * np.cos(t), y, r * np.sin(t)], 1)
        u = rng.uniform(-np.pi / 2, np.pi / 2, handle.sum())
        coords[s, handle] = np.stack(
            [r + 0.25 * np.cos(u), 0.25 * np.sin(u), 0.04 * rng.normal(size=handle.sum())], 1
        )
        labels[s, handle, 0] = 1.0  # grasp
        labels[s, ~handle, 7] = 1.0  # wrap_grasp
    return write_dataset(
        folder / "val.h5", coords, labels, [f"v{i}" for i in range(shapes)], ["Mug"] * shapes
    )


def _figure_time(model: Path, data: Path, repeat: int = 3) -> dict[str, Any]:
    """Median wall and CPU seconds of `render_explanation_png` for the first shape, per panel."""
    from xpoint.explain.explanation import explain_shape
    from xpoint.reports.figures import render_explanation_png
    from xpoint.reports.report import list_shapes, load_source

    from xpoint.checkpoint import load_model

    net, ckpt = load_model(model)
    src = list_shapes(data, limit=1)[0]
    expl = explain_shape(net, ckpt, load_source(src), index=src.index)
    affordances = len(expl.data["affordances"])
    panels = 2 + (expl.labels is not None)  # point-cloud panels: prediction, truth, familiarity
    for aff in expl.data["affordances"]:
        top = aff["prototypes"][0]["prototype"] if aff["prototypes"] else None
        panels += 1 + min(3, len(expl.examples.get(top, [])))  # heatmap + training examples
    with tempfile.TemporaryDirectory() as tmp:
        render_explanation_png(expl, Path(tmp) / "warm.png")
        walls, cpus = [], []
        for i in range(repeat):
            c0 = time.process_time()
            walls.append(render_explanation_png(expl, Path(tmp) / f"e{i}.png"))
            cpus.append(time.process_time() - c0)
    wall, cpu = sorted(walls)[repeat // 2], sorted(cpus)[repeat // 2]
    return {
        "points": int(len(expl.points)),
        "affordance_rows": affordances,
        "panels": panels,
        "wall_s": wall,
        "cpu_s": cpu,
        "wall_per_panel_s": wall / panels,
        "cpu_per_panel_s": cpu / panels,
    }


def _run(cmd: list[str]) -> tuple[float, dict[str, Any]]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return wall, json.loads(proc.stdout)


def main(argv: list[str] | None = None) -> int:
    """Run the configurations and print a Markdown table (or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="a checkpoint to report with")
    parser.add_argument("--data", type=Path, default=None, help="an .h5 split or shape folder")
    parser.add_argument("--preset", default="cpu-small", help="preset of the built model")
    parser.add_argument(
        "--points",
        type=int,
        default=2048,
        help="points per shape of the built model and split (default 2048)",
    )
    parser.add_argument("--shapes", type=int, default=12, help="shapes per run (--limit)")
    parser.add_argument("--workers", type=int, default=2, help="K of the parallel runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="xpoint-bench-report-") as tmp:
        folder = Path(tmp)
        model = args.model or projected_model(folder, args.preset, args.seed, args.points)
        data = args.data or _split(folder, model, args.shapes, args.seed)
        base = [
            sys.executable,
            "-m",
            "xpoint",
            "report",
            str(model),
            "--data",
            str(data),
            "--limit",
            str(args.shapes),
            "-q",
        ]
        configs = [
            ("PNG + HTML, 1 worker", []),
            ("HTML only (--no-png), 1 worker", ["--no-png"]),
            (f"PNG + HTML, {args.workers} workers", ["--workers", str(args.workers)]),
            (f"HTML only, {args.workers} workers", ["--no-png", "--workers", str(args.workers)]),
        ]
        rows = []
        for i, (name, extra) in enumerate(configs):
            out = folder / f"report{i}"
            cmd = [*base, "--out", str(out), *extra]
            wall, summary = _run(cmd)
            rows.append(
                {
                    "config": name,
                    "command": " ".join(["xpoint", *cmd[3:]]),
                    "shapes": summary["shapes"],
                    "rendered": summary["rendered"],
                    "wall_s": wall,
                    "shapes_per_s": summary["rendered"] / wall,
                    "in_process_s": summary["seconds"],
                    "explain_s": summary["explain_seconds"],
                }
            )
        figure = _figure_time(model, data)
        wall, summary = _run([*base, "--out", str(folder / "report0")])
        rows.append(
            {
                "config": "resumed (all done), 1 worker",
                "command": "same as the first",
                "shapes": summary["shapes"],
                "rendered": summary["rendered"],
                "wall_s": wall,
                "shapes_per_s": None,
                "in_process_s": summary["seconds"],
                "explain_s": summary["explain_seconds"],
            }
        )
    result = {
        "machine": f"{platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, {platform.platform()}",
        "load_average_1min": os.getloadavg()[0],
        "model": str(args.model or f"untrained {args.preset}"),
        "rows": rows,
        "explanation_png": figure,
    }
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    print(
        f"{result['machine']}; load average {result['load_average_1min']:.1f}; model "
        f"{result['model']}; {args.shapes} shapes"
    )
    print("| configuration | shapes/s | wall s | of which explaining s |")
    print("|---|---:|---:|---:|")
    for r in rows:
        rate = "–" if r["shapes_per_s"] is None else f"{r['shapes_per_s']:.2f}"
        print(f"| {r['config']} | {rate} | {r['wall_s']:.1f} | {r['explain_s']:.1f} |")
    f = result["explanation_png"]
    print(
        f"explanation.png of one {f['points']}-point shape ({f['affordance_rows']} affordance "
        f"rows, {f['panels']} panels): {f['wall_s']:.2f} s wall, {f['cpu_s']:.2f} s CPU; "
        f"{f['wall_per_panel_s']:.3f} s wall / {f['cpu_per_panel_s']:.3f} s CPU per panel"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
