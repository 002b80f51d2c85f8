"""`xpoint report MODEL.pt --data VAL.h5|SHAPES_DIR --out DIR`: a browsable offline report.

DIR/index.html opens with the shapes (thumbnail, predicted affordances, familiarity), then what
failed or was skipped, the metrics per affordance (labelled data) and the provenance;
DIR/prototypes.html is the prototype gallery; DIR/shapes/<id>.html one page per shape.
Re-running the same command into the same folder renders only the shapes not done yet (same
model, data and settings), also after a kill, unless `--overwrite`. See `xpoint.reports.report`
for the layout.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from xpoint.cli.arguments import (
    add_command,
    add_model_and_data,
    add_overwrite,
    add_up_model,
    check_up_model,
)
from xpoint.tuning import default_render_workers

log = logging.getLogger("xpoint")

DEFAULT_WORKERS = default_render_workers()
"""Rendering processes by default beside the model's process: 2, or the CPU count when smaller
(`xpoint.tuning.default_render_workers`, from bench/bench_report.py)."""


HELP = "explain a whole split as an offline HTML/PNG report"

DESCRIPTION = (
    "Explain every shape of an .h5 split or a folder of shape files and write "
    "an offline report: DIR/index.html (the shapes with thumbnails and predicted "
    "affordances first, then failed and skipped files, metrics per affordance when the "
    "data has labels, provenance), DIR/prototypes.html (the prototype gallery) and one "
    "page per shape with interactive 3D viewers and PNG figures. Resumable: re-run the "
    "same command after an interruption and the shapes already done are skipped "
    "(unless --overwrite). One run at a time per folder (a second one is refused)."
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `report` subcommand."""
    p = add_command(sub, common, "report", HELP, DESCRIPTION)
    add_model_and_data(
        p,
        "an xpoint checkpoint (ideally projected)",
        data_metavar="VAL.h5|SHAPES_DIR",
        data_help="an xpoint .h5 split (labelled) or a folder of shape files",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the report folder")
    p.add_argument(
        "--limit",
        type=int,
        default=None,
        metavar="N",
        help="only the first N shapes (default: all)",
    )
    p.add_argument(
        "--recursive",
        action="store_true",
        help="with a folder as --data: its subfolders too (links to folders are not followed)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=DEFAULT_WORKERS,
        metavar="K",
        help="processes rendering pages and PNGs beside the model's process "
        f"(0: render in the model's process; default: {DEFAULT_WORKERS})",
    )
    add_overwrite(
        p,
        "render every shape again, even those already done (only files the report's "
        "manifest lists are ever deleted)",
    )
    p.add_argument(
        "--no-png",
        dest="png",
        action="store_false",
        help="no PNG figures (pages keep their interactive viewers)",
    )
    p.add_argument(
        "--top-k",
        type=int,
        default=3,
        metavar="K",
        help="prototypes shown per affordance (default: 3)",
    )
    p.add_argument(
        "--up",
        default=None,
        choices=["y", "-y", "z", "-z", "x", "-x", "auto"],
        help="the shapes' up axis, passed to the explanation (default: the explanation's own, "
        "y; auto: the up-axis classifier picks it, recorded per shape)",
    )
    add_up_model(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the report; print its summary as JSON on stdout.

    Under `torchrun --nproc_per_node=N -m xpoint report ...` each rank explains and renders
    its shard of the shapes; rank 0 writes the index and prints (`xpoint.reports.report_ranks`).
    """
    from xpoint.distributed import context, init_distributed, launched_by_torchrun, shutdown
    from xpoint.reports.report import build_report

    check_up_model(args.up, args.up_model)
    _, device = init_distributed(args.device)  # this rank's device under torchrun
    device = device if launched_by_torchrun() and device.type != "cpu" else args.device
    try:
        summary = build_report(
            args.model,
            args.data,
            args.out,
            limit=args.limit,
            recursive=args.recursive,
            workers=args.workers,
            overwrite=args.overwrite,
            png=args.png,
            top_k=args.top_k,
            device=device,
            seed=args.seed,
            up=args.up,
            up_model=args.up_model,
            command=" ".join(["xpoint", *sys.argv[1:]]),
        )
        main = context().is_main
    finally:
        shutdown()
    if not main:
        return 0
    json.dump(summary.to_json(), sys.stdout, indent=2)
    print()
    log.info(
        "report: %s (%d rendered, %d already done, %d file(s) skipped)",
        summary.index,
        summary.rendered,
        summary.skipped,
        len(summary.passed_over),
    )
    if summary.failed:
        log.error("report: %d shape(s) failed; see %s", len(summary.failed), summary.index)
        return 1
    return 0
