"""Train the up-axis classifier that `--up auto` uses, on the synthetic training split.

    xpoint data synth --out data/synth --train 800 --val 200 --seed 0      # once
    OMP_NUM_THREADS=1 python examples/make_up_model.py       # 2314 s, see below

writes examples/models/up_axis_synth.pt (`xpoint.orientation.model_file`). Every 10th training
shape is held out to choose the epoch and the uncertainty threshold; the validation split and
real objects are not read. Seeded: the same data, options and torch version give the same file
(up to its `created` time). Prints the per-epoch losses and accuracies, then the held-out
accuracy, the threshold and the time taken: the shipped file (the EdgeConv classifier,
`--edge-k 16`, the default) took 2314 s with 1 torch thread on a 2-core machine shared with
other jobs; epoch 31 of 40, held-out accuracy 0.821 with one draw and 0.896 as used (8 draws),
uncertain below a best probability of 0.423 (bench/README.md, "Orientation").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def main(argv: list[str] | None = None) -> int:
    from xpoint.orientation.train import UpTrainConfig

    d = UpTrainConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/synth/train.h5", help="a y-up training split")
    p.add_argument("--out", default=str(HERE / "models" / "up_axis_synth.pt"))
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--edge-k", type=int, default=d.edge_k, help="EdgeConv neighbours (0: none)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (results depend on it)")
    args = p.parse_args(argv)
    if args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")

    import torch

    from xpoint.errors import XPointError
    from xpoint.orientation.model_file import save_up_model
    from xpoint.orientation.train import train_up_model

    torch.set_num_threads(args.threads)
    cfg = UpTrainConfig(epochs=args.epochs, seed=args.seed, edge_k=args.edge_k)
    try:
        net, record = train_up_model(args.data, cfg)
        record["command"] = " ".join(
            ["python", "examples/make_up_model.py", *(argv or sys.argv[1:])]
        )
        record["threads"] = args.threads
        save_up_model(args.out, net, record)
    except XPointError as exc:
        print(f"make_up_model: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"held-out accuracy {record['holdout_accuracy']:.3f} (epoch {record['best_epoch']}), "
        f"uncertain below p = {record['uncertain_below']:.3f}; {record['seconds']:.0f} s; "
        f"wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
