"""`xpoint explain MODEL.pt SHAPE [SHAPE ...]`: why the model predicts these affordances.

Each SHAPE is a file or a folder (its supported files, sorted, not recursive); all are explained
in one process, in batches (one forward pass per batch), so start-up is paid once. Outputs go to
`<stem>.explanation/` in the current directory (for `data.h5#7` or `--index 7`:
`data.7.explanation/`), or with one shape to `--out DIR`, with several to `--out DIR/<stem>.
explanation/`: `explanation.json`, `explanation.png`, `explanation.html`, and with
`--save-points` `points.npz` + `points.ply`, written into a temporary folder that replaces the
target only when complete (an existing one needs `--overwrite`). With PNGs the files are drawn
by rendering processes (one per folder, up to the CPU count; started before this process loads
torch when a core is left for it) while the next batch of shapes is explained. The plain-text
summaries go to stdout; with `--json` the JSON document (a list for several shapes) instead,
and files are written only when `--out` is given.

Bad input (missing or unreadable files, unsupported formats, empty or non-finite clouds, too few
points, files that are not xpoint checkpoints or would run code when loaded, bad option values)
ends with one line naming the file or option and the problem, exit code 1 (2 for usage errors),
and no output folder.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Any

from xpoint.cli.arguments import (
    add_batch_size,
    add_command,
    add_model,
    add_overwrite,
    add_up_model,
    check_up_model,
)
from xpoint.precision import add_precision_argument, set_precision

log = logging.getLogger("xpoint")

FORMATS = ".npy .npz .txt .xyz .pts .csv .ply .pcd .obj .off .stl .glb .gltf .h5"


HELP = "explain the prediction for one or more shapes"

DESCRIPTION = (
    "Predict per-point affordances for shapes and explain them with the "
    "model's prototypes: where each prototype fires, how much it adds to or takes from "
    "each affordance, which training objects it stands for, and where the model has no "
    "training case at all (unfamiliar points). Writes explanation.json/.png/.html per shape "
    "and prints a summary."
)

EPILOG = (
    "Models expect +y up (the benchmark's convention). Most CAD, YCB and ROS files "
    "are z-up: pass --up z, or --up auto to let the model choose (the summary says how "
    "sure it is)."
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add the `explain` subcommand."""
    p = add_command(sub, common, "explain", HELP, DESCRIPTION, epilog=EPILOG)
    add_model(p, "an xpoint checkpoint (ideally projected)")
    p.add_argument(
        "shapes",
        metavar="SHAPE",
        nargs="+",
        help=f"shape files or folders of them: {FORMATS} (an xpoint .h5 as FILE.h5#INDEX "
        "or with --index)",
    )
    _output_options(p)
    _model_options(p)
    _scan_options(p)
    add_precision_argument(p)
    p.set_defaults(func=run)


def _output_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output")
    g.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output folder (default: ./<shape stem>.explanation/ in the current directory; "
        "with several shapes DIR holds one <stem>.explanation/ per shape)",
    )
    g.add_argument(
        "--json",
        action="store_true",
        help="print the JSON document instead of the summary (files only with --out)",
    )
    g.add_argument(
        "--save-points",
        action="store_true",
        help="also write points.npz and a coloured points.ply: per original point the "
        "predicted class, per-class probabilities, familiarity and top prototype",
    )
    g.add_argument("--no-png", action="store_true", help="skip explanation.png (faster)")
    add_overwrite(g, "replace existing output folders")


def _model_options(p: argparse.ArgumentParser) -> None:
    from xpoint.data.orient import UP_CHOICES

    g = p.add_argument_group("explanation")
    g.add_argument(
        "--up",
        choices=UP_CHOICES,
        default="y",
        help="the file's up axis; it is turned to +y, the model's convention. auto: the "
        "up-axis classifier (--up-model) picks one of the six and the summary says how sure "
        "it is (default: y)",
    )
    add_up_model(g)
    g.add_argument(
        "--top-k",
        type=int,
        default=3,
        metavar="K",
        help="prototypes shown per affordance, for and against",
    )
    g.add_argument(
        "--name", default=None, help="the object's name in the sentences (default: the file stem)"
    )
    g.add_argument(
        "--index",
        type=int,
        default=None,
        metavar="I",
        help="which shape of an .h5 file (default: 0)",
    )
    g.add_argument(
        "--min-fraction",
        type=float,
        default=0.02,
        metavar="F",
        help="explain affordances covering more than this fraction of the points",
    )
    g.add_argument(
        "--familiarity",
        type=float,
        default=None,
        metavar="T",
        help="how closely a point must match a training case to count as familiar, 0..1 "
        "(points below are 'unfamiliar': the model has seen nothing like them). Default: "
        "calibrated on the model's training shapes",
    )
    add_batch_size(g, "model inputs per forward pass", default=32)


