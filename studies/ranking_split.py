"""Where a model's ranking is lost: AP pooled over shapes against AP within each shape.

    python studies/ranking_split.py RUN/best.pt [RUN2/best.pt ...] [--data data/synth]

The benchmark's AP (`xpoint.metrics`) ranks every point of every shape together, so it asks two
things of a class's probability: that it ranks the class's points above the others inside each
shape, and that its scale means the same from shape to shape. For every checkpoint this prints,
on its own selection holdout (the training shapes `xpoint train` carved out and never trained
on, rebuilt from its config; no val), the mean over the 18 affordances of (a) AP over all
points pooled, (b) the mean over shapes of AP inside one shape (shapes where the class is
present and not everywhere), at the model's input points, each class's points the labels >= 0.5
(binary, as a diagnosis: not the benchmark's soft protocol). The gap (a) - (b) is what the
shapes' differing scales cost.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch
from sklearn.metrics import average_precision_score

from xpoint.affordances import NUM_AFFORDANCES
from xpoint.checkpoint import checkpoint_config, load_checkpoint, load_model
from xpoint.train import _carve_selection, _resolve_data, _selection_dataset


def ranking_split(checkpoint: Path, data: Path, batch_size: int = 32) -> tuple[float, float, int]:
    """(pooled AP, per-shape AP, holdout shapes) of one checkpoint, in %."""
    cfg = checkpoint_config(load_checkpoint(checkpoint))
    splits = _carve_selection(_resolve_data(data, cfg), cfg)
    if splits.select_indices is None:
        raise SystemExit(f"{checkpoint}: its run selected on val (no holdout to score on)")
    holdout = _selection_dataset(splits, cfg, None)
    model, _ = load_model(checkpoint)
    model.eval()
    probs, labels = [], []
    with torch.no_grad():
        for lo in range(0, len(holdout), batch_size):
            items = [holdout[i] for i in range(lo, min(lo + batch_size, len(holdout)))]
            batch = torch.utils.data.default_collate(items)
            probs.append(model.affordance_probabilities(model(batch["points"]).logits))
            labels.append(batch["labels"])
    p, y = torch.cat(probs).numpy(), torch.cat(labels).numpy() >= 0.5
    pooled, within = [], []
    for c in range(NUM_AFFORDANCES):
        if not y[..., c].any():
            continue
        pooled.append(average_precision_score(y[..., c].ravel(), p[..., c].ravel()))
        counts = y[..., c].sum(1)
        shapes = [s for s in range(len(y)) if 0 < counts[s] < y.shape[1]]
        within.append(np.mean([average_precision_score(y[s, :, c], p[s, :, c]) for s in shapes]))
    return 100 * float(np.mean(pooled)), 100 * float(np.mean(within)), len(holdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", type=Path, nargs="+")
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"`python {' '.join(shlex.quote(a) for a in sys.argv)}`\n")
    print("| checkpoint | holdout shapes | AP pooled | AP within shapes | gap |")
    print("|---|---:|---:|---:|---:|")
    for ckpt in args.checkpoints:
        pooled, within, n = ranking_split(ckpt, args.data)
        print(f"| {ckpt} | {n} | {pooled:.1f} | {within:.1f} | {pooled - within:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
