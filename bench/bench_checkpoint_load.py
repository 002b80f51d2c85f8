"""Time what loading a checkpoint costs, stage by stage (the start-up of every command).

    OMP_NUM_THREADS=1 python bench/bench_checkpoint_load.py [MODEL] [--repeat 5]

Stages: the structure scan of its pickles (`xpoint.checkpoint._scan_structure`), read whole
(the default since xpoint 0.4) or streamed from the zip (the earlier code, re-enacted here),
`torch.load(weights_only=True)`, and the whole `load_checkpoint` and `load_model`. Prints the
best and the median of `--repeat` runs, in seconds, with the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _streamed_scan(path: Path) -> None:
    from xpoint.data.safe_pickle import scan_pickle

    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if info.filename.endswith(".pkl"):
                with archive.open(info) as f:
                    scan_pickle(f, info.file_size, strict=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "model", nargs="?", default=str(ROOT / "examples/models/xpointnet_pn2_synth.pt")
    )
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    import torch

    from xpoint.checkpoint import _scan_structure, load_checkpoint, load_model

    path = Path(args.model)
    stages: dict[str, Callable[[], object]] = {
        "scan, read whole (now)": lambda: _scan_structure(path),
        "scan, streamed (before)": lambda: _streamed_scan(path),
        "torch.load(weights_only)": lambda: torch.load(path, map_location="cpu", weights_only=True),
        "load_checkpoint": lambda: load_checkpoint(path),
        "load_model": lambda: load_model(path),
    }
    print(f"model: {path} ({path.stat().st_size / 1e6:.1f} MB)  load average {os.getloadavg()}")
    print(f"{'stage':<26} {'best s':>8} {'median s':>9}")
    for name, fn in stages.items():
        times = []
        for _ in range(args.repeat):
            tic = time.perf_counter()
            fn()
            times.append(time.perf_counter() - tic)
        print(f"{name:<26} {min(times):>8.3f} {statistics.median(times):>9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
