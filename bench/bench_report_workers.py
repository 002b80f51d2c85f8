"""`xpoint report --workers 1` against `--workers 2`, interleaved, as whole processes.

    .venv/bin/python bench/bench_report_workers.py                  # 200 synthetic val shapes
    .venv/bin/python bench/bench_report_workers.py --rounds 3 --no-png
    .venv/bin/python bench/bench_report_workers.py --rounds 3 --no-png --old /tmp/before

`bench_report.py` runs its configurations one after the other, so on a machine whose speed
drifts within minutes (this project's does, by up to 1.9x) its 1- and 2-worker rows can be
minutes apart. Here each round runs the exact command

    python -m xpoint report MODEL --data VAL.h5 --out DIR --limit S --workers K -q [--no-png]

with K = 1, then K = 2, into a fresh folder each time (start-up, model loading and writing
included), and prints shapes per second per run and the medians. Without `--data`, `xpoint data
synth --val S` writes the shapes (seed 0, 2048 points). With `--old ROOT` every round runs
both worker counts with this checkout's code, then with ROOT's (an older checkout), so the two
are compared in the same minutes.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from _fixtures import checkouts, load_average, run_in, synth_split
from _tools import add_report_arguments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_arguments(parser)
    parser.add_argument("--no-png", action="store_true")
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    args = parser.parse_args(argv)
    flags = ["--no-png"] if args.no_png else []
    codes = checkouts(args.old)
    speeds: dict[tuple[str, int], list[float]] = {(c, k): [] for c, _ in codes for k in (1, 2)}
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-workers-") as tmp:
        folder = Path(tmp)
        data = args.data or synth_split(folder, "val", args.shapes)
        print(f"model {args.model.name}; {args.shapes} shapes; {' '.join(flags) or 'with PNGs'}")
        print("| round | code | workers | shapes/s | wall s | CPU s | load |")
        print("|---:|---|---:|---:|---:|---:|---:|")
        for r in range(args.rounds):
            for code, root in codes:
                for workers in (1, 2):
                    out = folder / f"report-{r}-{code}-{workers}"
                    load = load_average()
                    command = ["-m", "xpoint", "report", str(args.model.resolve()), "--data",
                               str(data), "--out", str(out), "--limit", str(args.shapes),
                               "--workers", str(workers), "-q", *flags]  # fmt: skip
                    wall, proc = run_in(root, command)
                    speeds[code, workers].append(args.shapes / wall)
                    print(
                        f"| {r} | {code} | {workers} | {args.shapes / wall:.2f} | {wall:.1f} | "
                        f"{proc.cpu_s:.1f} | {load:.1f} |"
                    )
    print()
    for code, _ in codes:
        one, two = (statistics.median(speeds[code, k]) for k in (1, 2))
        faster = sum(b > a for a, b in zip(speeds[code, 1], speeds[code, 2]))
        print(
            f"{code}: median shapes/s: 1 worker {one:.2f}, 2 workers {two:.2f}; "
            f"2 workers faster in {faster} of {args.rounds} rounds"
        )
    if args.old is not None:
        for k in (1, 2):
            wins = sum(a > b for a, b in zip(speeds["new", k], speeds["old", k]))
            print(f"{k} worker(s): new faster than old in {wins} of {args.rounds} rounds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
