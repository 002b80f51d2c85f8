"""The CLI's last line of defence (issue 11, F12): whatever escapes a command is one line that
names the command's files, never a bare exception class name."""

from __future__ import annotations

import errno

import pytest

import xpoint.cli.info
from xpoint.cli import main
from xpoint.errors import DataError, one_line


@pytest.mark.parametrize(
    ("exc", "expected"),
    [
        (MemoryError(), "xpoint info ran out of memory (files: {p})"),
        (OSError(errno.ENOSPC, "No space left on device"), "{p}: no space left on device"),
        (OSError(errno.EACCES, "Permission denied", "/x/y"), "/x/y: Permission denied"),
        (KeyError("state"), "xpoint info failed unexpectedly (files: {p}): KeyError: 'state'"),
        (RecursionError(), "xpoint info: an input is nested too deeply (files: {p})"),
        (ValueError("a\n$x$\n ^"), "ValueError: a $x$ ^ (run with -v"),
    ],
)
def test_escaped_exceptions_are_one_line_naming_the_files(
    tmp_path, monkeypatch, capsys, exc, expected
) -> None:
    path = tmp_path / "m.pt"
    path.write_bytes(b"x")

    def boom(args):
        raise exc

    monkeypatch.setattr(xpoint.cli.info, "_info", boom)
    assert main(["info", str(path)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xpoint: error: ")
    assert expected.format(p=path) in lines[0]


def test_library_errors_are_collapsed_and_shortened(monkeypatch, capsys) -> None:
    def boom(args):
        raise DataError("f.h5: bad\nvalue '" + "y" * 5000 + "'")

    monkeypatch.setattr(xpoint.cli.info, "_info", boom)
    assert main(["info", "whatever.pt"]) == 1
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "y" * 100 not in line and "(5000 characters)" in line


def test_one_line_keeps_paths_whole() -> None:
    path = "/data/" + "a" * 300 + "/x.h5"
    assert one_line(f"{path}: refused") == f"{path}: refused"
    assert len(one_line("z " * 1000)) == 600
