"""Errors: a bad argument is a `UsageError` (a `ValueError`) naming the parameter; the CLI says
the same about its flag; each check lives once, in the library."""

from __future__ import annotations

import pickle

import pytest

from xpoint.cli import main
from xpoint.errors import UsageError, XPointError, check_at_least, check_in_range


def test_usage_error_is_a_value_error() -> None:
    err = UsageError("top_k must be >= 1, got 0", parameter="top_k")
    assert isinstance(err, ValueError) and isinstance(err, XPointError) and err.exit_code == 2
    assert err.for_flag("--top-k") == "--top-k must be >= 1, got 0"
    assert UsageError("no parameter").for_flag("--x") == "no parameter"
    assert str(pickle.loads(pickle.dumps(err))) == str(err)  # crosses process pools


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: check_at_least("top_k", 0, 1), "top_k must be >= 1, got 0"),
        (lambda: check_at_least("workers", 1.5, 2), "workers must be >= 2, got 1.5"),
        (lambda: check_at_least("limit", True, 1), "limit must be >= 1, got True"),
        (lambda: check_in_range("p", 1.5, 0, 1), "p must be in [0, 1], got 1.5"),
        (lambda: check_in_range("p", 0.0, 0, 1, low_open=True), "p must be in (0, 1], got 0.0"),
        (lambda: check_in_range("p", float("nan"), 0, 1), "p must be in [0, 1], got nan"),
    ],
)
def test_checks_name_the_parameter(call, message: str) -> None:
    with pytest.raises(UsageError) as err:
        call()
    assert str(err.value) == message and message.startswith(err.value.parameter)


def test_checks_pass_good_values_and_none() -> None:
    check_at_least("top_k", 1, 1)
    check_at_least("limit", None, 1)
    check_in_range("p", 1.0, 0, 1)
    check_in_range("p", None, 0, 1)


def test_the_cli_says_it_about_the_flag(tmp_path, capsys) -> None:
    assert main(["data", "synth", "--out", str(tmp_path / "s"), "--points", "0"]) == 2
    assert capsys.readouterr().err.strip() == "xpoint: error: --points must be >= 1, got 0"
    assert main(["data", "synth", "--out", str(tmp_path / "s"), "--val", "-1"]) == 2
    assert capsys.readouterr().err.strip() == "xpoint: error: --val must be >= 0, got -1"
    assert not (tmp_path / "s").exists()
