"""The prototype health each study cell's run logged on its own selection holdout at its last
epoch (after the final push): a purity estimate that selection may use, unlike val's audit.

    python studies/holdout_health.py runs/study-cpu-small-head-levers [VARIANT ...]

Reads `cells/VARIANT/seedS/run/metrics.jsonl` (the `health` record of `xpoint train`: dead,
duplicate clusters, flat and the purity estimate on the held-out training shapes, see
`xpoint.health`) and prints a Markdown row per variant: the purity per seed and its mean, and
the dead count per seed. Nothing is trained or evaluated.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any


def last_health(metrics: Path) -> dict[str, Any] | None:
    """The last `health` record of a run's metrics.jsonl; None for a run without prototypes."""
    records = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    health = [r["health"] for r in records if r.get("health")]
    return health[-1] if health else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="a study's --out folder")
    ap.add_argument("variants", nargs="*", help="variants (default: every prototypical one)")
    args = ap.parse_args(argv)
    cells = args.study / "cells"
    names = args.variants or sorted(p.name for p in cells.iterdir() if p.is_dir())
    print(f"`python {' '.join(shlex.quote(a) for a in sys.argv)}`\n")
    print("| variant | holdout purity per seed | mean | dead per seed |")
    print("|---|---|---:|---|")
    for name in names:
        runs = sorted((cells / name).glob("seed*/run/metrics.jsonl"))
        health = [h for h in map(last_health, runs) if h is not None]
        if not health:
            continue
        purity = [float(h["purity"]) for h in health]
        dead = [int(h["dead"]) for h in health]
        mean = sum(purity) / len(purity)
        print(f"| {name} | {', '.join(f'{p:.3f}' for p in purity)} | {mean:.3f} | {dead} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
