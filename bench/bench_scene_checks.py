"""CPU milliseconds of the scene checks every explained shape goes through (`scene_warnings`:
the RANSAC plane, the DBSCAN clusters), this checkout against an older one, alternating.

    .venv/bin/python bench/bench_scene_checks.py --old /tmp/before --rounds 3

Each round runs, for this checkout then for `--old` (each in a fresh process with its code on
`PYTHONPATH`), `xpoint.data.scans.scene_warnings` on every shape of DATA (the first 5 left
out as warm-up) and on 8 denser random clouds (20,000 points, the checks' cap), and prints
the median CPU milliseconds (`time.process_time`) per cloud of each, with the plane search
(`plane_inliers`) alone beside it, and whether the warnings are the same as `--old`'s. Without
`--data`, `xpoint data synth --val S` writes the shapes (seed 0, 2048 points).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from _fixtures import checkouts, run_in, synth_split

CHILD = """
import json, statistics, sys, time
import h5py, numpy as np
from xpoint.data import scans
with h5py.File(sys.argv[1], "r") as f:
    clouds = [np.asarray(f["coords"][i], dtype=np.float64) for i in range(len(f["coords"]))]
rng = np.random.default_rng(0)
dense = [rng.normal(size=(20000, 3)) * [1.0, 1.0, 0.3] for _ in range(8)]
def timed(fn, items, skip):
    times, out = [], []
    for c in items:
        t = time.process_time()
        out.append(fn(c))
        times.append(time.process_time() - t)
    return statistics.median(times[skip:]), out
res = {}
for name, items, skip in (("shapes", clouds, 5), ("dense", dense, 1)):
    warn_s, warns = timed(scans.scene_warnings, items, skip)
    plane_s, _ = timed(scans.plane_inliers, items, skip)
    res[name] = {"warnings": warn_s, "plane": plane_s, "text": warns}
print(json.dumps(res))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="an .h5 split (default: synth)")
    parser.add_argument("--shapes", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-scene-") as tmp:
        data = args.data or synth_split(Path(tmp), "val", args.shapes)
        print(f"{data.name}: scene_warnings, CPU ms per cloud (median)")
        print("| round | code | shapes: checks | shapes: plane | dense: checks | dense: plane "
              "| same warnings as old |")  # fmt: skip
        print("|---:|---|---:|---:|---:|---:|---|")
        for r in range(args.rounds):
            got = {}
            for code, root in checkouts(args.old):
                _, result = run_in(root, ["-c", CHILD, str(data)])
                got[code] = json.loads(result.stdout.strip().splitlines()[-1])
                g = got[code]
                same = (
                    "-"
                    if code != "old"
                    else str(all(got["new"][k]["text"] == g[k]["text"] for k in g))
                )
                cells = [1000 * g[k][m] for k in ("shapes", "dense") for m in ("warnings", "plane")]
                print(f"| {r} | {code} | " + " | ".join(f"{c:.1f}" for c in cells) + f" | {same} |",
                      flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
