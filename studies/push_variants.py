"""Push variants of one trained run, side by side, judged on training shapes it never saw.

    python studies/push_variants.py RUN [--select nearest,distinct,pure] [--unseen 400:800]

RUN is an `xpoint train` folder of a prototype model with `unprojected.pt` (the model before
its final push). For each push variant the unprojected model is pushed onto the run's own push
set (its training shapes without the selection holdout, rebuilt from its config exactly as
`xpoint train` does), the last-layer phase runs with the run's settings, and the prototype
health (`xpoint.health`: purity, dead, duplicates, flat) and the benchmark's metrics (over the
model's input points) are measured on `--unseen`, a range of
shapes of the run's training file outside its `data.max_train_shapes`: training data the run
never trained on, selected on, or pushed onto. Nothing here reads val, so a variant may be
chosen by these numbers. The table is markdown, with the command.
"""

from __future__ import annotations

import argparse
import copy
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Subset

from xpoint import prototype_schedule as schedule
from xpoint.checkpoint import checkpoint_config, load_checkpoint, load_model
from xpoint.config import replace
from xpoint.data.h5 import ShapeDataset
from xpoint.evaluate import evaluate_model
from xpoint.health import prototype_health
from xpoint.models import pure_anchors
from xpoint.tied_joint import TiedSources, tied_joint
from xpoint.train import _carve_selection, _datasets, _resolve_data, push_set


def run_sets(cfg, data: Path, unseen: str) -> tuple[Any, Any, Any, tuple[int, int]]:
    """The run's push set and augmented training set, as `xpoint train` builds them, and the
    shapes START:STOP (`unseen`) of its training file, which must lie past the shapes it
    trained on; also (START, STOP)."""
    splits = _carve_selection(_resolve_data(data, cfg), cfg)
    lo, hi = (int(v) for v in unseen.split(":"))
    if cfg.data.max_train_shapes is None or lo < cfg.data.max_train_shapes:
        raise SystemExit(f"--unseen {unseen}: the run trained on these shapes")
    held = Subset(ShapeDataset(splits.train_file, num_points=cfg.data.num_points), range(lo, hi))
    return push_set(splits, cfg), _datasets(splits, cfg)[0], held, (lo, hi)


def open_run(
    run: Path, data: Path, unseen: str, threads: int
) -> tuple[Any, Any, Any, Any, Any, tuple[int, int]]:
    """A pilot's start: torch on `threads` threads, RUN/unprojected.pt's config and model, the
    sets `run_sets` builds from that config, and the command line printed (the tables quote it).

    Returns:
        (config, unprojected model, push set, augmented training set, unseen shapes, (START,
        STOP)).
    """
    torch.set_num_threads(threads)
    source = run / "unprojected.pt"
    cfg = checkpoint_config(load_checkpoint(source))
    push, train_set, held, span = run_sets(cfg, data, unseen)
    model, _ = load_model(source)
    print(f"`python {' '.join(shlex.quote(a) for a in sys.argv)}`\n")
    return cfg, model, push, train_set, held, span


def variant_config(cfg, variant: str):
    """The run's config with a variant's settings (`--select`'s syntax: the push, then
    `+KEY[=VALUE]` each; `+repush` is the caller's). Sets `pure_anchors.OBJECTIVE`."""
    select, *extras = variant.split("+")
    select, _, objective = select.partition(":")
    pure_anchors.OBJECTIVE = objective or "purity"
    train = replace(cfg.train, push_select=select)
    for extra in extras:  # last-layer options: `+add_on`, `+sigma`, `+add_on_lr=0.001`
        key, _, value = extra.partition("=")
        if key == "repush":
            continue
        if key.startswith("tied_"):  # the tied joint phase: `+tied_epochs=2`, `+tied_lr=..`
            train = replace(train, **{key: int(value) if key == "tied_epochs" else float(value)})
            continue
        if key == "head_epochs":  # the head alone at the end: `+head_epochs=20`
            train = replace(train, head_epochs=int(value))
            continue
        train = replace(train, **{f"last_layer_{key}": float(value) if value else True})
    return replace(cfg, train=train)


