"""A bounded YAML loader for config files and `--set` values (untrusted input).

`yaml.safe_load` never runs code, but a few hundred bytes of nested aliases (the "billion
laughs") expand to gigabytes and take minutes. `load` uses a `SafeLoader` that refuses aliases
(`*name`; xpoint configs never need them), nesting deeper than `MAX_DEPTH` and more than
`MAX_NODES` nodes; `load_file` also refuses files larger than `MAX_YAML_BYTES` and anything but
a regular file. Errors are one line with the file, line and column, and never echo the input.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from xpoint.errors import UsageError

MAX_YAML_BYTES = 1 << 20
"""Largest config file read (xpoint's own are under 2 KB)."""

MAX_NODES = 100_000
MAX_DEPTH = 64


class YAMLRefused(yaml.YAMLError):
    """The document uses something the bounded loader refuses (aliases, too deep, too big)."""

    def __init__(self, problem: str, mark: Any = None) -> None:
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        super().__init__(f"{where}{problem}")


class _BoundedLoader(yaml.SafeLoader):
    """`SafeLoader` that refuses aliases and counts nodes and depth while composing."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._nodes = 0
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise YAMLRefused(
                "aliases (*name) are not allowed in xpoint YAML; write the value out",
                event.start_mark,
            )
        self._nodes += 1
        if self._nodes > MAX_NODES:
            raise YAMLRefused(f"more than {MAX_NODES} values", self.peek_event().start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise YAMLRefused(
                    f"nested deeper than {MAX_DEPTH} levels", self.peek_event().start_mark
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def load(text: str) -> Any:
    """Parse one YAML document with the bounded safe loader.

    Raises:
        yaml.YAMLError: invalid YAML, or `YAMLRefused` (aliases, too deep, too many nodes).
    """
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def describe_error(exc: yaml.YAMLError) -> str:
    """A one-line description of a YAML error (position and problem, never the input)."""
    if isinstance(exc, YAMLRefused):
        return str(exc)
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None) or "invalid YAML"
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    text = " ".join(f"{where}{problem}".split())
    return text if len(text) <= 200 else text[:197] + "..."


def load_file(path: str | os.PathLike[str]) -> Any:
    """Read and parse a YAML file within the bounds above.

    Raises:
        UsageError: not found, not a regular file, too large, not UTF-8, invalid or refused
            YAML; one line naming the file.
    """
    from xpoint.io import require_regular_file

    path = Path(path)
    if not path.exists():
        raise UsageError(f"{path}: config file not found")
    try:
        size = require_regular_file(path, "a YAML config file").st_size
    except Exception as exc:  # DataError -> the config's UsageError
        raise UsageError(str(exc)) from None
    if size > MAX_YAML_BYTES:
        raise UsageError(
            f"{path}: a {size >> 10} KiB config file; refused (at most {MAX_YAML_BYTES >> 10} KiB)"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise UsageError(f"{path}: not a text file (it is not UTF-8)") from None
    try:
        return load(text)
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML ({describe_error(exc)})") from None
    except RecursionError:
        raise UsageError(f"{path}: not valid YAML (nested too deeply)") from None
