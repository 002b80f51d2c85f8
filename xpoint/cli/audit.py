"""`xpoint audit MODEL.pt --data DATA.h5`: do the prototypes mean what they seem to mean?

Writes `DIR/audit.csv` (a row per prototype), `DIR/audit.json` (summary, thresholds,
provenance and the rows) and `DIR/audit.html` (tables and plots), into a temporary folder that
replaces DIR only when complete (default DIR: `<model stem>.audit/` beside the model; an
existing DIR needs `--overwrite`). Prints a short summary. Exit code 3
(`xpoint.cli.EXIT_AUDIT_FAILED`) when a requested threshold fails, so it can gate a CI; 0
otherwise. The metric definitions are in `xpoint.explain.audit` and on the page.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import add_batch_size, add_command, add_model_and_data, add_overwrite

log = logging.getLogger("xpoint")

DESCRIPTION = """\
Audit the prototypes of MODEL.pt on a labelled split: purity (the share of each prototype's
most activated points that lie on its own affordance, over its top-K shapes), part purity,
class specificity of the head weights, consistency and stability (under jitter, resampling and
a 10-degree rotation), duplicate and dead prototypes, the (mu, sigma) distribution (caps and
rings), deletion / insertion faithfulness and the suppression test. Writes audit.csv,
audit.json and audit.html. Exit code 3 when a requested threshold fails."""


HELP = "audit a model's prototypes"


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `audit` subcommand."""
    p = add_command(sub, common, "audit", HELP, DESCRIPTION, raw=True)
    add_model_and_data(
        p,
        "an xpoint prototype checkpoint",
        data_metavar="DATA.h5",
        data_help="a labelled xpoint split (a folder means its val.h5); pass the training "
        "split to audit against the training examples",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: <model stem>.audit/ beside the model)",
    )
    _threshold_options(p)
    _measurement_options(p)
    p.add_argument("--no-stability", action="store_true", help="skip the stability tests")
    p.add_argument(
        "--no-faithfulness", action="store_true", help="skip the deletion / insertion curves"
    )
    p.add_argument("--no-suppression", action="store_true", help="skip the suppression test")
    add_overwrite(p, "replace an existing output folder")
    p.set_defaults(func=run)


def _threshold_options(p: argparse.ArgumentParser) -> None:
    """The gates: a failed one makes the exit code 3."""
    p.add_argument(
        "--min-purity",
        type=float,
        default=None,
        metavar="X",
        help="fail (exit 3) when the mean purity is below X",
    )
    p.add_argument(
        "--min-consistency",
        type=float,
        default=None,
        metavar="X",
        help="fail when the share of consistent prototypes is below X",
    )
    p.add_argument(
        "--max-dead",
        type=int,
        default=None,
        metavar="N",
        help="fail when more than N prototypes are dead",
    )
    p.add_argument(
        "--max-duplicates",
        type=int,
        default=None,
        metavar="N",
        help="fail when more than N prototypes are redundant duplicates",
    )


def _measurement_options(p: argparse.ArgumentParser) -> None:
    """How much is measured: top shapes, support size, shapes, batches, faithfulness curves."""
    p.add_argument(
        "--top-k",
        type=int,
        default=10,
        metavar="K",
        help="top shapes per prototype for purity (default: 10)",
    )
    p.add_argument(
        "--support-fraction",
        type=float,
        default=0.05,
        metavar="F",
        help="support size as a fraction of the points (default: 0.05)",
    )
    p.add_argument(
        "--limit", type=int, default=None, metavar="N", help="audit only the first N shapes"
    )
    add_batch_size(p, "shapes per forward pass (default: 16; results do not depend on it)")
    p.add_argument(
        "--faithfulness-shapes",
        type=int,
        default=16,
        metavar="N",
        help="deletion / insertion curves on the first N shapes (default: 16)",
    )


def default_out_dir(model: str | Path) -> Path:
    """`<model stem>.audit` beside the model file."""
    model = Path(model)
    return model.with_name(f"{model.stem}.audit")


def _data_file(data: str) -> Path:
    path = Path(data)
    return path / "val.h5" if path.is_dir() else path


