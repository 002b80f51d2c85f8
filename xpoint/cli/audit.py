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
from pathlib import Path
from typing import Any

log = logging.getLogger("xpoint")

DESCRIPTION = """\
Audit the prototypes of MODEL.pt on a labelled split: purity (the share of each prototype's
most activated points that lie on its own affordance, over its top-K shapes), part purity,
class specificity of the head weights, consistency and stability (under jitter, resampling and
a 10-degree rotation), duplicate and dead prototypes, the (mu, sigma) distribution (caps and
rings), deletion / insertion faithfulness and the suppression test. Writes audit.csv,
audit.json and audit.html. Exit code 3 when a requested threshold fails."""


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `audit` subcommand."""
    p = sub.add_parser(
        "audit",
        parents=[common],
        help="audit a model's prototypes",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("model", metavar="MODEL.pt", help="an xpoint prototype checkpoint")
    p.add_argument(
        "--data",
        required=True,
        metavar="DATA.h5",
        help="a labelled xpoint split (a folder means its val.h5); pass the training "
        "split to audit against the training examples",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: <model stem>.audit/ beside the model)",
    )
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
    p.add_argument(
        "--batch-size",
        type=int,
        default=16,
        metavar="B",
        help="shapes per forward pass (default: 16; results do not depend on it)",
    )
    p.add_argument(
        "--faithfulness-shapes",
        type=int,
        default=16,
        metavar="N",
        help="deletion / insertion curves on the first N shapes (default: 16)",
    )
    p.add_argument("--no-stability", action="store_true", help="skip the stability tests")
    p.add_argument(
        "--no-faithfulness", action="store_true", help="skip the deletion / insertion curves"
    )
    p.add_argument("--no-suppression", action="store_true", help="skip the suppression test")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=run)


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


def run(args: argparse.Namespace) -> int:
    """Run `xpoint audit`; returns the exit code."""
    from xpoint.checkpoint import checkpoint_config, load_model
    from xpoint.cli import EXIT_AUDIT_FAILED, EXIT_OK
    from xpoint.data.h5 import ShapeDataset
    from xpoint.errors import DataError
    from xpoint.explain.audit import AuditThresholds, audit_model
    from xpoint.io import atomic_dir, check_output_dir
    from xpoint.reports.audit_page import write_audit_files
    from xpoint.runtime import file_sha256, resolve_device

    _check_args(args)
    model_path = Path(args.model)
    out_dir = Path(args.out) if args.out else default_out_dir(model_path)
    check_output_dir(out_dir, args.overwrite, inputs=(args.model, args.data))  # before any work
    data = _data_file(args.data)
    if not data.is_file():
        raise DataError(f"{data}: no such data file")
    device = resolve_device(args.device)
    model, ckpt = load_model(model_path, device=device)
    cfg = checkpoint_config(ckpt)
    dataset = ShapeDataset(data, num_points=cfg.data.num_points, seed=cfg.seed)
    thresholds = AuditThresholds(
        min_purity=args.min_purity,
        min_consistency=args.min_consistency,
        max_dead=args.max_dead,
        max_duplicates=args.max_duplicates,
    )
    result = audit_model(
        model,
        dataset,
        ckpt=ckpt,
        top_k=args.top_k,
        support_fraction=args.support_fraction,
        batch_size=args.batch_size,
        device=device,
        stability=not args.no_stability,
        faithfulness=not args.no_faithfulness,
        suppression=not args.no_suppression,
        limit=args.limit,
        seed=args.seed,
        thresholds=thresholds,
        faithfulness_shapes=args.faithfulness_shapes,
    )
    result.summary["provenance"].update(
        {
            "model": str(model_path),
            "model_sha256": file_sha256(model_path),
            "data": str(data),
            "data_sha256": file_sha256(data),
        }
    )
    with atomic_dir(out_dir, overwrite=args.overwrite) as tmp:
        write_audit_files(result, tmp, title=f"Prototype audit of {model_path.name}")
    print(format_summary(result.summary, out_dir))
    if not result.passed:
        log.warning("audit: a requested threshold failed (exit code %d)", EXIT_AUDIT_FAILED)
        return EXIT_AUDIT_FAILED
    return EXIT_OK