def consistency(model, dataset) -> tuple[float, int, int]:
    """The audit's consistency on `dataset` (`xpoint.explain.audit`, its other measures off):
    (mean consistency, consistent prototypes, prototypes with eligible shapes)."""
    from xpoint.explain.audit import audit_model

    res = audit_model(
        model, dataset, batch_size=32, stability=False, faithfulness=False, suppression=False
    )
    counts = res.summary["counts"]
    return (
        float(res.summary["means"]["consistency"]),
        counts["consistent"],
        counts["consistency_defined"],
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument(
        "--select",
        default="nearest,distinct,pure",
        help="push variants; `pure:OBJECTIVE` sets xpoint.models.pure_anchors.OBJECTIVE, "
        "`+add_on` / `+sigma` turn on train.last_layer_add_on / last_layer_sigma, "
        "`+KEY=VALUE` sets train.last_layer_KEY (purity, consistency, add_on_lr, epochs, ...), "
        "`+tied_KEY=VALUE` sets train.tied_KEY (the tied joint phase: epochs, lr, purity), "
        "`+repush` pushes again after the last layer and trains the head alone, "
        "`+head_epochs=N` sets train.head_epochs (the head alone after the other phases)",
    )
    ap.add_argument("--unseen", default="400:800", help="START:STOP shapes of the training file")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    cfg, base, push_set, train_set, unseen, (lo, hi) = open_run(
        args.run, args.data, args.unseen, args.threads
    )
    print(f"{args.run}: pushed onto {len(push_set)} shapes; health on shapes {lo}-{hi - 1}\n")
    print(
        "| push | push s | mIoU | mAP | mAUC | purity | consistency | consistent | dead | "
        "duplicate clusters | flat |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|---|---|---|")
    for variant in args.select.split(","):
        model = copy.deepcopy(base)
        repush = "repush" in variant.split("+")  # a second push after the last layer, then
        run_cfg = variant_config(cfg, variant)  # the head alone
        tic = time.perf_counter()
        info = schedule.push(model, push_set, run_cfg, device="cpu", dead=[])
        seconds = time.perf_counter() - tic
        schedule.last_layer(model, push_set, run_cfg, device="cpu", epoch=cfg.train.epochs)
        if run_cfg.train.tied_epochs > 0:  # as `xpoint train`: tied phase, then the head again
            tied = TiedSources.from_push(push_set, info)
            tied_joint(model, train_set, tied, run_cfg, device="cpu", epoch=cfg.train.epochs)
            schedule.last_layer(model, push_set, run_cfg, device="cpu", epoch=cfg.train.epochs + 1)
        if repush:  # the head alone for as many epochs as the last layer had
            info = schedule.push(model, push_set, run_cfg, device="cpu", dead=[])
            epochs = replace(run_cfg.train, head_epochs=run_cfg.train.last_layer_epochs)
            again = replace(run_cfg, train=epochs)
            schedule.head_only(model, push_set, again, device="cpu", epoch=cfg.train.epochs + 2)
        if run_cfg.train.head_epochs > 0:  # as `xpoint train`: the head alone, last
            schedule.head_only(model, push_set, run_cfg, device="cpu", epoch=cfg.train.epochs + 2)
        h = prototype_health(model, unseen, batch_size=32, sources=info["duplicate_sources"])
        mean, good, counted = consistency(model, unseen)
        m = evaluate_model(model, unseen, batch_size=32, progress=False)
        scores = " | ".join(f"{100 * m[k]:.1f}" for k in ("mIoU", "mAP", "mAUC"))
        print(
            f"| {variant} | {seconds:.1f} | {scores} | {h['purity']:.3f} | {mean:.3f} | "
            f"{good}/{counted} | "
            f"{h['dead']} | "
            f"{h['duplicates']} | {h['flat']} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
