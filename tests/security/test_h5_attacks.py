"""Hostile HDF5 files (issue 11, F2, F7, F10): data from other files, absurd declarations and bad
values are refused by every reader, with one line naming the file and the dataset."""

from __future__ import annotations

from pathlib import Path

import hostile_corpus as hc
import numpy as np
import pytest

from xpoint.data.h5 import ShapeDataset, open_checked, read_split
from xpoint.data.info import dataset_info
from xpoint.data.shapes import load_shape
from xpoint.errors import DataError

CONTAINMENT = {
    "external_link_abs": "dataset 'coords' is an external link",
    "external_link_rel": "dataset 'shape_id' is an external link",
    "soft_link_out": "dataset 'coords' (through soft link '/hidden') is an external link",
    "virtual_dataset": "dataset 'coords' is a virtual dataset",
    "external_raw": "dataset 'coords' keeps its data in external raw files",
    "huge_declaration": "declares 1099511627776 shapes; refused",
    "unstored_shapes": "declares 10000000 shapes but the file",
    "huge_chunks": "dataset 'labels' has chunks of 219 MiB; refused",
}
VALUES = {
    "nan_labels": (1, "dataset 'labels' holds non-finite values"),
    "labels_out_of_range": (0, "dataset 'labels' holds scores outside [0, 1]"),
    "nan_coords": (2, "dataset 'coords' holds non-finite values"),
    "huge_coords": (0, "dataset 'coords' holds coordinates beyond"),
}


@pytest.fixture(scope="module")
def attacks(tmp_path_factory) -> dict[str, Path]:
    return hc.write_h5_attacks(tmp_path_factory.mktemp("h5"))


def _readers(path: Path):
    yield "open_checked", lambda: open_checked(path).close()
    yield "dataset_info", lambda: dataset_info(path)
    yield "read_split", lambda: read_split(path)
    yield "ShapeDataset", lambda: [ShapeDataset(path, normalize=False)[i] for i in range(3)]
    yield "load_shape", lambda: [load_shape(f"{path}#{i}") for i in range(3)]


@pytest.mark.parametrize("name", sorted(CONTAINMENT))
def test_every_reader_refuses_data_from_outside_the_file(attacks, name) -> None:
    path = attacks[name]
    for reader, call in _readers(path):
        with pytest.raises(DataError) as info:
            call()
        message = str(info.value)
        assert message.startswith(f"{path}: ") and "\n" not in message, reader
        assert CONTAINMENT[name] in message, (reader, message)
        assert hc.SECRET not in message


@pytest.mark.parametrize("name", sorted(VALUES))
def test_bad_values_are_refused_naming_file_shape_and_dataset(attacks, name) -> None:
    path = attacks[name]
    index, problem = VALUES[name]
    readers = dict(_readers(path))
    if "labels" not in problem:
        readers.pop("dataset_info")  # it summarises labels only
    readers.pop("open_checked")  # metadata only
    for reader, call in readers.items():
        with pytest.raises(DataError) as info:
            call()
        message = str(info.value)
        assert message.startswith(f"{path}: shape {index}"), (reader, message)
        assert problem in message, (reader, message)


def test_the_valid_base_file_reads(tmp_path) -> None:
    path = hc.write_valid_h5(tmp_path / "ok.h5")
    assert dataset_info(path)["shapes"] == 3
    assert read_split(path)["coords"].shape == (3, 32, 3)
    assert np.isfinite(load_shape(f"{path}#2").points).all()


def test_an_internal_soft_link_is_followed(tmp_path) -> None:
    import h5py

    path = hc.write_valid_h5(tmp_path / "soft.h5")
    with h5py.File(path, "a") as f:
        f.move("coords", "coords_real")
        f["coords"] = h5py.SoftLink("/coords_real")
    assert read_split(path)["coords"].shape == (3, 32, 3)


def test_special_files_are_refused(tmp_path) -> None:
    fifo = hc.make_fifo(tmp_path / "fifo.h5")
    with pytest.raises(DataError, match="is a FIFO"):
        open_checked(fifo)
