"""Collect `studies/push_refit.py` results (its JSON lines) and the study's own cap cells into one
table: docs/push-refit-cpu-small.md.

    python studies/push_refit_table.py --study runs/study-cpu-small \
        --results runs/refit-seed0.log docs/push-refit-cpu-small-seed1.json ... \
        --out docs/push-refit-cpu-small.md

A results file is either push_refit.py's `.json` (a list) or its stdout (one JSON object per
line, prefixed by the seed as `seedN.log` in the name). The `cap` rows of seeds without a
push_refit.py `cap` result come from the study cells (`metrics.jsonl` after the push for the
holdout and health, `val.json` for val): the same computation, since the cells pushed with `cap`.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    text = path.read_text()
    if path.suffix == ".json":
        return json.loads(text)
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", type=Path, required=True)
    ap.add_argument("--results", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    table: dict[tuple[int, str], dict] = {}
    for path in args.results:
        seed = int(re.search(r"seed(\d+)", path.name).group(1))
        for row in _rows(path):
            table[(seed, row["refit"])] = row
    for seed in sorted({s for s, _ in table}):
        if (seed, "cap") in table:
            continue
        cell = args.study / "cells" / "proto" / f"seed{seed}"
        last = json.loads((cell / "run" / "metrics.jsonl").read_text().splitlines()[-1])
        val = json.loads((cell / "val.json").read_text())
        table[(seed, "cap")] = {
            "refit": "cap",
            "health": {k: last["health"][k] for k in ("dead", "duplicate_clusters", "flat")},
            "purity": last["health"]["purity"],
            "selection": last["selection"],
            "val": {k: val[k] for k in ("mIoU", "mAP", "mAUC", "mIoU_19")},
        }
    lines = [
        "# Push refit ablation (cpu-small study, prototypical cells)",
        "",
        "From each run's model just before its final push (`unprojected.pt`): push with the "
        "refit, 5 last-layer epochs (`studies/push_refit.py`), then prototype health and metrics "
        "on the selection holdout (40 training shapes: what may choose) and on val over the "
        "annotated points (200 shapes: reported only). `cap` is what the study's cells did. "
        "Selection score = mean of holdout mIoU and mAP. In %; health of 57 prototypes.",
        "",
        "```bash",
        "python " + " ".join(sys.argv),
        "```",
        "",
        "| seed | refit | dead | duplicate clusters | flat | purity | holdout mIoU | holdout mAP "
        "| selection score | val mIoU | val mAP | val mAUC | val mIoU (19) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (seed, refit), r in sorted(table.items()):
        h, s, v = r["health"], r["selection"], r["val"]
        score = 50 * (s["mIoU"] + s["mAP"])
        lines.append(
            f"| {seed} | {refit} | {h['dead']} | {h['duplicate_clusters']} | {h['flat']} | "
            f"{r['purity']:.2f} | {100 * s['mIoU']:.1f} | {100 * s['mAP']:.1f} | {score:.1f} | "
            f"{100 * v['mIoU']:.1f} | {100 * v['mAP']:.1f} | {100 * v['mAUC']:.1f} | "
            f"{100 * v['mIoU_19']:.1f} |"
        )
    args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