def _check_args(args: argparse.Namespace) -> None:
    from xpoint.errors import UsageError

    for name in ("min_purity", "min_consistency"):
        value = getattr(args, name)
        if value is not None and not 0.0 <= value <= 1.0:
            raise UsageError(f"--{name.replace('_', '-')} must be in [0, 1], got {value}")
    for name in ("max_dead", "max_duplicates"):
        value = getattr(args, name)
        if value is not None and value < 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
    for name in ("top_k", "batch_size", "faithfulness_shapes"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be >= 1, got {args.limit}")
    if not 0.0 < args.support_fraction <= 1.0:
        raise UsageError(f"--support-fraction must be in (0, 1], got {args.support_fraction}")


def format_summary(summary: dict[str, Any], out_dir: Path) -> str:
    """The short text summary printed on stdout."""
    counts, means = summary["counts"], summary["means"]

    def f(x: Any) -> str:
        return "n/a" if x is None or x != x else f"{x:.3f}"

    lines = [
        f"audited {counts['prototypes']} prototypes on {summary['data']['shapes']} shapes "
        f"(model mIoU {f(summary['metrics']['mIoU'])}, mAP {f(summary['metrics']['mAP'])})",
        f"  purity {f(means['purity'])} (mean), part-related (> 0.5) {counts['part_related']}, "
        f"label-aligned {counts['label_aligned']}",
        f"  consistent {counts['consistent']}/{counts['consistency_defined']}, stability "
        f"jitter {f(means['stability_jitter'])} resample {f(means['stability_resample'])} "
        f"rotation {f(means['stability_rotation'])}",
        f"  dead {counts['dead']}, duplicate clusters {counts['duplicate_clusters']} "
        f"(redundant {counts['redundant']}), caps {counts['caps']}, rings {counts['rings']}",
    ]
    faith = summary.get("faithfulness")
    if faith:
        lines.append(
            f"  deletion area {f(faith['overall']['deletion']['area'])}, insertion area "
            f"{f(faith['overall']['insertion']['area'])} over "
            f"{faith['overall']['pairs']} (shape, affordance) pairs"
        )
    for t in summary.get("thresholds", []):
        lines.append(
            f"  {t['name']} {t['threshold']}: {'pass' if t['passed'] else 'FAIL'} "
            f"(value {f(t['value']) if isinstance(t['value'], float) else t['value']})"
        )
    lines.append(f"wrote {out_dir}/audit.csv, audit.json, audit.html")
    return "\n".join(lines)


def _say_what(args: argparse.Namespace, model_path: Path, data: Path, shapes: int) -> None:
    """One line on stderr: what the audit computes (it runs for a while)."""
    stages = [
        name
        for name, on in (
            ("stability", not args.no_stability),
            ("faithfulness", not args.no_faithfulness),
            ("suppression", not args.no_suppression),
        )
        if on
    ]
    total = shapes if args.limit is None else min(shapes, args.limit)
    log.info(
        "audit: %d shapes of %s with %s (purity, specificity, duplicates%s); "
        "a progress bar follows in a terminal",
        total,
        data,
        model_path.name,
        "".join(f", {s}" for s in stages),
    )


def run(args: argparse.Namespace) -> int:
    """Run `xpoint audit`; returns the exit code.

    Under `torchrun --nproc_per_node=N -m xpoint audit ...` each rank measures its batches of
    the shapes and the streaming passes merge exactly (`xpoint.explain.audit.ranks`); rank 0
    alone writes the files and prints."""
    from xpoint.distributed import init_distributed, launched_by_torchrun, shutdown

    _, device = init_distributed(args.device)
    if launched_by_torchrun() and device.type != "cpu":
        args.device = str(device)  # this rank's GPU
    try:
        return _run(args)
    finally:
        shutdown()


def _run(args: argparse.Namespace) -> int:
    from xpoint.api import audit
    from xpoint.cli import EXIT_AUDIT_FAILED, EXIT_OK
    from xpoint.data.h5 import ShapeDataset
    from xpoint.distributed import context
    from xpoint.errors import DataError
    from xpoint.explain.audit import AuditThresholds
    from xpoint.io import atomic_dir, check_output_dir
    from xpoint.reports.audit_page import write_audit_files

    _check_args(args)
    model_path = Path(args.model)
    out_dir = Path(args.out) if args.out else default_out_dir(model_path)
    check_output_dir(out_dir, args.overwrite, inputs=(args.model, args.data))  # before any work
    data = _data_file(args.data)
    if not data.is_file():
        raise DataError(f"{data}: no such data file")
    dataset = ShapeDataset(data)  # the count only, for the line below
    try:
        _say_what(args, model_path, data, len(dataset))
    finally:
        dataset.close()
    t0 = time.perf_counter()
    thresholds = AuditThresholds(
        min_purity=args.min_purity,
        min_consistency=args.min_consistency,
        max_dead=args.max_dead,
        max_duplicates=args.max_duplicates,
    )
    result = audit(  # records the model's and the data's paths and hashes itself
        model_path,
        data,
        device=args.device,
        top_k=args.top_k,
        support_fraction=args.support_fraction,
        batch_size=args.batch_size,
        stability=not args.no_stability,
        faithfulness=not args.no_faithfulness,
        suppression=not args.no_suppression,
        limit=args.limit,
        seed=args.seed,
        thresholds=thresholds,
        faithfulness_shapes=args.faithfulness_shapes,
    )
    if not context().is_main:
        return EXIT_OK
    log.info("audit: computed in %.1f s; writing %s", time.perf_counter() - t0, out_dir)
    with atomic_dir(out_dir, overwrite=args.overwrite) as tmp:
        write_audit_files(result, tmp, title=f"Prototype audit of {model_path.name}")
    print(format_summary(result.summary, out_dir))
    if not result.passed:
        log.warning("audit: a requested threshold failed (exit code %d)", EXIT_AUDIT_FAILED)
        return EXIT_AUDIT_FAILED
    return EXIT_OK
