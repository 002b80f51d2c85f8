"""Argument boilerplate the subcommands share (not a command: it is not in `COMMANDS`).

    p = add_command(sub, common, "audit", HELP, DESCRIPTION, raw=True)
    add_model_and_data(p, "an xpoint checkpoint", data_metavar="VAL.h5", data_help="...")
    add_batch_size(p, "shapes per forward pass (default: 16; results do not depend on it)")

Every help text stays the command's own: these helpers only fix the flags, types, metavars and
defaults that the commands have in common.
"""

from __future__ import annotations

import argparse


def add_command(
    sub: argparse._SubParsersAction,
    common: argparse.ArgumentParser,
    name: str,
    help: str,
    description: str,
    *,
    epilog: str | None = None,
    raw: bool = False,
) -> argparse.ArgumentParser:
    """The subcommand's parser, with the common flags (`parents=[common]`).

    Args:
        help: the line in `xpoint --help`; description: the text of `xpoint NAME --help`.
        raw: keep the description's line breaks (`RawDescriptionHelpFormatter`); otherwise
            the CLI's default formatter (`xpoint.cli.DefaultsFormatter`).
    """
    parser: argparse.ArgumentParser
    if raw:
        parser = sub.add_parser(
            name,
            parents=[common],
            help=help,
            description=description,
            epilog=epilog,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
    else:
        parser = sub.add_parser(
            name, parents=[common], help=help, description=description, epilog=epilog
        )
    return parser


def add_model(p: argparse.ArgumentParser, help: str) -> None:
    """The positional checkpoint, `MODEL.pt`."""
    p.add_argument("model", metavar="MODEL.pt", help=help)


def add_model_and_data(
    p: argparse.ArgumentParser, model_help: str, *, data_metavar: str, data_help: str
) -> None:
    """`MODEL.pt` and the required `--data`."""
    add_model(p, model_help)
    p.add_argument("--data", required=True, metavar=data_metavar, help=data_help)


def add_batch_size(
    p: argparse.ArgumentParser | argparse._ArgumentGroup, help: str, default: int = 16
) -> None:
    """`--batch-size B`: shapes (or model inputs) per forward pass."""
    p.add_argument("--batch-size", type=int, default=default, metavar="B", help=help)


def add_overwrite(p: argparse.ArgumentParser | argparse._ArgumentGroup, help: str) -> None:
    """`--overwrite`: replace existing output."""
    p.add_argument("--overwrite", action="store_true", help=help)


def add_up_model(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """`--up-model PATH`: the up-axis classifier `--up auto` asks (`xpoint.orientation`)."""
    p.add_argument(
        "--up-model",
        default=None,
        metavar="PATH",
        help="with --up auto: the up-axis model file (default: the shipped "
        "examples/models/up_axis_synth.pt); 'none': choose by the model's own familiarity "
        "instead (rarely right, the behaviour before the classifier)",
    )


def check_up_model(up: str | None, up_model: str | None) -> None:
    """`--up-model` only with `--up auto`, and its file read now (before any work), so a bad one
    is one line naming it (`xpoint.orientation.classify.check_up_setting`)."""
    if up_model is None:
        return
    from xpoint.orientation.classify import check_up_setting

    check_up_setting(up, up_model)


__all__ = [
    "add_batch_size",
    "add_command",
    "add_model",
    "add_model_and_data",
    "add_overwrite",
    "add_up_model",
    "check_up_model",
]
