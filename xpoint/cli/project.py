"""`xpoint project MODEL.pt --data TRAIN.h5 --out PROJECTED.pt`: tie prototypes to training points.

See `xpoint.explain.projection` for the method (max-cosine anchor push, each prototype refitted
as a cap at its training case, top-k cases per prototype from distinct shapes, patches). The
projected checkpoint carries everything `xpoint explain` shows, so it explains itself without the
dataset.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import add_batch_size, add_command, add_model_and_data, add_overwrite
from xpoint.precision import add_precision_argument

log = logging.getLogger("xpoint")


HELP = "project prototypes onto training points"

DESCRIPTION = (
    "Move every prototype's anchor onto a training point of its class, refit its "
    "(mu, sigma), record its top-k training cases with their patches inside the "
    "checkpoint, and report what projection costs on a validation split."
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `project` subcommand."""
    p = add_command(sub, common, "project", HELP, DESCRIPTION)
    add_model_and_data(
        p,
        "a trained xpoint checkpoint",
        data_metavar="TRAIN.h5",
        data_help="the projection set (usually the training split; a folder means its train.h5)",
    )
    p.add_argument("--out", required=True, metavar="PROJECTED.pt", help="the checkpoint to write")
    p.add_argument(
        "--top-k",
        type=int,
        default=5,
        metavar="K",
        help="training cases kept per prototype, from distinct shapes (default: 5)",
    )
    p.add_argument(
        "--val",
        default=None,
        metavar="VAL.h5",
        help="report validation metrics before and after projection",
    )
    p.add_argument(
        "--finetune-epochs",
        type=int,
        default=0,
        metavar="N",
        help="epochs of head-only training after the push (default: 0)",
    )
    p.add_argument(
        "--finetune-lr",
        type=float,
        default=1e-3,
        metavar="LR",
        help="learning rate of the head fine-tuning (default: 1e-3)",
    )
    p.add_argument(
        "--refit",
        choices=["cap", "match", "owned", "class", "keep"],
        default="cap",
        help="how (mu, sigma) follow the new anchor: a cap at it (mu 1) whose sigma "
        "best reproduces the old activations (default); mu and sigma both "
        "fitted that way; truncated-normal MLE on the points each prototype "
        "owns or on its whole class; or keep them",
    )
    p.add_argument(
        "--no-push",
        action="store_true",
        help="keep the prototypes; only retrieve and record their training cases",
    )
    add_batch_size(p, "shapes per forward pass (default: 16; the result does not depend on it)")
    add_overwrite(p, "replace --out if it exists")
    add_precision_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Project (`xpoint.api.project`, which validates the arguments and records the
    provenance), save, print the summary.

    Under `torchrun --nproc_per_node=N -m xpoint project ...` each rank streams its shard of
    the projection set and the passes merge exactly (`xpoint.distributed`); rank 0 alone
    writes `--out` and prints."""
    from xpoint.distributed import context, init_distributed, shutdown
    from xpoint.errors import UsageError

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out}: exists; pass --overwrite to replace it")
    if out.is_dir():
        raise UsageError(f"{out}: is a folder; --out names the checkpoint file to write")
    _, device = init_distributed(args.device)
    try:
        projected = _project(args, device)
        main = context().is_main
    finally:
        shutdown()
    return _save_and_print(projected, out) if main else 0


def _project(args: argparse.Namespace, device: Any) -> Any:
    from xpoint.api import project
    from xpoint.runtime import seed_everything

    seed_everything(args.seed)
    log.info("projecting the prototypes of %s onto %s", args.model, args.data)
    return project(
        args.model,
        args.data,
        val=args.val,
        top_k=args.top_k,
        refit=args.refit,
        push=not args.no_push,
        finetune_epochs=args.finetune_epochs,
        finetune_lr=args.finetune_lr,
        batch_size=args.batch_size,
        device=device,
        seed=args.seed,
        progress=not args.quiet,
        precision=args.precision,
    )


def _save_and_print(projected: Any, out: Path) -> int:
    from xpoint.explain.projection import summary_lines

    projected.save(out)
    for line in summary_lines(projected.data["projection"]):
        print(line)
    check = projected.metrics.get("self_check")
    if isinstance(check, dict):
        metrics = check.get("metrics", check)
        print(
            "self-check after projection: "
            + " ".join(
                f"{key} {metrics[key]:.4f}"
                for key in ("mIoU", "mAP", "mAUC", "MSE_mean")
                if isinstance(metrics.get(key), (int, float))
            )
        )
    print(f"wrote {out}")
    return 0
