"""Throughput of `xpoint report`: shapes per second with and without PNGs, 1 and K workers.

    .venv/bin/python bench/bench_report.py                     # 200 synthetic val shapes
    .venv/bin/python bench/bench_report.py --old /tmp/old --shapes 24 --threads default,1

Each configuration runs the exact command

    python -m xpoint report MODEL --data VAL.h5 --out DIR --limit S -q [--no-png] [--workers K]

into a fresh folder, and is timed as a whole process (wall clock, so interpreter start-up, model
loading and the index are included); shapes/s = S / wall. The report's own summary gives the
time spent explaining (the model forward and the explanation, main process) apart from
rendering. A last run repeats the first configuration into its folder, where every shape is
already done: the cost of a resumed run. With `--old ROOT` each command also runs with the code
of ROOT (an older checkout) right after this checkout's, in the same sitting; the shapes'
explanation.json are compared (timings and creation times removed) and their PNGs pixel by
pixel (mean absolute difference in 8-bit levels, and the share of pixels off by more than 48).
Apart, `render_explanation_png` of the first shape is timed in process (median of 3 after a
warm-up, wall and CPU seconds, and per panel), since the machine may be shared and CPU time is
the steadier number.

Defaults: the shipped example model, and `xpoint data synth --val S` (seed 0, 2048 points) as
the data. `--model` / `--data` take others; `--build-model` builds an untrained `--preset`
model at `--points` points projected onto 8 random shapes instead (timings do not depend on the
weights).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _fixtures import (
    ROOT,
    checkouts,
    explanation_docs_equal,
    load_average,
    projected_model,
    run_in,
    synth_split,
    thread_env,
)

_FIGURE = r"""
import json, sys, time
from xpoint.checkpoint import load_model
from xpoint.explain.explanation import explain_shape
from xpoint.reports.figures import render_explanation_png
from xpoint.reports.report import list_shapes, load_source
net, ckpt = load_model(sys.argv[1])
src = list_shapes(sys.argv[2], limit=1)[0]
expl = explain_shape(net, ckpt, load_source(src), index=src.index)
panels = 2 + (expl.labels is not None)
for aff in expl.data["affordances"]:
    top = aff["prototypes"][0]["prototype"] if aff["prototypes"] else None
    panels += 1 + min(3, len(expl.examples.get(top, [])))
render_explanation_png(expl, sys.argv[3] + "/warm.png")
walls, cpus = [], []
for i in range(3):
    c0 = time.process_time()
    walls.append(render_explanation_png(expl, sys.argv[3] + f"/e{i}.png"))
    cpus.append(time.process_time() - c0)
print(json.dumps({"points": len(expl.points), "affordance_rows": len(expl.data["affordances"]),
                  "panels": panels, "wall_s": sorted(walls)[1], "cpu_s": sorted(cpus)[1]}))
