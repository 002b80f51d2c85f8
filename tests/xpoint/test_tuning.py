"""xpoint.tuning: thread, wait-policy and allocator settings applied by the CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from xpoint import tuning
from xpoint.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _child(code: str, **env: str) -> list[str]:
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    base.update(env, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", code], env=base, capture_output=True, text=True, check=True
    )
    return out.stdout.split()


_PROBE = (
    "import os, sys; from xpoint.tuning import apply; s = apply(sys.argv[1] if len(sys.argv) > 1 "
    "else 'explain', {threads}); import torch; "
    "print(torch.get_num_threads(), os.environ.get('OMP_WAIT_POLICY', '-'), s.allocator_tuned)"
)


def test_before_torch_import_sets_threads_policy_and_allocator():
    threads, policy, tuned = _child(_PROBE.format(threads="None"))
    assert threads == "1"  # explain's default: one shape at a time
    assert policy == "PASSIVE"
    assert tuned == ("True" if sys.platform.startswith("linux") else "False")


@pytest.mark.slow  # three fresh interpreters importing torch
def test_explicit_threads_and_opt_out():
    assert _child(_PROBE.format(threads="2"))[0] == "2"
    threads, policy, tuned = _child(_PROBE.format(threads="None"), XPOINT_TUNING="0")
    assert (policy, tuned) == ("-", "False")
    assert threads == str(_child("import torch; print(torch.get_num_threads())")[0])


@pytest.mark.slow  # two fresh interpreters importing torch
def test_environment_wins_over_the_default():
    assert _child(_PROBE.format(threads="None"), OMP_NUM_THREADS="2")[0] == "2"
    assert _child(_PROBE.format(threads="None"), OMP_WAIT_POLICY="ACTIVE")[1] == "ACTIVE"


def test_defaults_and_validation():
    assert tuning.default_threads("explain") == 1
    assert tuning.default_threads("no-such-command") is None
    with pytest.raises(ValueError, match="at least 1"):
        tuning.apply("train", 0)


def test_every_command_takes_threads(capsys):
    from xpoint.cli import COMMANDS

    for command in COMMANDS:
        argv = [command, "synth"] if command == "data" else [command]  # data has actions
        assert main([*argv, "--help"]) == 0
        assert "--threads N" in capsys.readouterr().out, command
    assert main(["info", "--threads", "0", "x.pt"]) == 2
    assert "--threads: must be at least 1" in capsys.readouterr().err


def test_numpy_blas_gets_one_thread_unless_the_environment_says_otherwise():
    code = (
        "import os; from xpoint.tuning import apply; apply('project'); import numpy; "
        "print(os.environ.get('OPENBLAS_NUM_THREADS', '-'))"
    )
    clean = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    run = {"capture_output": True, "text": True, "check": True}
    out = subprocess.run(
        [sys.executable, "-c", code], env={**clean, "PYTHONPATH": str(ROOT)}, **run
    )
    assert out.stdout.split() == ["1"]
    env = {**clean, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "3"}
    assert subprocess.run([sys.executable, "-c", code], env=env, **run).stdout.split() == ["3"]


def test_report_renders_with_two_workers_unless_there_are_fewer_cores(monkeypatch):
    monkeypatch.setattr(tuning.os, "cpu_count", lambda: 2)
    assert tuning.default_render_workers() == 2
    monkeypatch.setattr(tuning.os, "cpu_count", lambda: 16)
    assert tuning.default_render_workers() == 2
    monkeypatch.setattr(tuning.os, "cpu_count", lambda: 1)
    assert tuning.default_render_workers() == 1
    monkeypatch.setattr(tuning.os, "cpu_count", lambda: None)
    assert tuning.default_render_workers() == 1


def test_side_threads_follow_torch_the_cores_and_the_users_limit(monkeypatch):
    import torch

    before = torch.get_num_threads()
    monkeypatch.setattr(tuning, "usable_cores", lambda: 2)
    monkeypatch.setattr(tuning, "_LIMIT", None)
    try:
        torch.set_num_threads(1)
        assert tuning.side_threads() == 2  # torch on one thread: the second core is free
        monkeypatch.setattr(tuning, "usable_cores", lambda: 1)
        assert tuning.side_threads() == 1
        monkeypatch.setattr(tuning, "usable_cores", lambda: 16)
        assert tuning.side_threads() == 2
        assert tuning.side_threads(most=4) == 4
        monkeypatch.setattr(tuning, "_LIMIT", 1)  # --threads 1: one thread, as asked
        assert tuning.side_threads() == 1
        torch.set_num_threads(2)
        monkeypatch.setattr(tuning, "_LIMIT", None)
        assert tuning.side_threads() == 1  # torch splits the products itself
    finally:
        torch.set_num_threads(before)


def test_the_users_thread_count_is_the_limit_a_default_is_not(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(tuning, "_LIMIT", None)
    monkeypatch.setattr(tuning, "_set_threads", lambda n: None)
    tuning.apply("report")
    assert tuning.thread_limit() is None  # report's default of one thread
    tuning.apply("report", 3)
    assert tuning.thread_limit() == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    tuning.apply("report")
    assert tuning.thread_limit() == 1
