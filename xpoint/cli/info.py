"""`xpoint info`: what a checkpoint holds (config, metrics, provenance), without running it."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from xpoint.cli.arguments import add_command, add_model
from xpoint.tables import percent

HELP = "describe a checkpoint"

DESCRIPTION = (
    "Print a checkpoint's metadata: format, versions, model, "
    "metrics, training provenance. Loaded safely "
    "(weights_only); nothing in it is executed."
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = add_command(sub, common, "info", HELP, DESCRIPTION)
    add_model(p, "an xpoint checkpoint")
    p.add_argument("--json", action="store_true", help="print everything as JSON")
    p.set_defaults(func=_info)


def _pct(value: Any) -> str:
    return "-" if value is None else percent(float(value))


def _metrics_line(metrics: dict[str, Any]) -> str:
    parts = [
        f"mIoU {_pct(metrics.get('mIoU'))}",
        f"mAP {_pct(metrics.get('mAP'))}",
        f"mAUC {_pct(metrics.get('mAUC'))}",
    ]
    if metrics.get("MSE_mean") is not None:
        mse = f"MSE {metrics['MSE_mean']:.3f} (mean)"
        if metrics.get("MSE_sum") is not None:
            mse += f" / {metrics['MSE_sum']:.3f} (sum)"
        parts.append(mse)
    return ", ".join(parts)


def format_info(info: dict[str, Any]) -> str:
    """The human-readable form of `xpoint.checkpoint.checkpoint_info`."""
    model = (
        "baseline (plain head)"
        if info["baseline"]
        else f"prototypical, {info['prototypes']} prototypes"
    )
    versions = info.get("versions") or {}
    prov = info.get("provenance") or {}
    lines = [
        f"file        {info['file']} ({info['size_bytes'] / 1e6:.2f} MB, sha256 "
        f"{info['sha256'][:16]}...)",
        f"format      {info['format']} v{info['format_version']}, created {info.get('created')}",
        "versions    " + ", ".join(f"{k} {v}" for k, v in versions.items()),
        f"model       {info['backbone']} {info['task']}, {model}, {info['classes']} classes, "
        f"{info['parameters']:,} parameters",
        f"input       {info['config']['data']['num_points']} points",
    ]
    metrics = info.get("metrics") or {}
    if any(k in metrics for k in ("mIoU", "mAP")):
        epoch = metrics.get("epoch")
        split = metrics.get("split", "val")
        where = f"{split}, epoch {epoch}" if epoch is not None else "recorded"
        lines.append(f"metrics     ({where}) {_metrics_line(metrics)}")
    before = metrics.get("before_projection") or {}
    if any(k in before for k in ("mIoU", "mAP")):
        epoch = before.get("epoch")
        where = f"val, epoch {epoch}" if epoch is not None else "recorded"
        lines.append(f"metrics     ({where}, before projection) {_metrics_line(before)}")
    for stage, values in (metrics.get("projection") or {}).items():
        lines.append(f"projection  (val, {stage}) {_metrics_line(values)}")
    annotated = metrics.get("val_annotated")
    if isinstance(annotated, dict):
        lines.append(f"val         (annotated points) {_metrics_line(annotated)}")
    check = metrics.get("self_check")
    if isinstance(check, dict):
        lines.append(f"self-check  {_metrics_line(check)}")
    if prov:
        data = prov.get("data", {}) or {}
        train = data.get("train") or {}
        if train:
            lines.append(
                f"trained on  {train.get('path')} ({train.get('shapes')} shapes, "
                f"sha256 {str(train.get('sha256'))[:16]}...)"
            )
        done = prov.get("epochs_done")
        if done is not None:
            lines.append(f"epochs      {done} of {prov.get('epochs')}, seed {prov.get('seed')}")
        if prov.get("command"):
            lines.append(f"command     {prov['command']}")
    lines.append(f"projected   {'yes' if info['projected'] else 'no'}")
    if info.get("resume_state"):
        lines.append(f"resumable   yes (training state after epoch {info.get('epoch')})")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from xpoint.checkpoint import checkpoint_info

    info = checkpoint_info(args.model)
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        print()
    else:
        print(format_info(info))
    return 0
