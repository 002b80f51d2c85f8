"""`xpoint explain MODEL.pt SHAPE`: why the model predicts these affordances on this shape.

Outputs go to `--out DIR`, by default `<shape stem>.explanation/` beside the shape file (for
`data.h5#7` or `--index 7`: `data.7.explanation/`): `explanation.json`, `explanation.png` and
`explanation.html`, written into a temporary folder that replaces DIR only when complete (an
existing DIR needs `--overwrite`). The plain-text summary goes to stdout. With `--json` the JSON
document goes to stdout instead and files are written only when `--out` is given.

Bad input (missing or unreadable files, unsupported formats, empty or non-finite clouds, too few
points, files that are not xpoint checkpoints or would run code when loaded) ends with one line
naming the file and the problem, exit code 1 (2 for usage errors), and no output folder.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from xpoint.precision import add_precision_argument, set_precision

log = logging.getLogger("xpoint")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `explain` subcommand."""
    p = sub.add_parser(
        "explain",
        parents=[common],
        help="explain the prediction for one shape",
        description="Predict per-point affordances for one shape and explain them with the "
        "model's prototypes: where each prototype fires, how much it contributes, "
        "which training objects it was projected onto, and where no prototype is "
        "active. Writes explanation.json/.png/.html and prints a summary.",
    )
    p.add_argument("model", metavar="MODEL.pt", help="an xpoint checkpoint (ideally projected)")
    p.add_argument(
        "shape",
        metavar="SHAPE",
        help="a shape file: .npy .npz .txt .xyz .pts .csv .ply .pcd .obj .off .stl "
        ".glb .gltf, or an xpoint .h5 (FILE.h5#INDEX or --index)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: <shape stem>.explanation/ beside the shape)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the JSON document instead of the summary (files only with --out)",
    )
    p.add_argument(
        "--top-k",
        type=int,
        default=3,
        metavar="K",
        help="prototypes shown per affordance (default: 3)",
    )
    p.add_argument(
        "--name", default=None, help="the object's name in the sentence (default: the file stem)"
    )
    p.add_argument(
        "--index",
        type=int,
        default=None,
        metavar="I",
        help="which shape of an .h5 file (default: 0)",
    )
    p.add_argument(
        "--min-fraction",
        type=float,
        default=0.02,
        metavar="F",
        help="explain affordances covering more than this fraction (default: 0.02)",
    )
    p.add_argument(
        "--familiarity",
        type=float,
        default=None,
        metavar="T",
        help="familiarity threshold on the best normalised similarity (default: the "
        "projection's recorded 1%% quantile, else 0.05)",
    )
    p.add_argument(
        "--remove-outliers",
        action="store_true",
        help="drop statistical outliers before resampling (noisy scans)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    add_precision_argument(p)
    p.set_defaults(func=run)


def default_out_dir(shape: str | Path, index: int | None = None) -> Path:
    """`<stem>.explanation` beside the shape (`<stem>.<index>.explanation` for an .h5 shape)."""
    from xpoint.data.shapes import split_h5_index

    path, hash_index = split_h5_index(shape)
    index = hash_index if index is None else index
    stem = path.stem if index is None else f"{path.stem}.{index}"
    return path.with_name(f"{stem}.explanation")


def run(args: argparse.Namespace) -> int:
    """Load, explain, write, print."""
    from xpoint.errors import UsageError

    if args.top_k < 1:
        raise UsageError(f"--top-k must be >= 1, got {args.top_k}")
    if not 0.0 <= args.min_fraction < 1.0:
        raise UsageError(f"--min-fraction must be in [0, 1), got {args.min_fraction}")
    write_files = args.out is not None or not args.json
    out = Path(args.out) if args.out is not None else default_out_dir(args.shape, args.index)
    if write_files:  # refused before any work: `--out .`, an existing entry without --overwrite
        from xpoint.io import check_output_dir

        check_output_dir(out, args.overwrite, inputs=(args.shape, args.model))

    from xpoint.checkpoint import load_model
    from xpoint.data.shapes import load_shape, split_h5_index
    from xpoint.explain.explanation import explain_shape, summary_text
    from xpoint.runtime import resolve_device

    shape = load_shape(args.shape, index=args.index)  # bad shapes fail before the model loads
    device = resolve_device(args.device)
    model, ckpt = load_model(args.model, device)
    set_precision(model, args.precision)
    index = args.index if args.index is not None else split_h5_index(args.shape)[1]
    expl = explain_shape(
        model,
        ckpt,
        shape,
        name=args.name,
        index=index,
        top_k=args.top_k,
        device=device,
        min_fraction=args.min_fraction,
        familiarity=args.familiarity,
        remove_outliers=args.remove_outliers,
        seed=args.seed,
    )
    if write_files:
        from xpoint.io import atomic_dir
        from xpoint.reports.explanation_page import write_explanation_files

        with atomic_dir(out, overwrite=args.overwrite) as tmp:
            write_explanation_files(expl, tmp)
        log.info("wrote %s", out)
    if args.json:
        from xpoint.io import to_jsonable

        json.dump(to_jsonable(expl.data), sys.stdout, indent=2)
        print()
    else:
        print(summary_text(expl))
        if write_files:
            print(f"explanation: {out / 'explanation.html'}")
    return 0
