"""Errors that the CLI turns into one clear line and an exit code, and the argument checks.

Library code raises these with a message that names the file and the problem; the CLI prints
`xpoint: error: <message>` and exits with `exit_code` (a traceback only with `-v`).

Library messages name the Python parameter (`top_k must be >= 1, got 0`); a `UsageError` raised
with `parameter=` lets the CLI say the same about its flag (`--top-k must be >= 1, got 0`), so
each argument is validated once, in the library.
"""

from __future__ import annotations

import math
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


class UsageError(XPointError, ValueError):
    """An argument asks for something impossible. Exit code 2, like argparse.

    A `ValueError`, so `except ValueError` in calling code catches a bad argument as usual.

    Attributes:
        parameter: the Python parameter the message starts with (e.g. "top_k"), or None. The
            CLI rewrites that leading name to the matching flag ("--top-k").
    """

    exit_code = 2

    def __init__(self, message: str, *, parameter: str | None = None) -> None:
        super().__init__(message)
        self.parameter = parameter

    def for_flag(self, flag: str) -> str:
        """The message with its leading parameter name replaced by `flag`."""
        text = str(self)
        if self.parameter and text.startswith(self.parameter):
            return flag + text[len(self.parameter) :]
        return text


def check_at_least(name: str, value: int | float | None, minimum: int | float) -> None:
    """Raise `UsageError("<name> must be >= <minimum>, got <value>")` unless value >= minimum.

    `None` passes (an optional argument left out).
    """
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= minimum:
        raise UsageError(f"{name} must be >= {minimum}, got {value!r}", parameter=name)


def check_in_range(
    name: str,
    value: float | None,
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise `UsageError("<name> must be in [low, high], got <value>")` unless it is inside.

    `low_open` / `high_open` exclude the bound (the message writes `(` / `)`); `None` passes.
    """
    if value is None:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (
            value < high if high_open else value <= high
        )
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise UsageError(f"{name} must be in {interval}, got {value!r}", parameter=name)


_LONG_QUOTED = re.compile(r"""(['"])([^'"]{80,})\1""")


def one_line(text: str, limit: int = MAX_MESSAGE) -> str:
    """`text` on one line (whitespace runs collapsed), each quoted value over 80 characters
    shortened (a hostile value is never echoed in full; file names are not quoted, so they stay
    whole), cut to `limit` characters."""
    text = " ".join(str(text).split())
    text = _LONG_QUOTED.sub(lambda m: f"{m[1]}{m[2][:60]}...{m[1]} ({len(m[2])} characters)", text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


__all__ = [
    "CheckpointError",
    "DataError",
    "UsageError",
    "XPointError",
    "check_at_least",
    "check_in_range",
    "one_line",
]