"""


def _compare(new: Path, old: Path) -> dict[str, Any]:
    """explanation.json identical (minus times; and minus the scene warnings, see
    `explanation_docs_equal`) and PNG pixel differences, over all shapes."""
    import matplotlib.image as mpimg

    same, same_but_warnings, diffs, bad, pngs = True, True, [], [], 0
    for path in sorted((new / "shapes").glob("*/explanation.json")):
        other = old / path.relative_to(new)
        docs = [json.loads(p.read_text(encoding="utf-8")) for p in (path, other)]
        strict, loose = explanation_docs_equal(*docs)
        same, same_but_warnings = same and strict, same_but_warnings and loose
    for path in sorted((new / "shapes").glob("*/*.png")):
        if not (old / path.relative_to(new)).is_file():
            continue  # a picture the old code does not make (the report's thumbnail.png)
        a = np.round(mpimg.imread(path)[..., :3] * 255.0)
        b = np.round(mpimg.imread(old / path.relative_to(new))[..., :3] * 255.0)
        d = np.abs(a - b).max(axis=-1) if a.shape == b.shape else np.full(1, 255.0)
        diffs.append(float(d.mean()))
        bad.append(float((d > 48).mean()))
        pngs += 1
    return {
        "explanation_json_identical": same,
        "explanation_json_identical_apart_from_scene_warnings": same_but_warnings,
        "pngs": pngs,
        "png_mean_abs_diff_max": max(diffs) if diffs else None,
        "png_share_over_48_max": max(bad) if bad else None,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the configurations and print a Markdown table (or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--build-model", action="store_true", help="build a projected model")
    parser.add_argument("--data", type=Path, default=None, help="an .h5 split or shape folder")
    parser.add_argument("--preset", default="cpu-small", help="preset of the built model")
    parser.add_argument("--points", type=int, default=2048, help="points of the built model")
    parser.add_argument("--shapes", type=int, default=200, help="shapes per run (--limit)")
    parser.add_argument("--workers", type=int, default=2, help="K of the parallel runs")
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    parser.add_argument("--threads", default="default", help="comma list: default and/or N")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    rows: list[dict[str, Any]] = []
    figures: dict[str, Any] = {}
    compare: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-report-") as tmp:
        folder = Path(tmp)
        model = args.model.resolve()
        if args.build_model:
            model = projected_model(folder, args.preset, args.seed, args.points)
        data = args.data or synth_split(folder, "val", args.shapes)
        base = ["-m", "xpoint", "report", str(model), "--data", str(data)]
        base += ["--limit", str(args.shapes), "-q"]
        configs = [
            ("PNG + HTML, 1 worker", []),
            ("HTML only (--no-png), 1 worker", ["--no-png"]),
            (f"PNG + HTML, {args.workers} workers", ["--workers", str(args.workers)]),
            (f"HTML only, {args.workers} workers", ["--no-png", "--workers", str(args.workers)]),
            ("resumed (all done), 1 worker", None),
        ]
        for threads in args.threads.split(","):
            env = thread_env(threads)
            for i, (config, extra) in enumerate(configs):
                for name, root in checkouts(args.old):
                    out = folder / f"report-{name}-{threads}-{i if extra is not None else 0}"
                    cmd = [*base, "--out", str(out), *(extra or [])]
                    load = load_average()
                    wall, proc = run_in(root, cmd, env)
                    summary = json.loads(proc.stdout)
                    rows.append(
                        {
                            "config": config,
                            "code": name,
                            "threads": threads,
                            "command": "xpoint " + " ".join(cmd[2:]),
                            "shapes": summary["shapes"],
                            "rendered": summary["rendered"],
                            "wall_s": wall,
                            "cpu_s": proc.cpu_s,
                            "shapes_per_s": None if extra is None else summary["rendered"] / wall,
                            "explain_s": summary["explain_seconds"],
                            "load_average_1min": load,
                        }
                    )
            if args.old is not None:
                compare[threads] = _compare(
                    folder / f"report-new-{threads}-0", folder / f"report-old-{threads}-0"
                )
            for name, root in checkouts(args.old):
                figure_dir = folder / f"figure-{name}-{threads}"
                figure_dir.mkdir()
                cmd = ["-c", _FIGURE, str(model), str(data), str(figure_dir)]
                out = run_in(root, cmd, env)[1].stdout.strip().splitlines()[-1]
                figures[f"{name} | {threads}"] = json.loads(out)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, {platform.platform()}",
        "model": str(model),
        "rows": rows,
        "explanation_png": figures,
        "old_vs_new": compare,
    }
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    _print(result, args.shapes)
    return 0


def _print(result: dict[str, Any], shapes: int) -> None:
    print(f"{result['machine']}; model {Path(result['model']).name}; {shapes} shapes")
    print(
        "| configuration | code | threads | shapes/s | wall s | CPU s | of which explaining s "
        "| load |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for r in result["rows"]:
        rate = "–" if r["shapes_per_s"] is None else f"{r['shapes_per_s']:.2f}"
        print(
            f"| {r['config']} | {r['code']} | {r['threads']} | {rate} | {r['wall_s']:.1f} "
            f"| {r['cpu_s']:.1f} "
            f"| {r['explain_s']:.1f} | {r['load_average_1min']:.1f} |"
        )
    for key, f in result["explanation_png"].items():
        print(
            f"explanation.png ({key}) of one {f['points']}-point shape ({f['affordance_rows']} "
            f"affordance rows, {f['panels']} panels): {f['wall_s']:.3f} s wall, "
            f"{f['cpu_s']:.3f} s CPU"
        )
    for threads, c in result["old_vs_new"].items():
        print(f"old vs new ({threads} threads): {c}")


if __name__ == "__main__":
    sys.exit(main())
