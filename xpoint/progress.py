"""Progress bars on stderr, shown only when stderr is a terminal and not `--quiet`."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

T = TypeVar("T")

_quiet = False


def set_quiet(quiet: bool) -> None:
    """Silence every progress bar (the CLI's `-q`)."""
    global _quiet
    _quiet = quiet


def progress(
    iterable: Iterable[T], desc: str = "", total: int | None = None, unit: str = "it"
) -> Iterable[T]:
    """Wrap `iterable` in a tqdm bar on stderr when a person is watching."""
    if _quiet or not sys.stderr.isatty():
        return iterable
    from tqdm.auto import tqdm

    return tqdm(
        iterable,
        desc=desc,
        total=total,
        unit=unit,
        file=sys.stderr,
        leave=False,
        dynamic_ncols=True,
    )
