"""`xpoint data synth|convert|info`: make, convert and describe datasets."""

from __future__ import annotations

import argparse
import json
import sys

from xpoint.cli.arguments import add_command, add_overwrite


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    data = sub.add_parser(
        "data",
        help="make, convert and describe datasets",
        description="Make, convert and describe xpoint datasets.",
    )
    dsub = data.add_subparsers(dest="data_command", required=True, metavar="ACTION")

    synth = add_command(
        dsub,
        common,
        "synth",
        "write the synthetic benchmark",
        "Write DIR/train.h5 and DIR/val.h5: procedurally built objects with known affordance "
        "regions.",
    )
    synth.add_argument("--out", required=True, metavar="DIR", help="output folder")
    # dests are write_benchmark's parameter names, so its errors are said about these flags
    synth.add_argument(
        "--train", dest="n_train", type=int, default=1000, metavar="N", help="training shapes"
    )
    synth.add_argument(
        "--val", dest="n_val", type=int, default=200, metavar="N", help="validation shapes"
    )
    synth.add_argument(
        "--points", dest="num_points", type=int, default=2048, metavar="N", help="points per shape"
    )
    synth.add_argument(
        "--categories",
        nargs="+",
        default=None,
        metavar="NAME",
        help="only these categories (default: all the generator knows)",
    )
    synth.add_argument(
        "--pickle",
        action="store_true",
        help="also write the official pickle structure (full_shape_*_data.pkl)",
    )
    add_overwrite(synth, "replace existing files")
    synth.set_defaults(func=_synth)

    convert = add_command(
        dsub,
        common,
        "convert",
        "official 3D-AffordanceNet pickles -> HDF5",
        "Convert an official 3D-AffordanceNet pickle (full_shape_*, partial_*, rotate_*) to the "
        "HDF5 format.",
    )
    convert.add_argument("src", metavar="SRC", help="a .pkl file")
    convert.add_argument("dst", metavar="DST.h5", help="the HDF5 file to write")
    convert.add_argument(
        "--full-shape",
        metavar="PKL",
        default=None,
        help="for rotate_* files: the matching full_shape_* pickle (default: found beside SRC)",
    )
    convert.add_argument(
        "--rotation",
        choices=["z", "so3"],
        default="z",
        help="for rotate_* files: which stored matrices to apply",
    )
    add_overwrite(convert, "replace DST if it exists")
    convert.set_defaults(func=_convert)

    info = add_command(
        dsub,
        common,
        "info",
        "summarise a dataset as JSON",
        "Print a JSON summary of an HDF5 dataset (or a folder holding train.h5 / val.h5).",
    )
    info.add_argument("path", metavar="PATH")
    info.set_defaults(func=_info)


def _synth(args: argparse.Namespace) -> int:
    from xpoint.data.synth import write_benchmark

    summary = write_benchmark(
        args.out,
        n_train=args.n_train,
        n_val=args.n_val,
        num_points=args.num_points,
        seed=args.seed,
        pickle=args.pickle,
        categories=args.categories,
        overwrite=args.overwrite,
    )
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0


def _convert(args: argparse.Namespace) -> int:
    from xpoint.data.convert import convert

    summary = convert(
        args.src,
        args.dst,
        full_shape=args.full_shape,
        rotation=args.rotation,
        overwrite=args.overwrite,
    )
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0


def _info(args: argparse.Namespace) -> int:
    from xpoint.data.info import dataset_info

    json.dump(dataset_info(args.path), sys.stdout, indent=2)
    print()
    return 0
