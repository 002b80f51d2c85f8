"""`xpoint train` epoch time as users get it: each configuration is the real command line.

    .venv/bin/python bench/bench_train.py                       # all configurations, best of 3
    .venv/bin/python bench/bench_train.py --before /tmp/xpoint-before --rounds 3

Every run is the exact command

    [ENV] python -m xpoint train --data DIR --out RUN --epochs E -q [--threads N] SETTINGS

in a fresh process and a fresh run folder; the epoch time is the ``seconds`` of each epoch in
its ``metrics.jsonl`` (training and validation of that epoch, as the CLI reports it), and the
best epoch of the run is kept (the first one includes warm-up). The configurations are
interleaved: round r runs each configuration once, so a change in the machine's load hits
them alike; the table keeps the best of the rounds, plus the median of the per-round best.

Configurations (``--configs``):

* ``before``: the tree given with ``--before DIR`` (an older checkout; e.g. ``git archive``
  of the commit before the tuning), run with its own CLI and torch's defaults.
* ``untuned``: this tree with ``XPOINT_TUNING=0`` (torch's defaults: all cores, default
  OpenMP wait policy, glibc's default allocator): the model code alone.
* ``default``: this tree as a user runs it (`xpoint.tuning`: the allocator, the passive wait
  policy, the command's default thread count).
* ``threads1`` / ``threads2``: ``default`` with ``--threads 1`` / ``--threads 2``.

Settings (``--setting``): ``small`` is ``--preset cpu-small`` (SSG at half width, 512 points,
batch 16); ``ssg`` is ``--backbone pointnet2_ssg --batch-size 8`` at 2048 points (the model
benchmark's training row); ``baseline`` is ``ssg`` with ``--baseline`` (the plain head).
A synthetic dataset (``xpoint data synth``) of ``--train``/``--val`` shapes is written once.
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

ROOT = Path(__file__).resolve().parents[1]

SETTINGS = {
    "small": ["--preset", "cpu-small"],
    "ssg": ["--backbone", "pointnet2_ssg", "--batch-size", "8"],
    "baseline": ["--backbone", "pointnet2_ssg", "--batch-size", "8", "--baseline"],
}
CONFIGS = {
    "before": ({"XPOINT_TUNING": "0"}, []),
    "untuned": ({"XPOINT_TUNING": "0"}, []),
    "default": ({}, []),
    "threads1": ({}, ["--threads", "1"]),
    "threads2": ({}, ["--threads", "2"]),
}


def _env(src: Path, extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env["PYTHONPATH"] = str(src)
    env.update(extra)
    return env


def _synth(folder: Path, train: int, val: int, points: int) -> Path:
    data = folder / "data"
    cmd = [sys.executable, "-m", "xpoint", "data", "synth", "--out", str(data), "-q"]
    cmd += ["--train", str(train), "--val", str(val), "--points", str(points)]
    subprocess.run(cmd, check=True, env=_env(ROOT, {}), cwd=ROOT, capture_output=True)
    return data


def _run(src: Path, config: str, setting: str, data: Path, out: Path, epochs: int) -> dict:
    extra_env, flags = CONFIGS[config]
    cmd = [sys.executable, "-m", "xpoint", "train", "--data", str(data), "--out", str(out)]
    cmd += ["--epochs", str(epochs), "-q", *SETTINGS[setting], *flags]
    tic = time.perf_counter()
    proc = subprocess.run(cmd, env=_env(src, extra_env), cwd=src, capture_output=True, text=True)
    wall = time.perf_counter() - tic
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": tail[0], "command": cmd}
    lines = (out / "metrics.jsonl").read_text().splitlines()
    epochs_s = [float(json.loads(line)["seconds"]) for line in lines if line.strip()]
    return {"epoch_s": min(epochs_s), "epochs_s": epochs_s, "wall_s": wall, "command": cmd}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, default=None, help="an older tree (config before)")
    p.add_argument(
        "--configs",
        default="before,untuned,default,threads1,threads2",
        help="comma-separated, see the docstring (default: %(default)s; before needs --before)",
    )
    p.add_argument("--settings", default="small,ssg", help="small, ssg, baseline")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (best is kept)")
    p.add_argument("--epochs", type=int, default=2, help="epochs per run (default: 2)")
    p.add_argument("--train", type=int, default=96, help="training shapes (default: 96)")
    p.add_argument("--val", type=int, default=16, help="validation shapes (default: 16)")
    p.add_argument("--points", type=int, default=2048, help="points per shape (default: 2048)")
    p.add_argument("--json", type=Path, default=None, help="also write the raw results here")
    args = p.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    if "before" in configs and args.before is None:
        configs.remove("before")
    settings = [s for s in args.settings.split(",") if s]
    unknown = sorted(set(configs) - set(CONFIGS)) + sorted(set(settings) - set(SETTINGS))
    if unknown:
        p.error(f"unknown configuration or setting: {', '.join(unknown)}")

    results: dict[tuple[str, str], list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-train-") as tmp:
        folder = Path(tmp)
        data = _synth(folder, args.train, args.val, args.points)
        started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
        load_start = os.getloadavg()
        for r in range(args.rounds):
            for setting in settings:
                for config in configs:
                    src = args.before if config == "before" else ROOT
                    out = folder / f"run-{setting}-{config}-{r}"
                    res = _run(src, config, setting, data, out, args.epochs)
                    results.setdefault((setting, config), []).append(res)
                    shown = res.get("error") or f"{res['epoch_s']:.2f} s/epoch"
                    print(f"# round {r + 1} {setting} {config}: {shown}", file=sys.stderr)
        load_end = os.getloadavg()

    print(f"# {started}, {args.rounds} interleaved rounds, {args.epochs} epochs per run,")
    print(f"# {args.train} train / {args.val} val synthetic shapes of {args.points} points;")
    print(
        f"# load average {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end, "
        f"on {os.cpu_count()} CPUs"
    )
    print("| setting | config | best s/epoch | median s/epoch | train shapes / epoch s | runs |")
    print("|---|---|---|---|---|---|")
    for (setting, config), runs in results.items():
        ok = [r["epoch_s"] for r in runs if "error" not in r]
        if not ok:
            print(f"| {setting} | {config} | n/a | n/a | n/a | {runs[0]['error']} |")
            continue
        best, median = min(ok), statistics.median(ok)
        print(
            f"| {setting} | {config} | {best:.2f} | {median:.2f} | {args.train / best:.1f} "
            f"| {len(ok)} |"
        )
    for (setting, config), runs in results.items():
        cmd = runs[0]["command"]
        env = " ".join(f"{k}={v}" for k, v in CONFIGS[config][0].items())
        shown = " ".join(["python", *cmd[1:]])
        print(f"# {setting} {config}: {env + ' ' if env else ''}{shown}")
    if args.json:
        args.json.write_text(
            json.dumps([{"setting": s, "config": c, "runs": v} for (s, c), v in results.items()])
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
