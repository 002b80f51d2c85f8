"""The `xpoint` command line: argparse subcommands behind `main(argv=None) -> int`.

The CLI is the top layer: `xpoint.cli -> xpoint.reports -> xpoint.explain -> xpoint` (core).
Each module of this package (`COMMANDS`, in `xpoint --help` order) exposes
`register(subparsers, common)`, which adds its parser(s) with `parents=[common]` and sets
`func=<callable(args) -> int>`. Command modules import heavy libraries (torch, matplotlib,
open3d) inside their functions, so `xpoint --help` is quick.

Exit codes: 0 success, 1 runtime or data error (one line; traceback only with `-v`), 2 usage
error, 3 "ran fine, but an audit failed its threshold", 130 interrupted.

Every failure is one line on stderr, `xpoint: error: ...`, at most `MAX_MESSAGE` characters:
library errors already name the file and the problem; anything else (a bug, `MemoryError`, an
`OSError` such as a full disk) is described by `describe_failure`, which names the command's
input and output files and the exception in one line.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from xpoint import __version__
from xpoint.errors import UsageError, XPointError, one_line

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_AUDIT_FAILED = 0, 1, 2, 3


log = logging.getLogger("xpoint")


class DefaultsFormatter(argparse.HelpFormatter):
    """Help that shows every option's default (unless its help already names one, or the
    default says nothing: None, False, a suppressed value)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text.lower()
            or default is None
            or default is False
            or default == argparse.SUPPRESS
            or isinstance(action, (argparse._HelpAction, argparse._VersionAction))
        ):
            return text
        return f"{text} (default: %(default)s)"


class _TopFormatter(argparse.RawDescriptionHelpFormatter, DefaultsFormatter):
    """`xpoint --help`: the example epilog keeps its line breaks."""


