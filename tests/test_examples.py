"""The Python examples in examples/ run (on the shipped model and a few synthetic shapes) and say
what they should."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(script: str, *args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_explain_a_shape(tmp_path: Path) -> None:
    printed = _run("explain_a_shape.py", "--out", str(tmp_path), "--device", "cpu")
    assert "Checkpoint(" in printed and "projected)" in printed
    assert "most points: " in printed and "looks like " in printed
    for name in ("explanation.json", "explanation.png", "explanation.html"):
        assert (tmp_path / name).is_file(), name


def test_audit_a_model(tmp_path: Path) -> None:
    printed = _run("audit_a_model.py", "--shapes", "2", "--out", str(tmp_path), "--device", "cpu")
    assert "57 prototypes on 2 shapes: mean purity " in printed
    assert "least pure prototypes:" in printed and "(sha256 " in printed
    for name in ("audit.csv", "audit.json", "audit.html"):
        assert (tmp_path / name).is_file(), name
