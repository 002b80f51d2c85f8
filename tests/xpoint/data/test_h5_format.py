"""The HDF5 format: writer, validation, read_split, and the lazy ShapeDataset."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from xpoint.affordances import AFFORDANCES
from xpoint.data.h5 import (
    FORMAT,
    FORMAT_VERSION,
    DatasetWriter,
    ShapeDataset,
    read_split,
    write_dataset,
)
from xpoint.data.transforms import Augmentation
from xpoint.errors import DataError, UsageError

S, N = 6, 128


def _arrays(seed: int = 0, s: int = S, n: int = N):
    rng = np.random.default_rng(seed)
    coords = (rng.normal(size=(s, n, 3)) * 3 + 5).astype(np.float32)
    labels = rng.uniform(size=(s, n, 18)).astype(np.float32)
    # column 0 encodes the point index, so tests can see which point a label came from
    labels[:, :, 0] = np.arange(n) / (n - 1)
    part_id = rng.integers(0, 4, size=(s, n))
    ids = [f"id{i}" for i in range(s)]
    return coords, labels, ids, [["Mug", "Knife"][i % 2] for i in range(s)], part_id


@pytest.fixture
def split(tmp_path: Path):
    coords, labels, ids, cats, part = _arrays()
    path = write_dataset(
        tmp_path / "train.h5",
        coords,
        labels,
        ids,
        cats,
        part_id=part,
        provenance={"source": "test", "generator": "pytest", "seed": 0},
    )
    return path, coords, labels, ids, cats, part


@pytest.mark.parametrize("compression", ["lzf", "gzip", "none"])
def test_round_trip_and_attributes(tmp_path: Path, compression: str) -> None:
    coords, labels, ids, cats, part = _arrays()
    path = write_dataset(
        tmp_path / "a.h5",
        coords,
        labels,
        ids,
        cats,
        part_id=part,
        provenance={"source": "unit", "generator": "g", "seed": 3},
        compression=compression,
    )
    out = read_split(path)
    np.testing.assert_array_equal(out["coords"], coords)
    np.testing.assert_array_equal(out["labels"], labels)
    np.testing.assert_array_equal(out["part_id"], part)
    assert out["shape_id"] == ids and out["category"] == cats
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == FORMAT and int(f.attrs["format_version"]) == FORMAT_VERSION
        assert list(f.attrs["affordances"]) == list(AFFORDANCES)
        assert f["coords"].chunks == (1, N, 3) and f["labels"].chunks == (1, N, 18)
        assert f["coords"].dtype == np.float32 and f["labels"].dtype == np.float32
        prov = json.loads(f.attrs["provenance"])
    assert prov["source"] == "unit" and prov["seed"] == 3 and "created" in prov
    assert "numpy" in prov["versions"]


def test_writer_appends_in_batches(tmp_path: Path) -> None:
    coords, labels, ids, cats, _ = _arrays()
    with DatasetWriter(tmp_path / "b.h5", N, provenance={"source": "x"}) as w:
        w.add(coords[:2], labels[:2], ids[:2], cats[:2])
        w.add(coords[2:], labels[2:], ids[2:], cats[2:])
        assert w.count == S
    out = read_split(tmp_path / "b.h5")
    np.testing.assert_array_equal(out["coords"], coords)
    assert "part_id" not in out


def test_writer_leaves_nothing_on_failure_and_refuses_existing(tmp_path: Path) -> None:
    coords, labels, ids, cats, _ = _arrays()
    dst = tmp_path / "c.h5"
    with pytest.raises(ValueError, match="labels must be"):
        with DatasetWriter(dst, N) as w:
            w.add(coords, labels, ids, cats)
            w.add(coords, labels[:, :, :17], ids, cats)
    assert list(tmp_path.iterdir()) == []
    write_dataset(dst, coords, labels, ids, cats)
    with pytest.raises(UsageError, match="exists"):
        write_dataset(dst, coords, labels, ids, cats)
    write_dataset(dst, coords[:2], labels[:2], ids[:2], cats[:2], overwrite=True)
    assert len(read_split(dst)["shape_id"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.h5"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"labels": lambda a: a * 2}, r"\[0, 1\]"),
        ({"coords": lambda a: np.where(a > 6, np.nan, a)}, "non-finite"),
        ({"shape_id": lambda a: a[:-1]}, "shape ids"),
    ],
)
def test_writer_validates_values(tmp_path: Path, change, message) -> None:
    coords, labels, ids, cats, _ = _arrays()
    args = {"coords": coords, "labels": labels, "shape_id": ids, "category": cats}
    for key, fn in change.items():
        args[key] = fn(np.asarray(args[key]) if key != "shape_id" else args[key])
    with pytest.raises(ValueError, match=message):
        write_dataset(tmp_path / "d.h5", **args)
    assert not (tmp_path / "d.h5").exists()


def test_read_split_indices_any_order(split) -> None:
    path, coords, labels, ids, _, part = split
    out = read_split(path, indices=[4, 1, 4, -1])
    np.testing.assert_array_equal(out["coords"], coords[[4, 1, 4, 5]])
    np.testing.assert_array_equal(out["part_id"], part[[4, 1, 4, 5]])
    assert out["shape_id"] == [ids[i] for i in (4, 1, 4, 5)]
    with pytest.raises(IndexError):
        read_split(path, indices=[S])


def _tamper(path: Path, fn) -> Path:
    with h5py.File(path, "a") as f:
        fn(f)
    return path


@pytest.mark.parametrize(
    ("tamper", "message"),
    [
        (lambda f: f.attrs.__setitem__("format", "something.else"), "not an xpoint dataset"),
        (lambda f: f.attrs.__setitem__("format_version", FORMAT_VERSION + 1), "newer"),
        (lambda f: f.attrs.__setitem__("affordances", list(AFFORDANCES[::-1])), "canonical order"),
        (lambda f: f.__delitem__("category"), "missing dataset 'category'"),
        (
            lambda f: (
                f.__delitem__("labels"),
                f.create_dataset("labels", data=np.zeros((S, N, 17))),
            ),
            "labels has shape",
        ),
        (
            lambda f: (
                f.__delitem__("part_id"),
                f.create_dataset("part_id", data=np.zeros((S, 3))),
            ),
            "part_id has shape",
        ),
    ],
)
def test_invalid_files_are_refused_naming_the_file(split, tamper, message) -> None:
    path = _tamper(split[0], tamper)
    for reader in (read_split, ShapeDataset):
        with pytest.raises(DataError, match=message) as err:
            reader(path)
        assert str(path) in str(err.value)


def test_not_hdf5_missing_and_folder(tmp_path: Path, split) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    with pytest.raises(DataError, match="not an HDF5 file"):
        ShapeDataset(bad)
    with pytest.raises(DataError, match="no such file"):
        ShapeDataset(tmp_path / "missing.h5")
    with pytest.raises(DataError, match="is a folder; give one split file"):
        ShapeDataset(tmp_path)


# --- ShapeDataset --------------------------------------------------------------------------------


def test_sample_dict_contract(split) -> None:
    path, coords, labels, ids, cats, part = split
    ds = ShapeDataset(path)
    assert ds._h5 is None  # lazy: nothing open until the first item
    assert len(ds) == S and ds.num_points == N and ds.affordances == AFFORDANCES
    assert ds.shape_ids == ids and ds.categories == cats
    assert ds.provenance["generator"] == "pytest"
    item = ds[3]
    assert set(item) == {"points", "labels", "part_id", "index", "shape_id", "category"}
    assert item["points"].dtype == torch.float32 and item["points"].shape == (N, 3)
    assert item["labels"].dtype == torch.float32 and item["labels"].shape == (N, 18)
    assert item["part_id"].dtype == torch.int64
    assert (item["index"], item["shape_id"], item["category"]) == (3, ids[3], cats[3])
    x = coords[3].astype(np.float64)
    expected = (x - x.mean(0)) / np.linalg.norm(x - x.mean(0), axis=1).max()
    np.testing.assert_allclose(item["points"].numpy(), expected, atol=1e-6)
    assert abs(float(item["points"].norm(dim=1).max()) - 1) < 1e-6
    np.testing.assert_array_equal(item["labels"].numpy(), labels[3])
    np.testing.assert_array_equal(item["part_id"].numpy(), part[3])
    raw = ShapeDataset(path, normalize=False)[3]
    np.testing.assert_array_equal(raw["points"].numpy(), coords[3])
    assert ds[-1]["index"] == S - 1
    with pytest.raises(IndexError):
        ds[S]


def test_missing_part_id_is_minus_one_and_limit(tmp_path: Path) -> None:
    coords, labels, ids, cats, _ = _arrays()
    path = write_dataset(tmp_path / "np.h5", coords, labels, ids, cats)
    ds = ShapeDataset(path, limit=2)
    assert len(ds) == 2 and ds.shape_ids == ids[:2]
    assert torch.equal(ds[0]["part_id"], torch.full((N,), -1))


def test_pickles_without_the_handle(split) -> None:
    ds = ShapeDataset(split[0])
    ds[0]
    assert ds._h5 is not None
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._h5 is None
    assert torch.equal(clone[2]["points"], ds[2]["points"])
    ds.close()


@pytest.mark.parametrize("num_points", [N // 4, N * 2 + 5])
def test_resampling_keeps_labels_and_parts_with_their_points(split, num_points: int) -> None:
    path, coords, labels, *_ = split
    part = split[5]
    ds = ShapeDataset(path, num_points=num_points, normalize=False, seed=1)
    item = ds[2]
    assert item["points"].shape == (num_points, 3) and ds.file_num_points == N
    src = np.rint(item["labels"][:, 0].numpy() * (N - 1)).astype(int)  # column 0 = point index
    np.testing.assert_array_equal(item["points"].numpy(), coords[2][src])
    np.testing.assert_array_equal(item["labels"].numpy(), labels[2][src])
    np.testing.assert_array_equal(item["part_id"].numpy(), part[2][src])
    if num_points < N:
        assert len(set(src)) == num_points and src[0] == 0  # FPS from point 0, distinct
    else:
        assert set(src) == set(range(N))  # every point kept, plus repeats
    again = ShapeDataset(path, num_points=num_points, normalize=False, seed=1)[2]
    assert torch.equal(again["points"], item["points"])
    assert torch.equal(ds[2]["points"], item["points"])  # from the per-process index cache


def _recording_transform(sample, rng):
    out = dict(sample)
    out["points"] = sample["points"] + rng.uniform(-1, 1)
    assert isinstance(sample["points"], np.ndarray)
    return out


def test_transform_seeded_by_seed_epoch_index(split) -> None:
    path = split[0]
    a = ShapeDataset(path, transform=_recording_transform, seed=5)
    b = ShapeDataset(path, transform=_recording_transform, seed=5)
    assert torch.equal(a[1]["points"], b[1]["points"])
    b.set_epoch(1)
    assert not torch.equal(a[1]["points"], b[1]["points"])
    a.set_epoch(1)
    assert torch.equal(a[1]["points"], b[1]["points"])
    c = ShapeDataset(path, transform=_recording_transform, seed=6)
    c.set_epoch(1)
    assert not torch.equal(a[1]["points"], c[1]["points"])
    plain = ShapeDataset(path, seed=5)
    offsets = {float((a[i]["points"] - plain[i]["points"]).mean()) for i in range(S)}
    assert len(offsets) == S  # each index draws its own numbers


def test_dataloader_workers_give_identical_batches(split) -> None:
    path = split[0]

    def batches(workers: int, epoch: int) -> list[dict]:
        ds = ShapeDataset(path, transform=Augmentation(), seed=3, num_points=N // 2)
        ds.set_epoch(epoch)
        loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=workers, shuffle=False)
        return list(loader)

    for epoch in (0, 1):
        single, multi = batches(0, epoch), batches(2, epoch)
        assert len(single) == len(multi) == S // 2
        for x, y in zip(single, multi):
            assert torch.equal(x["points"], y["points"])
            assert torch.equal(x["labels"], y["labels"])
            assert torch.equal(x["part_id"], y["part_id"])
            assert x["shape_id"] == y["shape_id"] and torch.equal(x["index"], y["index"])
    assert not torch.equal(batches(0, 0)[0]["points"], batches(0, 1)[0]["points"])


def test_getitem_is_fast(tmp_path: Path) -> None:
    """A 2048-point shape reads in well under a millisecond (generous bound for shared CPUs)."""
    import time

    coords, labels, ids, cats, part = _arrays(s=32, n=2048)
    path = write_dataset(tmp_path / "big.h5", coords, labels, ids, cats, part_id=part)
    ds = ShapeDataset(path)
    ds[0]
    start = time.perf_counter()
    for _ in range(3):
        for i in range(len(ds)):
            ds[i]
    per_item = (time.perf_counter() - start) / (3 * len(ds))
    assert per_item < 0.01, f"{per_item * 1e3:.2f} ms per item"
