"""Wall time of one `xpoint` command line per thread setting, interleaved in fresh processes.

    .venv/bin/python bench/bench_threads.py -- explain examples/models/xpointnet_pn2_synth.pt \\
        examples/shapes/mug.npy --json -q
    .venv/bin/python bench/bench_threads.py --variants untuned,1,2 --rounds 5 -- evaluate \\
        MODEL.pt --data VAL.h5 --json -q

Each round runs the command once per variant, in a fresh process (so a change in the machine's
load hits all variants alike): ``N`` appends ``--threads N``; ``default`` adds nothing (the
command's default from `xpoint.tuning`); ``untuned`` runs it with ``XPOINT_TUNING=0`` (torch's
defaults). The table gives the best and the median wall time of the whole process (start-up
included) per variant. This is how the per-command defaults in `xpoint.tuning.DEFAULT_THREADS`
are chosen.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(variant: str, command: list[str]) -> float | str:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env["PYTHONPATH"] = str(ROOT)
    argv = [sys.executable, "-m", "xpoint", *command]
    if variant == "untuned":
        env["XPOINT_TUNING"] = "0"
    elif variant != "default":
        argv += ["--threads", variant]
    tic = time.perf_counter()
    proc = subprocess.run(argv, env=env, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode not in (0, 3):
        return (proc.stderr or proc.stdout).strip().splitlines()[-1:][0]
    return time.perf_counter() - tic


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", default="1,2,default", help="default: %(default)s")
    p.add_argument("--rounds", type=int, default=3, help="default: %(default)s")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the xpoint arguments")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the xpoint command after --")
    variants = [v for v in args.variants.split(",") if v]
    times: dict[str, list[float]] = {v: [] for v in variants}
    errors: dict[str, str] = {}
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load_start = os.getloadavg()[0]
    for r in range(args.rounds):
        for variant in variants:
            result = _run(variant, command)
            if isinstance(result, str):
                errors[variant] = result
            else:
                times[variant].append(result)
            print(f"# round {r + 1} {variant}: {result}", file=sys.stderr, flush=True)
    print(
        f"# {started}, {args.rounds} interleaved rounds, load average {load_start:.1f} at the "
        f"start and {os.getloadavg()[0]:.1f} at the end on {os.cpu_count()} CPUs"
    )
    print(f"# command: python -m xpoint {' '.join(command)} [--threads N]")
    print("| variant | best s | median s | runs |")
    print("|---|---|---|---|")
    for variant in variants:
        ok = times[variant]
        if not ok:
            print(f"| {variant} | n/a | n/a | {errors.get(variant, '')} |")
            continue
        print(f"| {variant} | {min(ok):.2f} | {statistics.median(ok):.2f} | {len(ok)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
