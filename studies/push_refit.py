"""How the push's (mu, sigma) refit moves health and metrics, from one run's pre-push model.

    python studies/push_refit.py runs/study-cpu-small/cells/proto/seed0 --data data/synth \
        --out docs/push-refit-cpu-small.md

Loads the cell's `run/unprojected.pt` (the model just before its final push), and for each refit
(`cap`, `class`, `owned`, `match`) repeats what training does after the last epoch: push onto the
same training shapes, 5 last-layer epochs (`xpoint.prototype_schedule`), then measures prototype
health and metrics on the selection holdout (what a choice may use) and on val over the
annotated points (reported only). Writes a Markdown table with the exact command.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    from torch.utils.data import Subset

    from xpoint import prototype_schedule as schedule
    from xpoint.checkpoint import checkpoint_config, load_checkpoint, load_model
    from xpoint.config import replace
    from xpoint.data.h5 import ShapeDataset
    from xpoint.evaluate import AnnotatedPoints, evaluate_model
    from xpoint.health import prototype_health
    from xpoint.train import projection_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cell", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--refits", default="cap,class,owned,match")
    args = ap.parse_args()
    source = args.cell / "run" / "unprojected.pt"
    cfg = checkpoint_config(load_checkpoint(source))
    push_set = projection_set(cfg, args.data)
    prov = load_checkpoint(args.cell / "run" / "last.pt", allow_resume_state=True)["provenance"]
    held = prov["data"]["selection"]["indices"]
    select = Subset(ShapeDataset(args.data / "train.h5", cfg.data.num_points, seed=cfg.seed), held)
    val = AnnotatedPoints(args.data / "val.h5", cfg.data.num_points, cfg.seed)
    rows = []
    for refit in args.refits.split(","):
        model, _ = load_model(source, device="cpu")
        run_cfg = replace(cfg, train=replace(cfg.train, push_refit=refit))
        before = prototype_health(model, select, batch_size=32)
        info = schedule.push(model, push_set, run_cfg, device="cpu", dead=before["dead"])
        schedule.last_layer(model, push_set, run_cfg, device="cpu", epoch=cfg.train.epochs)
        health = prototype_health(model, select, batch_size=32, sources=info["duplicate_sources"])
        sel = evaluate_model(model, select, batch_size=32, progress=False)
        rep = evaluate_model(model, val, batch_size=32, progress=False)
        rows.append(
            {
                "refit": refit,
                "health": health["counts"],
                "purity": health["purity"],
                "selection": {k: sel[k] for k in ("mIoU", "mAP", "mAUC")},
                "val": {k: rep[k] for k in ("mIoU", "mAP", "mAUC", "mIoU_19")},
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    command = "python " + " ".join(sys.argv)
    lines = [
        f"# Push refit ablation (`{args.cell}`)",
        "",
        "From the run's model just before its final push: push with each refit, 5 last-layer "
        "epochs, then health and metrics on the selection holdout (what may choose) and val over "
        "the annotated points (reported only). In %; health counts of 57 prototypes.",
        "",
        "```bash",
        command,
        "```",
        "",
        "| refit | dead | duplicate clusters | flat | purity | holdout mIoU | holdout mAP "
        "| val mIoU | val mAP | val mAUC | val mIoU (19) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        h, s, v = r["health"], r["selection"], r["val"]
        lines.append(
            f"| {r['refit']} | {h['dead']} | {h['duplicate_clusters']} | {h['flat']} | "
            f"{r['purity']:.2f} | {100 * s['mIoU']:.1f} | {100 * s['mAP']:.1f} | "
            f"{100 * v['mIoU']:.1f} | {100 * v['mAP']:.1f} | {100 * v['mAUC']:.1f} | "
            f"{100 * v['mIoU_19']:.1f} |"
        )
    args.out.write_text("\n".join(lines) + "\n")
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
    val.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
