"""The CLI framework: flags, exit codes, one-line errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from xpoint import __version__
from xpoint.cli import EXIT_USAGE, main

COMMANDS = ["data", "train", "evaluate", "info", "project", "explain", "report", "audit"]


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_every_command_is_registered(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    missing = [name for name in COMMANDS if f"    {name}" not in out]
    assert not missing, f"commands missing from `xpoint --help`: {missing}"


def test_unknown_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["no-such-command"]) == EXIT_USAGE
    assert "invalid choice" in capsys.readouterr().err


def test_data_error_is_one_line(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.h5"
    assert main(["data", "info", str(missing)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.h5" in err[0] and err[0].startswith("xpoint: error:")


def test_python_dash_m_works() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "xpoint", "--version"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and __version__ in proc.stdout


def test_help_does_not_import_torch() -> None:
    code = (
        "import sys; from xpoint.cli import main; main(['--help']); print('torch' in sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip().splitlines()[-1] == "False", "xpoint --help should stay light"
