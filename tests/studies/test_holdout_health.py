"""studies/holdout_health.py: each cell's last `health` record, per variant, baselines skipped."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def hh():
    spec = importlib.util.spec_from_file_location(
        "holdout_health", ROOT / "studies/holdout_health.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["holdout_health"] = module
    spec.loader.exec_module(module)
    return module


def _run(study: Path, variant: str, seed: int, records: list[dict]) -> None:
    run = study / "cells" / variant / f"seed{seed}" / "run"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_the_last_health_record_of_each_seed_is_read(
    hh, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    early = {"epoch": 1, "health": {"purity": 0.1, "dead": 40}}
    _run(tmp_path, "proto", 0, [early, {"epoch": 2, "health": {"purity": 0.5, "dead": 2}}])
    _run(tmp_path, "proto", 1, [early, {"epoch": 2, "health": {"purity": 0.7, "dead": 0}}])
    _run(tmp_path, "baseline", 0, [{"epoch": 1, "train": {"loss": 1.0}}])  # no prototypes
    assert hh.last_health(tmp_path / "cells/baseline/seed0/run/metrics.jsonl") is None
    assert hh.main([str(tmp_path)]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert rows[1:] == ["| proto | 0.500, 0.700 | 0.600 | [2, 0] |"]  # header, then proto only
