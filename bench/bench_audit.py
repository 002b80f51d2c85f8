"""How long `xpoint audit` takes on S labelled shapes, with this checkout and an older one.

    .venv/bin/python bench/bench_audit.py                              # 200 synthetic val shapes
    .venv/bin/python bench/bench_audit.py --old /tmp/old --threads default,1

Each row is the exact command

    python -m xpoint audit MODEL --data VAL.h5 --out DIR --overwrite -q --limit S

run as a whole process (wall clock: start-up, model, data loading, the audit, the HTML page;
and its CPU seconds, user + system, the steadier number on a shared machine),
with torch's default threads or `OMP_NUM_THREADS=T`. With `--old ROOT`, the same command runs
with the code of ROOT (an older checkout) right after, in the same sitting, and the two
`audit.json` (without "provenance", which holds times and paths) and `audit.csv` are compared
byte for byte. Without `--data`, `xpoint data synth --val S` writes the shapes (seed 0, 2048
points; the model resamples them to its own point count). Default model: the shipped example.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from _fixtures import ROOT, checkouts, load_average, run_in, synth_split, thread_env


def _audit_json(folder: Path) -> str:
    doc = json.loads((folder / "audit.json").read_text(encoding="utf-8"))
    doc.pop("provenance", None)
    return json.dumps(doc)


def main(argv: list[str] | None = None) -> int:
    """Run the configurations and print a Markdown table (or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--data", type=Path, default=None, help="a labelled .h5 split")
    parser.add_argument("--shapes", type=int, default=200, help="shapes audited (--limit)")
    parser.add_argument("--old", type=Path, default=None, help="an older checkout to compare")
    parser.add_argument("--threads", default="default", help="comma list: default and/or N")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    model = args.model.resolve()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="xpoint-bench-audit-") as tmp:
        folder = Path(tmp)
        data = args.data or synth_split(folder, "val", args.shapes)
        for threads in args.threads.split(","):
            outputs = {}
            for name, root in checkouts(args.old):
                out = folder / f"audit-{name}-{threads}"
                cmd = ["-m", "xpoint", "audit", str(model), "--data", str(data), "--out"]
                cmd += [str(out), "--overwrite", "-q", "--limit", str(args.shapes)]
                load = load_average()
                wall, proc = run_in(root, cmd, thread_env(threads))
                outputs[name] = (_audit_json(out), (out / "audit.csv").read_bytes())
                rows.append(
                    {
                        "code": name,
                        "root": str(root),
                        "threads": threads,
                        "shapes": args.shapes,
                        "wall_s": wall,
                        "cpu_s": proc.cpu_s,
                        "shapes_per_s": args.shapes / wall,
                        "load_average_1min": load,
                        "command": "xpoint " + " ".join(cmd[2:]),
                    }
                )
            if "old" in outputs:
                same = outputs["old"] == outputs["new"]
                for r in rows[-2:]:
                    r["outputs_identical"] = same
    if args.json:
        print(json.dumps({"rows": rows}, indent=2))
        return 0
    print(f"model {model.name}; {args.shapes} shapes; command: {rows[0]['command']}")
    print("| code | threads | wall s | CPU s | shapes/s | load avg | audit.json/csv identical |")
    print("|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        same = {True: "yes", False: "NO", None: "–"}[r.get("outputs_identical")]
        print(
            f"| {r['code']} | {r['threads']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} "
            f"| {r['shapes_per_s']:.2f} "
            f"| {r['load_average_1min']:.1f} | {same} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
