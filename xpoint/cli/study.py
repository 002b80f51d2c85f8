"""`xpoint study CONFIG.yaml --out DIR`: a grid of seeds x variants, resumable, with its tables."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import add_command

DESCRIPTION = """\
Train and evaluate every (variant, seed) cell of the study CONFIG.yaml describes (see
xpoint.study), each in DIR/cells/<variant>/seed<k>/, resuming cells that were interrupted and
skipping finished ones; then write DIR/study.md and DIR/study.json (per-class Table 2 layout,
P_a / backbone / multi-label / ablation tables, mean +- std over seeds, the audit summary per
cell). --jobs N runs N worker processes that share the grid. --tables-only rewrites the tables
from the finished cells."""


HELP = "run a grid of seeds x variants and tabulate it"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = add_command(sub, common, "study", HELP, DESCRIPTION, raw=True)
    p.add_argument("config", metavar="CONFIG.yaml", help="the study description")
    p.add_argument("--out", required=True, metavar="DIR", help="the study folder")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (1)")
    p.add_argument("--tables-only", action="store_true", help="only (re)write the tables")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_study)


def record_cases(best: Path, cfg: Any, data: Path) -> None:
    """Record a pushed best.pt's training cases (top-k, patches, familiarity) without moving
    anything, so `xpoint explain` can show them (see `xpoint.cli.train.record_cases`)."""
    from xpoint.cli.train import record_cases as record

    record(best, cfg, data)


def audit(best: Path, val_file: Path, shapes: int, stability: bool = True) -> dict[str, Any]:
    """`xpoint audit`'s summary of best.pt on the first `shapes` val shapes."""
    from xpoint.checkpoint import checkpoint_config, load_model
    from xpoint.data.h5 import ShapeDataset
    from xpoint.explain.audit import audit_model

    model, ckpt = load_model(best, device="cpu")
    cfg = checkpoint_config(ckpt)
    dataset = ShapeDataset(val_file, num_points=cfg.data.num_points, seed=cfg.seed)
    try:
        result = audit_model(
            model, dataset, ckpt=ckpt, limit=shapes, device="cpu", stability=stability
        )
    finally:
        dataset.close()
    from xpoint.health import FLAT_SIGMA
    from xpoint.metrics import to_json

    summary = to_json(json.loads(json.dumps(result.summary, default=str)))
    sigma = model.prototypes.sigma.detach()
    summary["counts"]["flat"] = int((sigma >= FLAT_SIGMA - 1e-6).sum())  # not an audit count
    summary.pop("provenance", None)
    return summary


def _study(args: argparse.Namespace) -> int:
    from xpoint.errors import UsageError
    from xpoint.study import StudyHooks, ensure_data, load_study, run_study, write_tables

    spec = load_study(args.config)
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    command = f"xpoint study {args.config} --out {args.out}" + (
        f" --jobs {args.jobs}" if args.jobs > 1 else ""
    )
    if not args.tables_only:
        if args.jobs > 1 and not args.worker:
            ensure_data(spec)  # once, here: workers that each generate it race on the same files
            base = [sys.executable, "-m", "xpoint", "study", args.config, "--out", args.out]
            workers = [subprocess.Popen([*base, "--worker"]) for _ in range(args.jobs)]
            codes = [w.wait() for w in workers]
            if any(codes):
                print(f"study: worker exit codes {codes}", file=sys.stderr)
                return 1
        else:
            hooks = StudyHooks(finalize=record_cases, audit=audit, progress=not args.quiet)
            run_study(spec, args.out, hooks)
            if args.worker:
                return 0
    result = write_tables(spec, args.out, command=command)
    print(Path(args.out) / "study.md")
    print(json.dumps({k: len(v) for k, v in result["cells"].items()}))
    return 0
