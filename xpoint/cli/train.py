"""`xpoint train`: train a prototypical model (or its baseline) and keep best.pt / last.pt."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import add_command
from xpoint.config import PRESETS
from xpoint.errors import UsageError
from xpoint.precision import add_precision_argument

DESCRIPTION = """\
Train XPointNet on an xpoint dataset. DIR_OR_H5 is a folder with train.h5 and val.h5, or one
.h5 file (then 10% of each category is held out for validation, seeded).
Config precedence: defaults < --preset < --config FILE < --set KEY=VALUE < the dedicated flags
(--backbone, --baseline, --multi-label, --prototypes-per-class, --epochs, --batch-size, --seed;
--seed 0, the shared default, leaves a seed set by --config or --set in place).
A share of the training split (data.select_fraction, 10%, seeded) is held out for selection:
best.pt is the epoch with the best mean of mIoU and mAP there (train.select_metric); val is only
reported. Prototype models follow the prototype schedule (xpoint.prototype_schedule): warm-up,
joint training, pushes onto training points at train.push_epochs and after the last epoch,
each followed by a last-layer phase; best.pt is then a projected model with its training cases
recorded (as `xpoint project` would), unprojected.pt the model before the final push.
RUN_DIR receives config.yaml, metrics.jsonl (per epoch: losses, selection metrics, prototype
health, val), last.pt (every epoch) and best.pt.
--resume RUN_DIR continues an interrupted run exactly, with its config and data.
Prints a JSON summary (best epoch, its val metrics, the paths) on stdout.
Data-parallel on several processes or GPUs: torchrun --nproc_per_node=N -m xpoint train ...
(gloo on the CPU, nccl on CUDA; rank 0 writes the files and prints the summary)."""


HELP = "train a model (prototypical or baseline)"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = add_command(sub, common, "train", HELP, DESCRIPTION, raw=True)
    p.add_argument(
        "--data",
        metavar="DIR_OR_H5",
        default=None,
        help="a folder with train.h5 and val.h5, or one .h5 file",
    )
    p.add_argument("--out", metavar="RUN_DIR", default=None, help="the run folder to create")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="start from a preset (paper: the paper's settings; cpu-small: minutes on "
        "a laptop CPU)",
    )
    p.add_argument("--config", metavar="FILE", default=None, help="a YAML config file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. train.lr=3e-4 (repeatable)",
    )
    p.add_argument(
        "--backbone",
        metavar="NAME",
        default=None,
        help="a registered backbone: pointnet2_msg, pointnet2_ssg, dgcnn, ... (model.backbone)",
    )
    p.add_argument(
        "--baseline",
        action="store_true",
        help="the baseline: same backbone, plain head, no prototypes",
    )
    p.add_argument(
        "--multi-label",
        action="store_true",
        help="18 sigmoids with shared prototypes (the benchmark's setting) instead of "
        "the 19-way softmax with No Label",
    )
    p.add_argument(
        "--prototypes-per-class",
        type=int,
        metavar="K",
        default=None,
        help="P_a, prototypes per class (model.prototypes_per_class)",
    )
    p.add_argument("--epochs", type=int, metavar="N", default=None, help="train.epochs")
    p.add_argument("--batch-size", type=int, metavar="B", default=None, help="train.batch_size")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue the run in RUN_DIR after its last finished epoch",
    )
    add_precision_argument(p, default=None)
    p.add_argument(
        "--sync-bn",
        action="store_true",
        help="under torchrun: synchronise BatchNorm statistics over the processes (CUDA only)",
    )
    p.set_defaults(func=_train)


def _flag_overrides(args: argparse.Namespace) -> list[str]:
    """The dedicated flags as `--set` strings (applied last)."""
    out = []
    if args.backbone is not None:
        out.append(f"model.backbone={args.backbone}")
    if args.baseline:
        out.append("model.prototypes=false")
    if args.multi_label:
        out.append("model.task=multilabel")
    if args.prototypes_per_class is not None:
        out.append(f"model.prototypes_per_class={args.prototypes_per_class}")
    if args.epochs is not None:
        out.append(f"train.epochs={args.epochs}")
    if args.batch_size is not None:
        out.append(f"train.batch_size={args.batch_size}")
    if args.seed:  # the shared --seed defaults to 0: then a seed from --config/--set stands
        out.append(f"seed={args.seed}")
    return out


def _resolve(args: argparse.Namespace, run_config: Path | None) -> Any:
    """The config: defaults < preset < --config < --set < flags; or, for --resume, the run's
    config.yaml < --set < flags (the training code then refuses any key that changed)."""
    from xpoint.config import resolve_config

    overrides = list(args.overrides) + _flag_overrides(args)
    if run_config is None:
        return resolve_config(args.preset, args.config, overrides)
    if args.preset is not None or args.config is not None:
        raise UsageError(
            "--resume continues with the run's own config.yaml; drop --preset and --config"
        )
    return resolve_config(None, run_config, overrides)


def _command_line(args: argparse.Namespace) -> str:
    """The command, rebuilt from the parsed arguments (recorded in the checkpoints)."""
    import shlex

    parts = ["xpoint", "train"]
    for flag, value in (
        ("--data", args.data),
        ("--out", args.out),
        ("--resume", args.resume),
        ("--preset", args.preset),
        ("--config", args.config),
        ("--backbone", args.backbone),
        ("--prototypes-per-class", args.prototypes_per_class),
        ("--epochs", args.epochs),
        ("--batch-size", args.batch_size),
    ):
        if value is not None:
            parts += [flag, str(value)]
    for text in args.overrides:
        parts += ["--set", text]
    parts += ["--baseline"] if args.baseline else []
    parts += ["--multi-label"] if args.multi_label else []
    parts += ["--precision", args.precision] if args.precision else []
    parts += ["--sync-bn"] if args.sync_bn else []
    parts += ["--seed", str(args.seed), "--device", str(args.device)]
    return " ".join(shlex.quote(part) for part in parts)


def _check_backbone(name: str) -> None:
    from xpoint.models.registry import available_backbones

    names = available_backbones()
    if name not in names:
        raise UsageError(f"--backbone {name!r}: unknown; choose one of {', '.join(names)}")


def _resume_data(run_dir: Path) -> str:
    """The data the run in `run_dir` was trained on, from its last.pt provenance."""
    from xpoint.checkpoint import load_checkpoint

    last = run_dir / "last.pt"
    if not last.is_file():
        raise UsageError(f"{run_dir}: nothing to resume (no last.pt)")
    prov = load_checkpoint(last).get("provenance", {})
    source = prov.get("data_source")
    if not source:
        raise UsageError(f"{last}: records no data location; pass --data")
    return str(source)


def _train(args: argparse.Namespace) -> int:
    from xpoint.train import train

    if args.resume is not None:
        run_dir = Path(args.resume)
        if args.out is not None and Path(args.out).resolve() != run_dir.resolve():
            raise UsageError(
                f"--out {args.out} and --resume {args.resume} name different "
                f"folders; --resume RUN_DIR alone continues RUN_DIR"
            )
        config_file = run_dir / "config.yaml"
        if not config_file.is_file():
            raise UsageError(f"{run_dir}: no config.yaml; is it an xpoint run folder?")
        cfg = _resolve(args, config_file)
        data = args.data if args.data is not None else _resume_data(run_dir)
    else:
        if args.data is None or args.out is None:
            raise UsageError("--data and --out are required (or --resume RUN_DIR)")
        run_dir = Path(args.out)
        cfg = _resolve(args, None)
        data = args.data
    _check_backbone(cfg.model.backbone)
    from xpoint.distributed import init_distributed, shutdown
    from xpoint.prototype_schedule import has_pushes

    ctx, device = init_distributed(args.device)
    try:
        summary = train(
            cfg,
            data,
            run_dir,
            device=device,
            resume=args.resume is not None,
            progress=not args.quiet,
            command=_command_line(args),
            precision=args.precision,
            sync_bn=args.sync_bn,
        )
    finally:
        shutdown()
    if not ctx.is_main:
        return 0
    best = Path(summary["checkpoints"]["best"])
    if has_pushes(cfg) and best.is_file():  # rank 0 alone, after the process group is gone
        record_cases(best, cfg, data)
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0


def record_cases(best: Path, cfg: Any, data: Any) -> None:
    """Store the projection record of a model pushed during training in `best` (in place).

    The push already happened in training (`xpoint.models.push`); this retrieves each
    prototype's source and top-k training cases, patches and the familiarity reference with
    `xpoint.explain.projection.project_prototypes(push=False)` on the same training shapes, so
    nothing moves: the weights and recorded metrics stay the model's own.
    """
    from xpoint.checkpoint import (
        load_checkpoint,
        load_model,
        with_projection,
        write_checkpoint_dict,
    )
    from xpoint.explain.projection import project_prototypes
    from xpoint.train import projection_set

    ckpt = load_checkpoint(best)
    if ckpt.get("projection") is not None:
        return
    model, _ = load_model(ckpt, device="cpu")
    dataset = projection_set(cfg, data)
    result = project_prototypes(
        model, dataset, push=False, batch_size=cfg.train.eval_batch_size, progress=False
    )
    from xpoint.runtime import file_sha256

    record = dict(result.record)
    record["source_checkpoint"] = {"path": str(best), "sha256": file_sha256(best)}
    record["settings"] = {
        **record["settings"],
        "pushed_in_training": True,
        "refit": cfg.train.push_refit,
        "push_epochs": sorted({*cfg.train.push_epochs, cfg.train.epochs}),
    }
    write_checkpoint_dict(best, with_projection(ckpt, record))
