"""The benchmark's metrics of trained models on training shapes their runs never saw.

    python studies/unseen_metrics.py MODEL.pt [MODEL.pt ...] [--unseen 400:800]

Every MODEL is a checkpoint of a run trained with `data.max_train_shapes` <= the start of
`--unseen`; the metrics (over the models' input points, `xpoint.evaluate`) are on that range of
the run's training file, which the run never trained on, selected on or pushed onto, so they
may choose between recipes (val stays for reporting); prototype models add their health
(`xpoint.health`: purity, dead prototypes, duplicate clusters) there. One markdown row per
model.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import torch
from torch.utils.data import Subset

from xpoint.checkpoint import checkpoint_config, load_model
from xpoint.data.h5 import ShapeDataset
from xpoint.evaluate import evaluate_model
from xpoint.health import prototype_health


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", type=Path, nargs="+")
    ap.add_argument("--data", type=Path, default=Path("data/synth/train.h5"))
    ap.add_argument("--unseen", default="400:800", help="START:STOP shapes of the training file")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    lo, hi = (int(v) for v in args.unseen.split(":"))
    print(f"`python {' '.join(shlex.quote(a) for a in sys.argv)}`\n")
    print(
        "| model | mIoU | mAP | mAUC | mIoU (19) | mAP (19) | mAUC (19) | purity | dead | "
        "duplicate clusters |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for path in args.models:
        model, ckpt = load_model(path)
        cfg = checkpoint_config(ckpt)
        if cfg.data.max_train_shapes is None or lo < cfg.data.max_train_shapes:
            raise SystemExit(f"{path}: its run trained on shapes {lo}-{hi - 1}")
        unseen = Subset(ShapeDataset(args.data, num_points=cfg.data.num_points), range(lo, hi))
        m = evaluate_model(model, unseen, batch_size=32, progress=False)
        keys = ("mIoU", "mAP", "mAUC", "mIoU_19", "mAP_19", "mAUC_19")
        health = "- | - | -"
        if model.prototypes is not None:
            h = prototype_health(model, unseen, batch_size=32)
            health = f"{h['purity']:.3f} | {len(h['dead'])} | {len(h['duplicates'])}"
        row = " | ".join(f"{100 * m[k]:.1f}" for k in keys)
        print(f"| {path} | {row} | {health} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
