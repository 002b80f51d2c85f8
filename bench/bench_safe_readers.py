"""What the untrusted-input checks cost: the safe pickle reader against plain `pickle.load`,
and `open_checked`'s HDF5 checks.

    .venv/bin/python bench/bench_safe_readers.py [--shapes 400] [--points 2048] [--repeat 3]

Writes a `full_shape_*` pickle of S shapes (the official structure: 18 label arrays a shape) and
an xpoint `.h5` of the same shapes in a temporary folder, then prints a table: best of
`--repeat` runs of each reader, in seconds, and MB/s of pickle file.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=400)
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)

    from xpoint.data.h5 import open_checked, write_dataset
    from xpoint.data.pickles import write_full_shape_pickle
    from xpoint.data.safe_pickle import load_pickle, scan_pickle

    rng = np.random.default_rng(0)
    s, n = args.shapes, args.points
    coords = rng.normal(size=(s, n, 3)).astype(np.float32)
    labels = rng.uniform(size=(s, n, 18)).astype(np.float32)
    ids, cats = [f"s{i}" for i in range(s)], ["Chair"] * s
    with tempfile.TemporaryDirectory() as tmp:
        pkl = write_full_shape_pickle(Path(tmp) / "full_shape_bench.pkl", coords, labels, ids, cats)
        h5 = write_dataset(Path(tmp) / "bench.h5", coords, labels, ids, cats)
        size = pkl.stat().st_size

        def plain() -> None:
            with open(pkl, "rb") as f:
                pickle.load(f)

        def scan() -> None:
            with open(pkl, "rb") as f:
                scan_pickle(f, size)

        r = args.repeat
        rows = [
            ("pickle.load (unsafe, reference)", _best(plain, r)),
            ("safe_pickle.scan_pickle (opcode scan only)", _best(scan, r)),
            ("safe_pickle.load_pickle (scan + stand-ins)", _best(lambda: load_pickle(pkl), r)),
            ("h5.open_checked (links, storage, sizes)", _best(lambda: open_checked(h5).close(), r)),
        ]
    print(f"command: {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    load = os.getloadavg()[0]
    print(f"pickle: {s} shapes x {n} points, {size / 1e6:.1f} MB; load average {load:.2f}")
    print(f"| {'reader':<44} | {'best s':>8} | {'MB/s':>8} |")
    print(f"|{'-' * 46}|{'-' * 10}|{'-' * 10}|")
    for name, seconds in rows:
        rate = f"{size / 1e6 / seconds:8.0f}" if "pickle" in name else f"{'':>8}"
        print(f"| {name:<44} | {seconds:8.3f} | {rate} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
