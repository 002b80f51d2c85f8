"""Errors that the CLI turns into one clear line and an exit code.

Library code raises these with a message that names the file and the problem; the CLI prints
`xpoint: error: <message>` and exits with `exit_code` (a traceback only with `-v`).
"""

from __future__ import annotations

import re

MAX_MESSAGE = 600
"""Longest error line the CLI prints (a hostile file's value is never echoed in full)."""


class XPointError(Exception):
    """A runtime or data error the user can act on. Exit code 1."""

    exit_code = 1


class DataError(XPointError):
    """A data or shape file is missing, malformed or unsafe."""


class CheckpointError(XPointError):
    """A model file is not an xpoint checkpoint, is of a newer format, or is unsafe."""


class UsageError(XPointError):
    """The command line asks for something impossible. Exit code 2, like argparse."""

    exit_code = 2


_LONG_QUOTED = re.compile(r"""(['"])([^'"]{80,})\1""")


def one_line(text: str, limit: int = MAX_MESSAGE) -> str:
    """`text` on one line (whitespace runs collapsed), each quoted value over 80 characters
    shortened (a hostile value is never echoed in full; file names are not quoted, so they stay
    whole), cut to `limit` characters."""
    text = " ".join(str(text).split())
    text = _LONG_QUOTED.sub(lambda m: f"{m[1]}{m[2][:60]}...{m[1]} ({len(m[2])} characters)", text)
    return text if len(text) <= limit else text[: limit - 3] + "..."
