"""How long `xpoint explain` takes: whole processes, 20 shapes in one process, one figure.

    .venv/bin/python bench/bench_explain.py                        # the shipped example model
    .venv/bin/python bench/bench_explain.py --old /tmp/old --threads default,1

Whole process (median and min of `--repeat` runs, wall clock): the interpreter's own start-up
(`python -c pass`), `import torch`, `xpoint --help`, and the exact commands

    python -m xpoint explain MODEL SHAPE --json -q             # no files written
    python -m xpoint explain MODEL SHAPE --out DIR -q          # explanation.json, .png, .html
    python -m xpoint explain MODEL S1 ... SN --out DIR -q --overwrite   # N shapes, one process

on a 2048-point synthetic mug (.npy), with torch's default threads and/or `OMP_NUM_THREADS=T`.
In one process, through the library (the same calls `xpoint explain` makes per shape): load the
model once, then for each of 20 synthetic shapes (`generate_shape`, 2048 points, several
categories) `load_shape`, `explain_shape` and `write_explanation_files` (JSON, PNG, HTML); the
first shape pays the lazy imports (matplotlib, jinja2), the table gives it apart and the median
of the other 19 ("per shape beyond start-up"). Apart, `render_explanation_png` of the mug
(median of 5 after a warm-up; its panels counted). The N-shape command gives the cost per
shape beyond start-up as (its median - the one-shape median) / (N - 1). With `--old ROOT`
every measurement also runs with the code of ROOT (an older checkout), alternating with this
one, in the same sitting; the explanation.json files of the two are compared (timings and the
creation time removed).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _fixtures import ROOT, checkouts, explanation_docs_equal, load_average, run_in, thread_env

MANY = "xpoint explain MODEL S1 ... SN --out DIR -q"

CATEGORIES = ("Mug", "Bottle", "Knife", "Chair", "Bowl", "Scissors", "Door", "Hat", "Bag", "Vase")

_IN_PROCESS = r"""
import json, statistics, sys, time
from pathlib import Path
t0 = time.perf_counter()
from xpoint.checkpoint import load_model
from xpoint.data.shapes import load_shape
from xpoint.explain.explanation import explain_shape
from xpoint.reports.explanation_page import write_explanation_files
from xpoint.reports.figures import render_explanation_png
model, ckpt = load_model(sys.argv[1])
out, shapes = Path(sys.argv[2]), sys.argv[3:]
start = time.perf_counter() - t0
per_shape, per_shape_cpu = [], []
for i, path in enumerate(shapes):
    t, c = time.perf_counter(), time.process_time()
    expl = explain_shape(model, ckpt, load_shape(path))
    write_explanation_files(expl, out / f"s{i}")
    per_shape.append(time.perf_counter() - t)
    per_shape_cpu.append(time.process_time() - c)
expl = explain_shape(model, ckpt, load_shape(shapes[0]))
png, png_cpu = [], []
for i in range(6):
    c = time.process_time()
    png.append(render_explanation_png(expl, out / f"png{i}.png"))
    png_cpu.append(time.process_time() - c)
png, png_cpu = png[1:], png_cpu[1:]
panels = 2 + (expl.labels is not None)
for aff in expl.data["affordances"]:
    top = aff["prototypes"][0]["prototype"] if aff["prototypes"] else None
    panels += 1 + min(3, len(expl.examples.get(top, [])))
print(json.dumps({"start_s": start, "per_shape_s": per_shape, "per_shape_cpu_s": per_shape_cpu,
                  "png_s": png, "png_cpu_s": png_cpu, "panels": panels}))