def _scan_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scans and scenes")
    g.add_argument(
        "--sample-points",
        type=int,
        default=10000,
        metavar="N",
        help="points sampled from a mesh's surface (meshes only)",
    )
    g.add_argument(
        "--remove-outliers",
        action="store_true",
        help="drop statistical outliers before resampling (noisy scans); says how many",
    )
    g.add_argument(
        "--remove-plane",
        action="store_true",
        help="remove the dominant plane (a table or floor; RANSAC, open3d's result)",
    )
    g.add_argument(
        "--largest-cluster",
        action="store_true",
        help="keep only the largest cluster of points (DBSCAN as open3d's): the object in a scene",
    )


def default_out_dir(shape: str | Path, index: int | None = None) -> Path:
    """`<stem>.explanation` in the current directory (`<stem>.<index>.explanation` for an .h5
    shape)."""
    from xpoint.data.shapes import split_h5_index

    path, hash_index = split_h5_index(shape)
    index = hash_index if index is None else index
    stem = path.stem if index is None else f"{path.stem}.{index}"
    return Path(f"{stem}.explanation")


def expand_shapes(items: list[str]) -> list[str]:
    """Files as given; folders replaced by their supported files (sorted, not recursive)."""
    from xpoint.data.shapes import SUPPORTED_EXTENSIONS, split_h5_index
    from xpoint.errors import DataError

    out: list[str] = []
    for item in items:
        path = split_h5_index(item)[0]
        if path.is_dir():
            files = sorted(
                str(f)
                for f in path.iterdir()
                if f.is_file() and f.suffix.lower() in SUPPORTED_EXTENSIONS
            )
            if not files:
                raise DataError(f"{path}: folder holds no supported shape files ({FORMATS})")
            out += files
        else:
            out.append(item)
    return out


def _check_args(args: argparse.Namespace) -> None:
    """The settings checked before any work, by the library's own checks (`ExplainOptions.check`;
    `xpoint.cli` says their errors about the flags: `--top-k must be >= 1, got 0`)."""
    from xpoint.errors import check_at_least
    from xpoint.explain.options import ExplainOptions

    ExplainOptions(
        up=args.up,
        up_model=args.up_model,
        top_k=args.top_k,
        min_fraction=args.min_fraction,
        familiarity=args.familiarity,
        sample_points=args.sample_points,
    ).check()
    check_at_least("batch_size", args.batch_size, 1)
    check_up_model(args.up, args.up_model)


def _targets(args: argparse.Namespace, shapes: list[str]) -> list[Path]:
    """The output folder of each shape (unique), checked before any work."""

    if len(shapes) == 1:
        outs = [Path(args.out) if args.out else default_out_dir(shapes[0], args.index)]
    else:
        base = Path(args.out) if args.out else Path(".")
        outs, seen = [], set()
        for s in shapes:
            target = base / default_out_dir(s, args.index)
            k = 2
            while target in seen:
                target = base / f"{default_out_dir(s, args.index).stem}-{k}.explanation"
                k += 1
            seen.add(target)
            outs.append(target)
    from xpoint.io import check_output_dir

    for out in outs:  # refused before any work: `--out .`, a folder holding an input, ...
        check_output_dir(out, args.overwrite, inputs=(*shapes, args.model))
    return outs


def run(args: argparse.Namespace) -> int:
    """Load, explain (in batches), write, print."""
    _check_args(args)
    shapes = expand_shapes(args.shapes)
    write_files = args.out is not None or not args.json
    outs: list[Path | None] = [*_targets(args, shapes)] if write_files else [None] * len(shapes)

    with _renderer(args, outs) as pool:  # started before torch loads when a core is free
        expls = _explain_and_write(args, shapes, outs, pool)
    if args.json:
        from xpoint.io import to_jsonable

        doc = expls[0].data if len(expls) == 1 else [e.data for e in expls]
        json.dump(to_jsonable(doc), sys.stdout, indent=2)
        print()
    else:
        for expl, out in zip(expls, outs):
            print(expl.summary)
            if out is not None:
                print(f"explanation: {out / 'explanation.html'}")
            if len(expls) > 1:
                print()
    return 0


MAX_RENDERERS = 4
"""Rendering processes of one `xpoint explain` at most (each holds matplotlib, ~100 MB)."""


