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


def test_console_exits_with_mains_code_and_freezes_the_collector(monkeypatch) -> None:
    import gc

    import xpoint.cli as cli

    monkeypatch.setattr(cli, "main", lambda: 3)
    gc.unfreeze()
    try:
        with pytest.raises(SystemExit) as exc:
            cli.console()
        assert exc.value.code == 3
        assert gc.get_freeze_count() > 0, "the shutdown's collections are not skipped"
    finally:
        gc.unfreeze()


def test_main_leaves_the_collector_alone() -> None:
    import gc

    gc.unfreeze()
    assert main(["--version"]) == 0
    assert gc.get_freeze_count() == 0


def test_the_console_script_and_dash_m_go_through_console() -> None:
    from pathlib import Path

    import tomllib

    root = Path(__file__).resolve().parents[2]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"xpoint": "xpoint.cli:console"}
    proc = subprocess.run(
        [sys.executable, "-m", "xpoint", "no-such-command"], capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert proc.returncode == EXIT_USAGE and "invalid choice" in proc.stderr
