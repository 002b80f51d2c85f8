"""Audit the prototypes of the shipped example model on a few synthetic shapes, from Python.

    python examples/audit_a_model.py [--shapes 6] [--out DIR] [--model MODEL.pt]

Writes a small synthetic split (`xpoint.testing.make_synthetic_split`: shapes with known
affordance regions), audits every prototype on it (`xpoint.audit`: purity, consistency,
stability, dead and duplicate prototypes, deletion / insertion faithfulness), prints the typed
summary's headline numbers and the least pure prototypes, and writes audit.csv / .json / .html
into `--out` (default: demo-out/audit_a_model). A real audit uses the validation split:
`xpoint.audit(ckpt, "data/synth/val.h5")`.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import xpoint
from xpoint.reports.audit_page import write_audit_files
from xpoint.testing import make_synthetic_split

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default=str(HERE / "models" / "xpointnet_pn2_synth.pt"))
    parser.add_argument("--shapes", type=int, default=6, help="synthetic shapes to audit on")
    parser.add_argument("--out", default="demo-out/audit_a_model")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args(argv)

    ckpt = xpoint.load(args.model)
    with tempfile.TemporaryDirectory() as tmp:
        split = make_synthetic_split(tmp, n_train=1, n_val=args.shapes, num_points=512, seed=7)
        result = xpoint.audit(ckpt, split, device=args.device, top_k=3, faithfulness_shapes=1)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_audit_files(result, out, title=f"Prototype audit of {Path(args.model).name}")

    summary = result.record  # xpoint.records.AuditSummary
    counts, means = summary.counts, summary.means
    print(
        f"{counts['prototypes']} prototypes on {summary.data['shapes']} shapes: "
        f"mean purity {means['purity']:.3f}, consistent {counts['consistent']}/"
        f"{counts['consistency_defined']}, dead {counts['dead']}, "
        f"duplicate clusters {counts['duplicate_clusters']}"
    )
    table = result.table.sort_values("purity", na_position="last")
    print("least pure prototypes:")
    for row in table.head(3).itertuples():
        purity = "n/a" if math.isnan(row.purity) else f"{row.purity:.2f}"
        print(f"  prototype {row.prototype} ({row.affordance}): purity {purity}, mu {row.mu:.2f}")
    prov = summary.provenance
    print(f"audited {prov['model']} (sha256 {prov['model_sha256'][:12]}...)")
    print(f"wrote {out / 'audit.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
