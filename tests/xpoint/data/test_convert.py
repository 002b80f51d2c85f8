"""Official pickle -> HDF5 conversion, through the library and the `xpoint data` CLI."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from xpoint.affordances import AFFORDANCES
from xpoint.cli import main
from xpoint.data.convert import convert
from xpoint.data.h5 import ShapeDataset, read_split
from xpoint.data.pickles import (
    write_full_shape_pickle,
    write_partial_pickle,
    write_rotate_pickle,
)
from xpoint.data.transforms import random_rotation
from xpoint.errors import DataError, UsageError

N = 2048  # the real files' point count


def _data(s: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    coords = rng.normal(size=(s, N, 3)).astype(np.float32)
    labels = np.clip(rng.normal(0.3, 0.4, size=(s, N, 18)), 0, 1).astype(np.float32)
    cats = [["Mug", "Chair", "Knife"][i % 3] for i in range(s)]
    return coords, labels, [f"{1000 + i}" for i in range(s)], cats


def _order() -> list[str]:
    perm = np.random.default_rng(42).permutation(18)
    return ["displaY" if AFFORDANCES[j] == "display" else AFFORDANCES[j] for j in perm]


@pytest.mark.parametrize("label_shape", ["column", "flat"])
def test_full_shape_round_trip(tmp_path: Path, label_shape: str) -> None:
    coords, labels, ids, cats = _data(5)
    src = write_full_shape_pickle(
        tmp_path / "full_shape_val_data.pkl",
        coords,
        labels,
        ids,
        cats,
        affordance_order=_order(),
        label_shape=label_shape,
    )
    summary = convert(src, tmp_path / "val.h5")
    assert summary["kind"] == "full_shape" and summary["shapes"] == 5 and summary["points"] == N
    assert summary["categories"] == {"Chair": 2, "Knife": 1, "Mug": 2}
    out = read_split(tmp_path / "val.h5")
    np.testing.assert_array_equal(out["coords"], coords)
    np.testing.assert_array_equal(out["labels"], labels)  # canonical order restored
    assert out["shape_id"] == ids and out["category"] == cats
    ds = ShapeDataset(tmp_path / "val.h5")
    assert ds.provenance["generator"] == "xpoint.data.convert"
    assert ds.provenance["source"] == str(src) and len(ds.provenance["source_sha256"]) == 64


def test_partial_round_trip_one_sample_per_view(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    coords = rng.normal(size=(3, 4, 256, 3)).astype(np.float32)
    labels = rng.uniform(size=(3, 4, 256, 18)).astype(np.float32)
    src = write_partial_pickle(
        tmp_path / "partial_val_data.pkl",
        coords,
        labels,
        ["a", "b", "c"],
        ["Bag", "Bag", "Hat"],
        affordance_order=_order(),
    )
    summary = convert(src, tmp_path / "partial.h5")
    assert (summary["kind"], summary["shapes"], summary["points"]) == ("partial", 12, 256)
    out = read_split(tmp_path / "partial.h5")
    np.testing.assert_array_equal(out["labels"], labels.reshape(12, 256, 18))
    assert out["shape_id"][:5] == ["a/view0", "a/view1", "a/view2", "a/view3", "b/view0"]


@pytest.mark.parametrize("rotation", ["z", "so3"])
def test_rotate_round_trip(tmp_path: Path, rotation: str) -> None:
    coords, labels, ids, cats = _data(3)
    full = write_full_shape_pickle(tmp_path / "elsewhere.pkl", coords, labels, ids, cats)
    rng = np.random.default_rng(2)
    mats = {
        "z": np.stack([[random_rotation(rng, "up") for _ in range(2)] for _ in ids]),
        "so3": np.stack([[random_rotation(rng, "so3") for _ in range(2)] for _ in ids]),
    }
    src = write_rotate_pickle(tmp_path / "rotate_val_data.pkl", mats, ids, cats)
    with pytest.raises(UsageError, match="--full-shape"):  # no full_shape_val_data.pkl beside it
        convert(src, tmp_path / "rot.h5", rotation=rotation)
    summary = convert(src, tmp_path / "rot.h5", full_shape=full, rotation=rotation)
    assert summary["shapes"] == 6 and summary["rotation"] == rotation
    out = read_split(tmp_path / "rot.h5")
    r = mats[rotation][1, 0].astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(out["coords"][2], coords[1] @ r.T, atol=1e-5)
    np.testing.assert_array_equal(out["labels"][2], labels[1])
    assert out["shape_id"][2] == f"{ids[1]}/{rotation}0"


def test_refuses_existing_destination_unless_overwrite(tmp_path: Path) -> None:
    coords, labels, ids, cats = _data(2)
    src = write_full_shape_pickle(tmp_path / "full_shape_x.pkl", coords, labels, ids, cats)
    dst = tmp_path / "x.h5"
    dst.write_text("precious")
    with pytest.raises(UsageError, match="exists"):
        convert(src, dst)
    assert dst.read_text() == "precious"
    convert(src, dst, overwrite=True)
    assert len(read_split(dst)["shape_id"]) == 2


def test_bad_record_midway_leaves_nothing(tmp_path: Path) -> None:
    coords, labels, ids, cats = _data(300)  # more than one write batch before the bad record
    src = write_full_shape_pickle(tmp_path / "full_shape_bad.pkl", coords, labels, ids, cats)
    with open(src, "rb") as f:
        records = pickle.load(f)
    del records[290]["full_shape"]["label"]["cut"]
    with open(src, "wb") as f:
        pickle.dump(records, f)
    with pytest.raises(DataError, match="record 290: .*missing affordance 'cut'"):
        convert(src, tmp_path / "bad.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full_shape_bad.pkl"]


def test_empty_pickle_is_refused(tmp_path: Path) -> None:
    src = tmp_path / "full_shape_empty.pkl"
    src.write_bytes(pickle.dumps([]))
    with pytest.raises(DataError, match="holds no records"):
        convert(src, tmp_path / "e.h5")
    assert not (tmp_path / "e.h5").exists()


# --- CLI -----------------------------------------------------------------------------------------


def test_cli_convert_and_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    coords, labels, ids, cats = _data(4)
    src = write_full_shape_pickle(
        tmp_path / "full_shape_train_data.pkl", coords, labels, ids, cats, affordance_order=_order()
    )
    dst = tmp_path / "train.h5"
    assert main(["data", "convert", str(src), str(dst)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["shapes"] == 4 and summary["kind"] == "full_shape"
    assert main(["data", "info", str(dst)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {"shapes", "points", "categories", "affordances", "positive_fraction"} <= set(info)
    assert info["shapes"] == 4 and info["points"] == N
    assert info["affordances"] == list(AFFORDANCES)
    assert info["categories"] == {"Chair": 1, "Knife": 1, "Mug": 2}
    for j, name in enumerate(AFFORDANCES):
        assert info["positive_fraction"][name] == pytest.approx(
            float((labels[..., j] >= 0.5).mean())
        )
    # a second convert without --overwrite is a usage error (exit 2)
    assert main(["data", "convert", str(src), str(dst)]) == 2
    assert "exists" in capsys.readouterr().err


def test_cli_bad_pickle_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    class Evil:
        def __reduce__(self):
            return os.system, (f"touch {tmp_path / 'pwned'}",)

    src = tmp_path / "full_shape_evil.pkl"
    src.write_bytes(pickle.dumps([Evil()]))
    dst = tmp_path / "evil.h5"
    assert main(["data", "convert", str(src), str(dst)]) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "refuses to unpickle" in lines[0] and str(src) in lines[0]
    assert captured.out == ""
    assert not dst.exists() and not (tmp_path / "pwned").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full_shape_evil.pkl"]
