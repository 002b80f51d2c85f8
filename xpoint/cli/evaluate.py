"""`xpoint evaluate`: the benchmark's metrics of a checkpoint, in the paper's Table 2 layout."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import add_batch_size, add_command, add_model_and_data
from xpoint.precision import add_precision_argument

DESCRIPTION = """\
Evaluate MODEL.pt on an xpoint dataset with the 3D-AffordanceNet protocol (per-class AP, AUC,
aIoU over 20 thresholds, MSE; means over shapes, then classes) and print the paper's per-class
table: mIoU / mAP / mAUC in %, MSE, with two averages: over the 18 affordances (the
benchmark's) and the paper's mean of its 19 rows with No Label (JSON keys mIoU_19, mAP_19,
mAUC_19). Scores are taken on every annotated point: a model with fewer input points predicts
on its own sample and each point gets its nearest sampled point's scores. With --compare, both
models side by side and the change in mIoU (a baseline goes left). --json prints the metrics
dict(s) instead (fractions).
Numbers are on the split given; for 3D-AffordanceNet that is val (the test split is unreleased).
Under torchrun (torchrun --nproc_per_node=N -m xpoint evaluate ...) each process predicts a shard
of the shapes and rank 0 prints the metrics over all of them (the same numbers)."""


HELP = "benchmark metrics of a checkpoint"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = add_command(sub, common, "evaluate", HELP, DESCRIPTION, raw=True)
    add_model_and_data(
        p,
        "an xpoint checkpoint",
        data_metavar="VAL.h5",
        data_help="the split to evaluate on (a folder means its val.h5)",
    )
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument(
        "--compare",
        metavar="OTHER.pt",
        default=None,
        help="a second checkpoint, shown side by side",
    )
    add_batch_size(p, "shapes per forward pass (the numbers do not depend on it; default 16)")
    p.add_argument(
        "--thresholds",
        choices=["code", "page"],
        default="code",
        help="aIoU threshold grid: the benchmark's code (20 steps, default) or its "
        "web page (100 steps)",
    )
    add_precision_argument(p)
    p.set_defaults(func=_evaluate)


def _split_file(data: str) -> Path:
    path = Path(data)
    return path / "val.h5" if path.is_dir() else path


def _evaluate_one(model_path: str, data: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Metrics of one checkpoint over every annotated point: the model predicts on its own
    sample of each shape (resampled to its point count) and the scores are carried to all points
    (`xpoint.evaluate.AnnotatedPoints`)."""
    from xpoint.checkpoint import checkpoint_config, load_model
    from xpoint.distributed import evaluate_distributed, init_distributed
    from xpoint.errors import UsageError
    from xpoint.evaluate import AnnotatedPoints
    from xpoint.metrics import to_json
    from xpoint.precision import set_precision

    if args.batch_size < 1:
        raise UsageError(f"--batch-size must be >= 1, got {args.batch_size}")
    _, device = init_distributed(args.device)  # under torchrun: each rank predicts a shard
    model, ckpt = load_model(model_path, device=device)
    set_precision(model, args.precision)
    cfg = checkpoint_config(ckpt)
    dataset = AnnotatedPoints(data, cfg.data.num_points, cfg.seed)
    try:
        metrics = evaluate_distributed(
            model,
            dataset,
            batch_size=args.batch_size,
            device=device,
            thresholds=args.thresholds,
            progress=not args.quiet,
        )
    finally:
        dataset.close()
    metrics = to_json(metrics)
    metrics["checkpoint"] = str(model_path)
    metrics["data"] = str(data)
    metrics["baseline"] = not cfg.model.prototypes
    metrics["backbone"] = cfg.model.backbone
    metrics["precision"] = args.precision
    return metrics


def _evaluate(args: argparse.Namespace) -> int:
    from xpoint.distributed import shutdown

    try:
        results = _evaluate_all(args)
    finally:
        shutdown()
    return 0 if results is None else _print(args, *results)


def _evaluate_all(args: argparse.Namespace) -> tuple[Path, dict[str, Any], Any] | None:
    """The metrics of MODEL (and --compare); None on ranks other than 0 of a torchrun."""
    from xpoint.distributed import context

    data = _split_file(args.data)
    main = _evaluate_one(args.model, data, args)
    other = None if args.compare is None else _evaluate_one(args.compare, data, args)
    return (data, main, other) if context().is_main else None


def _print(args: argparse.Namespace, data: Path, main: dict[str, Any], other: Any) -> int:
    from xpoint.tables import format_table

    if other is None:
        if args.json:
            json.dump(main, sys.stdout, indent=2)
            print()
        else:
            print(f"{args.model} on {data}")
            print(format_table(main))
        return 0
    left, right = main, other
    if other["baseline"] and not main["baseline"]:  # the paper: baseline left, prototypes right
        left, right = other, main
    if left["baseline"] != right["baseline"]:
        names = ("Baseline", "Prototypical")
    else:
        names = (Path(left["checkpoint"]).stem, Path(right["checkpoint"]).stem)
    if args.json:
        change = None
        if left.get("mIoU") is not None and right.get("mIoU") is not None:
            change = right["mIoU"] - left["mIoU"]
        json.dump(
            {
                "model": main,
                "compare": other,
                "left": left["checkpoint"],
                "right": right["checkpoint"],
                "change_mIoU": change,
            },
            sys.stdout,
            indent=2,
        )
        print()
    else:
        print(f"{left['checkpoint']} ({names[0]}) vs {right['checkpoint']} ({names[1]}) on {data}")
        print(format_table(left, right, names=names))
    return 0