class _Parser(argparse.ArgumentParser):
    """Subcommand parsers: `DefaultsFormatter` unless a command asks for another."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)


EPILOG = """example (the shipped example model, trained on synthetic shapes):
  xpoint explain examples/models/xpointnet_pn2_synth.pt examples/shapes/mug.npy
  xpoint explain examples/models/xpointnet_pn2_synth.pt scan.ply --up auto --save-points
  xpoint explain examples/models/xpointnet_pn2_synth.pt shapes/ more/*.obj   # many at once

Models expect +y up (pass --up z for z-up files, or --up auto). `xpoint COMMAND --help`
shows each command's options and defaults."""


def common_parser() -> argparse.ArgumentParser:
    """The flags every subcommand shares."""
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("common options")
    group.add_argument(
        "--device",
        default="auto",
        metavar="{auto,cpu,cuda[:i]}",
        help="where to run models (default: auto)",
    )
    group.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    group.add_argument(
        "--threads",
        type=_positive_int,
        default=None,
        metavar="N",
        help="CPU threads for torch (default: $OMP_NUM_THREADS, else what bench/ measured "
        "fastest for this command; see xpoint.tuning)",
    )
    group.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging; tracebacks on errors"
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bars or info logging"
    )
    return common


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


#: The subcommands, in `xpoint --help` order; each is the module `xpoint.cli.<name>`.
COMMANDS = (
    "data",
    "train",
    "evaluate",
    "info",
    "project",
    "explain",
    "report",
    "audit",
    "study",
)


def _command_modules():
    """The command modules, in `COMMANDS` order."""
    return [importlib.import_module(f"xpoint.cli.{name}") for name in COMMANDS]


def build_parser() -> argparse.ArgumentParser:
    """The full `xpoint` parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="xpoint",
        description="Interpretable affordance detection on 3D point clouds with "
        "probabilistic prototypes.",
        epilog=EPILOG,
        formatter_class=_TopFormatter,
    )
    parser.add_argument("--version", action="version", version=f"xpoint {__version__}")
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    common = common_parser()
    for module in _command_modules():
        module.register(sub, common)
    return parser


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


def _flag(parser: argparse.ArgumentParser, args: argparse.Namespace, dest: str) -> str | None:
    """The long option (e.g. `--top-k`) that sets `dest` in the subcommand that ran, if any."""
    while True:
        for action in parser._actions:
            if action.dest == dest and action.option_strings:
                return max(action.option_strings, key=len)
        chosen = [
            a.choices[getattr(args, a.dest)]
            for a in parser._actions
            if isinstance(a, argparse._SubParsersAction) and getattr(args, a.dest, None)
        ]
        if not chosen:
            return None
        parser = chosen[0]


def _message(
    exc: XPointError, parser: argparse.ArgumentParser | None, args: argparse.Namespace | None
) -> str:
    """The error line: a library `UsageError` about a parameter the command sets with a flag
    (`top_k must be >= 1`) is said about the flag (`--top-k must be >= 1`)."""
    parameter = getattr(exc, "parameter", None)
    if isinstance(exc, UsageError) and parameter and parser is not None and args is not None:
        flag = _flag(parser, args, parameter)
        if flag is not None:
            return exc.for_flag(flag)
    return str(exc)


def _named_files(args: argparse.Namespace | None) -> list[str]:
    """The file and folder arguments of a parsed command line (what a failure is about)."""
    if args is None:
        return []
    names = []
    for key, value in sorted(vars(args).items()):
        if key in ("func", "command", "device") or not isinstance(value, str) or not value:
            continue
        if os.path.lexists(value.split("#")[0]) or key in ("out", "output"):
            names.append(value)
    return names


def describe_failure(exc: BaseException, args: argparse.Namespace | None = None) -> str:
    """One line for an exception that is not an `XPointError`, naming the files involved."""
    import errno

    files = _named_files(args)
    about = f" (files: {', '.join(files)})" if files else ""
    command = (
        f"xpoint {args.command}" if args is not None and hasattr(args, "command") else "xpoint"
    )
    if isinstance(exc, MemoryError):
        return f"{command} ran out of memory{about}; the input is too large or malformed"
    if isinstance(exc, RecursionError):
        return f"{command}: an input is nested too deeply{about}"
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else ", ".join(files) or "a file"
        if exc.errno == errno.ENOSPC:
            return f"{name}: no space left on device; nothing half-written was kept"
        reason = exc.strerror or one_line(str(exc), 200)
        return f"{name}: {reason}"
    detail = one_line(str(exc), 200)
    kind = type(exc).__name__
    if type(exc).__module__ not in ("builtins",):
        kind = f"{type(exc).__module__.split('.')[0]} {kind}"
    return (
        f"{command} failed unexpectedly{about}: {kind}: {detail or 'no details'} "
        f"(run with -v for the traceback)"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `xpoint` command line and return its exit code.

    The logging and progress-bar settings it makes for the command are undone on return, so
    calling `main` from Python (tests, notebooks) leaves the process as it was.
    """
    from xpoint import progress

    handlers, level, propagate = list(log.handlers), log.level, log.propagate
    quiet = progress._quiet
    try:
        return _main(argv)
    finally:
        log.handlers[:] = handlers
        log.setLevel(level)
        log.propagate = propagate
        progress.set_quiet(quiet)


def console() -> NoReturn:
    """The `xpoint` console script and `python -m xpoint`: `main()`, then exit with its code.

    Before the exit the garbage collector's objects are frozen (`gc.freeze`): the interpreter's
    shutdown then skips its collections over them. With torch imported that is ~165,000
    objects, and the shutdown took 0.5-0.8 s of every such command's wall time on the 2-core
    machine (bench/README.md, "Issue 12 with xpoint 0.4.3"). Everything else about the exit is
    as usual: atexit handlers run, streams are flushed, modules are torn down. Only the console
    script does this; `main()` called from Python leaves the collector as it was.
    """
    code = main()
    gc.freeze()  # the streams are flushed by the exit itself, as before (a closed pipe included)
    sys.exit(code)


def _main(argv: Sequence[str] | None) -> int:
    verbose = 0
    parser: argparse.ArgumentParser | None = None
    args: argparse.Namespace | None = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        args.argv = list(argv) if argv is not None else sys.argv[1:]  # provenance: the command
        verbose = getattr(args, "verbose", 0)
        from xpoint.tuning import apply as apply_tuning

        apply_tuning(args.command, getattr(args, "threads", None))  # before torch is imported
        _setup_logging(verbose, getattr(args, "quiet", False))
        from xpoint.progress import set_quiet

        set_quiet(getattr(args, "quiet", False))
        code = args.func(args)
        return EXIT_OK if code is None else int(code)
    except SystemExit as exc:  # argparse: --help, --version, usage errors
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    except XPointError as exc:
        if verbose:
            raise
        print(f"xpoint: error: {one_line(_message(exc, parser, args))}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("xpoint: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, MemoryError, OSError: still one line unless -v
        if verbose:
            raise
        print(f"xpoint: error: {one_line(describe_failure(exc, args))}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    console()