"""


def _shapes(folder: Path, count: int) -> list[Path]:
    from xpoint.data.synth import generate_shape

    paths = []
    for i in range(count):
        path = folder / f"shape{i:02d}.npy"
        cat = CATEGORIES[i % len(CATEGORIES)]
        np.save(path, generate_shape(cat, i, num_points=2048).points)
        paths.append(path)
    return paths


def _explanations_equal(a: Path, b: Path) -> tuple[bool, bool]:
    """(identical, identical apart from the scene warnings): `explanation_docs_equal`."""
    docs = [json.loads(p.read_text(encoding="utf-8")) for p in (a, b)]
    return explanation_docs_equal(*docs)


def _both(pairs: list[tuple[bool, bool]]) -> str:
    strict, loose = all(p[0] for p in pairs), all(p[1] for p in pairs)
    return f"{strict} (apart from the scene warnings: {loose})"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the tables (or JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--repeat", type=int, default=3, help="runs of each whole process")
    parser.add_argument("--shapes", type=int, default=20, help="shapes in one process")
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    parser.add_argument("--threads", default="default", help="comma list: default and/or N")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    model = str(args.model.resolve())
    roots = checkouts(args.old)
    whole: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    inproc: dict[str, dict[str, Any]] = {}
    same: dict[str, bool] = {}
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-explain-") as tmp:
        folder = Path(tmp)
        shapes = _shapes(folder, args.shapes)
        mug = str(shapes[0])
        commands = {
            "python -c pass": ["-c", "pass"],
            "python -c 'import torch'": ["-c", "import torch"],
            "xpoint --help": ["-m", "xpoint", "--help"],
            "xpoint explain MODEL SHAPE --json -q": ["-m", "xpoint", "explain", model, mug]
            + ["--json", "-q"],
        }
        for threads in args.threads.split(","):
            env = thread_env(threads)
            for label, cmd in commands.items():
                for _ in range(args.repeat):
                    for name, root in roots:  # alternate: the load drifts
                        key = f"{label} | {name} | {threads}"
                        wall, proc = run_in(root, cmd, env)
                        whole.setdefault(key, []).append(wall)
                        cpu.setdefault(key, []).append(proc.cpu_s)
            for _ in range(args.repeat):
                for name, root in roots:
                    out = folder / f"out-{name}-{threads}"
                    cmd = ["-m", "xpoint", "explain", model, mug, "--out", str(out), "-q"]
                    cmd.append("--overwrite") if out.exists() else None
                    key = f"xpoint explain MODEL SHAPE --out DIR -q | {name} | {threads}"
                    wall, proc = run_in(root, cmd, env)
                    whole.setdefault(key, []).append(wall)
                    cpu.setdefault(key, []).append(proc.cpu_s)
            for _ in range(args.repeat):
                for name, root in roots:
                    out = folder / f"many-{name}-{threads}"
                    cmd = ["-m", "xpoint", "explain", model, *map(str, shapes), "--out", str(out)]
                    cmd += ["-q", "--overwrite"]
                    key = f"{MANY} | {name} | {threads}"
                    wall, proc = run_in(root, cmd, env)
                    whole.setdefault(key, []).append(wall)
                    cpu.setdefault(key, []).append(proc.cpu_s)
            if args.old is not None:
                a, b = (folder / f"many-{n}-{threads}" for n in ("new", "old"))
                pairs = [
                    _explanations_equal(
                        a / f"{p.stem}.explanation" / "explanation.json",
                        b / f"{p.stem}.explanation" / "explanation.json",
                    )
                    for p in shapes
                ]
                same[f"{threads} (xpoint explain of {len(shapes)} shapes)"] = _both(pairs)
            for name, root in roots:
                out = folder / f"inproc-{name}-{threads}"
                cmd = ["-c", _IN_PROCESS, model, str(out), *map(str, shapes)]
                _, proc = run_in(root, cmd, env)
                inproc[f"{name} | {threads}"] = json.loads(proc.stdout.strip().splitlines()[-1])
            if args.old is not None:
                a, b = (folder / f"inproc-{n}-{threads}" for n in ("new", "old"))
                same[threads] = _both(
                    [
                        _explanations_equal(
                            a / f"s{i}" / "explanation.json", b / f"s{i}" / "explanation.json"
                        )
                        for i in range(len(shapes))
                    ]
                )
    report = {
        "model": model,
        "load_average_1min_end": load_average(),
        "whole_process_s": whole,
        "whole_process_cpu_s": cpu,
        "in_process": inproc,
        "explanation_json_identical": same,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    _print_tables(report, args.shapes)
    return 0


def _print_tables(report: dict[str, Any], shapes: int) -> None:
    load = report["load_average_1min_end"]
    print(f"model {Path(report['model']).name}; load average at the end {load:.1f}")
    print("| whole process | code | threads | median s | min s | median CPU s |")
    print("|---|---|---|---:|---:|---:|")
    for key, values in report["whole_process_s"].items():
        label, name, threads = key.split(" | ")
        cpu = statistics.median(report["whole_process_cpu_s"][key])
        print(
            f"| `{label}` | {name} | {threads} | {statistics.median(values):.2f} "
            f"| {min(values):.2f} | {cpu:.2f} |"
        )
    print()
    print(
        f"`{MANY}` (N = {shapes}) per shape beyond start-up: (median of N shapes - median of one "
        "shape with `--out`) / (N - 1)"
    )
    print("| code | threads | wall s | CPU s |")
    print("|---|---|---:|---:|")
    for key, values in report["whole_process_s"].items():
        label, name, threads = key.split(" | ")
        if label != MANY:
            continue
        one = f"xpoint explain MODEL SHAPE --out DIR -q | {name} | {threads}"
        med = statistics.median
        wall = (med(values) - med(report["whole_process_s"][one])) / max(1, shapes - 1)
        cpu = med(report["whole_process_cpu_s"][key]) - med(report["whole_process_cpu_s"][one])
        print(f"| {name} | {threads} | {wall:.3f} | {cpu / max(1, shapes - 1):.3f} |")
    print()
    print(
        f"| {shapes} shapes in one process | code | threads | start-up + model s | first shape s "
        "| per shape beyond start-up s (median; CPU s) | explanation.png s (median; CPU s) "
        "| panels |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|")
    med = statistics.median
    for key, r in report["in_process"].items():
        name, threads = key.split(" | ")
        rest = f"{med(r['per_shape_s'][1:]):.3f}; {med(r['per_shape_cpu_s'][1:]):.3f}"
        png = f"{med(r['png_s']):.3f}; {med(r['png_cpu_s']):.3f}"
        print(
            f"| explain + JSON/PNG/HTML | {name} | {threads} | {r['start_s']:.2f} "
            f"| {r['per_shape_s'][0]:.2f} | {rest} | {png} | {r['panels']} |"
        )
    for threads, ok in report["explanation_json_identical"].items():
        print(f"explanation.json of all shapes identical old/new ({threads} threads): {ok}")


if __name__ == "__main__":
    sys.exit(main())
