"""`dataset_info`: counts, positive fractions, folders of splits, bounded streaming."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from xpoint.affordances import AFFORDANCES
from xpoint.cli import main
from xpoint.data import info as info_module
from xpoint.data.h5 import write_dataset
from xpoint.data.info import dataset_info
from xpoint.errors import DataError


def _write(path: Path, s: int, n: int, seed: int, part: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    labels = rng.uniform(size=(s, n, 18)).astype(np.float32) ** 2
    labels[..., 3] = 0.5  # exactly 0.5 counts as positive
    labels[..., 4] = np.nextafter(np.float32(0.5), np.float32(0))
    cats = [["Table", "Bag", "Table"][i % 3] for i in range(s)]
    write_dataset(
        path,
        rng.normal(size=(s, n, 3)),
        labels,
        [str(i) for i in range(s)],
        cats,
        part_id=rng.integers(0, 3, size=(s, n)) if part else None,
        provenance={"source": "t", "generator": "test", "seed": seed},
    )
    return labels


def test_file_summary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(info_module, "_CHUNK_SHAPES", 3)  # several chunks, one partial
    labels = _write(tmp_path / "a.h5", s=10, n=50, seed=1, part=True)
    info = dataset_info(tmp_path / "a.h5")
    assert info["shapes"] == 10 and info["points"] == 50
    assert info["categories"] == {"Bag": 3, "Table": 7}
    assert info["affordances"] == list(AFFORDANCES)
    assert info["has_part_id"] is True and info["format_version"] == 1
    assert info["provenance"]["generator"] == "test"
    assert info["path"] == str(tmp_path / "a.h5")
    assert info["positive_fraction"]["openable"] == 1.0
    assert info["positive_fraction"]["layable"] == 0.0
    for j, name in enumerate(AFFORDANCES):
        assert info["positive_fraction"][name] == pytest.approx(
            float((labels[..., j] >= 0.5).mean()), abs=1e-12
        )
    json.dumps(info)  # JSON-able


def test_folder_summarises_each_split(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write(tmp_path / "train.h5", s=6, n=20, seed=1)
    _write(tmp_path / "val.h5", s=2, n=20, seed=2)
    info = dataset_info(tmp_path)
    assert set(info) == {"path", "train", "val"}
    assert info["train"]["shapes"] == 6 and info["val"]["shapes"] == 2
    assert info["val"]["has_part_id"] is False
    assert main(["data", "info", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["train"]["categories"] == {"Bag": 2, "Table": 4}


def test_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(DataError, match="folder holds none of"):
        dataset_info(tmp_path)
    with pytest.raises(DataError, match="no such file"):
        dataset_info(tmp_path / "nope.h5")
    (tmp_path / "x.h5").write_text("text")
    assert main(["data", "info", str(tmp_path / "x.h5")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an HDF5 file" in err[0]
