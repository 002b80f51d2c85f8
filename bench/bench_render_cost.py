"""CPU seconds of one report shape's files (`render_shape`) without PNGs, this checkout against
an older one, alternating.

    .venv/bin/python bench/bench_render_cost.py --old /tmp/before --rounds 2

Each round runs, for this checkout then for `--old` (each in a fresh process with its code on
`PYTHONPATH`), `build_report(MODEL, DATA, DIR, limit=S, png=False, workers=0)` with
`xpoint.reports.report.render_shape` wrapped in a `time.process_time` counter, and prints the
median and mean CPU milliseconds per shape, the first 5 shapes left out (warm-up). Without
`--data`, `xpoint data synth --val S` writes the shapes (seed 0, 2048 points).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from _fixtures import checkouts, run_in, synth_split
from _tools import add_report_arguments

CHILD = """
import json, statistics, sys, tempfile, time
from pathlib import Path
import xpoint.reports.report as rep
times = []
inner = rep.render_shape
def timed(job):
    t = time.process_time()
    try:
        return inner(job)
    finally:
        times.append(time.process_time() - t)
rep.render_shape = timed
model, data, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
with tempfile.TemporaryDirectory() as d:
    rep.build_report(model, data, Path(d) / "r", limit=limit, png=False, workers=0)
kept = times[5:]
print(json.dumps({"median": statistics.median(kept), "mean": statistics.fmean(kept)}))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_arguments(parser)
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    parser.set_defaults(shapes=60, rounds=2)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-render-") as tmp:
        data = args.data or synth_split(Path(tmp), "val", args.shapes)
        print(f"model {args.model.name}; {args.shapes} shapes; --no-png; CPU ms per shape")
        print("| round | code | median | mean |")
        print("|---:|---|---:|---:|")
        for r in range(args.rounds):
            for code, root in checkouts(args.old):
                cmd = ["-c", CHILD, str(args.model), str(data), str(args.shapes)]
                _, result = run_in(root, cmd)
                got = json.loads(result.stdout.strip().splitlines()[-1])
                print(f"| {r} | {code} | {1000 * got['median']:.1f} | {1000 * got['mean']:.1f} |",
                      flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