def _renderer(args: argparse.Namespace, outs: list[Path | None]) -> Any:
    """Where the files are written: rendering processes beside this one when PNGs are drawn
    (`xpoint.reports.report_pool.RenderPool`; each batch's files are drawn while the next batch
    is explained), one per folder up to the CPU count (`MAX_RENDERERS`); else this process
    (None: nothing of the renderers is imported).

    When a core is left for this process (one shape on two cores) the renderers are spawned
    now, before this process loads torch, so that they import matplotlib on the other cores
    meanwhile: one shape's files were ready 0.1-0.7 s sooner (median 0.3 s) in five sittings
    against 0.4.1 (bench/README.md, "Issue 12 with xpoint 0.4.2"). When they take every core,
    torch loads first, uncontended, and they start while the model loads and the first batch
    is explained, which takes longer than their start-up (20 shapes: 7.1 s against 7.5 s
    spawned first)."""
    import contextlib
    import os

    folders = sum(out is not None for out in outs) if not args.no_png else 0
    cores = os.cpu_count() or 1
    workers = min(folders, cores, MAX_RENDERERS)
    if workers == 0:
        return contextlib.nullcontext(None)
    if workers >= cores:
        import torch  # noqa: F401  (see the docstring)
    from xpoint.reports.report_pool import RenderPool
    from xpoint.reports.report_render import warm_up

    return RenderPool(workers, warm=(warm_up, True))


def _explain_and_write(
    args: argparse.Namespace, shapes: list[str], outs: list[Path | None], pool: Any
) -> list[Any]:
    """Explain the shapes a batch at a time (`--batch-size` shapes: the batches of one
    `explain_shapes` call over all of them) and hand each batch's files to `pool` (None:
    write them here, in order)."""
    from xpoint.checkpoint import load_model
    from xpoint.data.shapes import load_shape, split_h5_index
    from xpoint.explain.explanation import explain_shapes
    from xpoint.runtime import resolve_device

    loaded = [  # bad shapes fail before the model loads
        load_shape(s, index=args.index, mesh_samples=args.sample_points) for s in shapes
    ]
    device = resolve_device(args.device)
    model, ckpt = load_model(args.model, device)
    set_precision(model, args.precision)
    command = "xpoint " + " ".join(
        shlex.quote(a) for a in (getattr(args, "argv", None) or sys.argv[1:])
    )
    indices = [args.index if args.index is not None else split_h5_index(s)[1] for s in shapes]
    options = {
        "up": args.up, "up_model": args.up_model, "top_k": args.top_k,
        "min_fraction": args.min_fraction, "familiarity": args.familiarity,
        "remove_outliers": args.remove_outliers, "remove_plane": args.remove_plane,
        "largest_cluster": args.largest_cluster, "sample_points": args.sample_points,
        "seed": args.seed, "command": command,
    }  # fmt: skip
    step = max(1, int(args.batch_size))
    expls: list[Any] = []
    writing = []
    for lo in range(0, len(loaded), step):
        batch = loaded[lo : lo + step]
        part = explain_shapes(
            model,
            ckpt,
            batch,
            names=[args.name] * len(batch),
            indices=indices[lo : lo + step],
            device=device,
            batch_size=args.batch_size,
            **options,
        )
        expls += part
        for expl, out in zip(part, outs[lo : lo + step]):
            if out is None:
                continue
            if pool is None:
                write_folder(expl, out, _file_options(args))
                log.info("wrote %s", out)
            else:
                writing.append((out, pool.submit(write_folder, expl, out, _file_options(args))))
    for out, done in writing:  # in order: the first failure is the one reported
        done.result()
        log.info("wrote %s", out)
    return expls


def _file_options(args: argparse.Namespace) -> dict[str, bool]:
    return {"overwrite": args.overwrite, "save_points": args.save_points, "png": not args.no_png}


def write_folder(expl: Any, out: Path, options: dict[str, bool]) -> Path:
    """One shape's output folder, written into a temporary folder that replaces `out` only
    when complete (`xpoint.io.atomic_dir`): explanation.json/.png/.html and, with
    `save_points`, points.npz/.ply. Runs in the rendering process (picklable arguments)."""
    from xpoint.io import atomic_dir
    from xpoint.reports.explanation_page import write_explanation_files

    with atomic_dir(out, overwrite=options["overwrite"]) as tmp:
        if options["save_points"]:
            from xpoint.explain.points_export import write_points_files

            write_points_files(expl, tmp)
        write_explanation_files(expl, tmp, png=options["png"])
    return out
