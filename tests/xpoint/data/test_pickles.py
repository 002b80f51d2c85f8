"""The official-pickle reader: structure, label shapes, column order, views, rotations, safety."""

from __future__ import annotations

import builtins
import importlib
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest

from xpoint.affordances import AFFORDANCES
from xpoint.data.pickles import (
    detect_kind,
    load_pickle,
    read_records,
    read_samples,
    write_full_shape_pickle,
    write_partial_pickle,
    write_rotate_pickle,
)
from xpoint.data.transforms import random_rotation
from xpoint.errors import DataError

S, N = 4, 64


def _data(
    seed: int = 0, s: int = S, n: int = N
) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    rng = np.random.default_rng(seed)
    coords = rng.normal(size=(s, n, 3)).astype(np.float32)
    labels = rng.uniform(size=(s, n, 18)).astype(np.float32)
    labels[labels < 0.3] = 0.0
    return coords, labels, [f"shape{i}" for i in range(s)], ["Mug", "Knife", "Chair", "Mug"][:s]


def _shuffled_order(seed: int) -> list[str]:
    perm = np.random.default_rng(seed).permutation(18)
    return [
        "displaY"
        if AFFORDANCES[j] == "display"
        else AFFORDANCES[j].upper()
        if k % 3 == 0
        else AFFORDANCES[j]
        for k, j in enumerate(perm)
    ]


def _raw_records(
    coords: np.ndarray,
    labels: np.ndarray,
    ids: list[str],
    cats: list[str],
    order: list[str],
    flat: bool,
) -> list[dict]:
    """Records built by hand, independently of the writer under test."""
    from xpoint.affordances import canonical_name

    out = []
    for i in range(len(ids)):
        label = {}
        for name in order:
            col = labels[i][:, AFFORDANCES.index(canonical_name(name))]
            label[name] = col.copy() if flat else col.reshape(-1, 1).copy()
        out.append(
            {
                "shape_id": ids[i],
                "semantic class": cats[i],
                "affordance": list(order),
                "full_shape": {"coordinate": coords[i].copy(), "label": label},
            }
        )
    return out


@pytest.mark.parametrize("flat", [False, True], ids=["column", "flat"])
@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_hand_built_pickle_reads_in_canonical_order(
    tmp_path: Path, flat: bool, protocol: int
) -> None:
    coords, labels, ids, cats = _data()
    order = _shuffled_order(protocol)
    path = tmp_path / "full_shape_val_data.pkl"
    with open(path, "wb") as f:
        pickle.dump(_raw_records(coords, labels, ids, cats, order, flat), f, protocol=protocol)
    out = read_samples(path)
    assert out["kind"] == "full_shape"
    np.testing.assert_array_equal(out["coords"], coords)
    np.testing.assert_array_equal(out["labels"], labels)
    assert out["shape_id"] == ids and out["category"] == cats
    assert out["labels"].dtype == np.float32 and out["coords"].dtype == np.float32


@pytest.mark.parametrize("label_shape", ["column", "flat"])
def test_writer_produces_the_official_structure(tmp_path: Path, label_shape: str) -> None:
    coords, labels, ids, cats = _data(1)
    order = _shuffled_order(7)
    path = write_full_shape_pickle(
        tmp_path / "full_shape_train_data.pkl",
        coords,
        labels,
        ids,
        cats,
        affordance_order=order,
        label_shape=label_shape,
    )
    with open(path, "rb") as f:
        records = pickle.load(f)  # plain pickle, as the official loader does
    assert isinstance(records, list) and len(records) == S
    rec = records[2]
    assert set(rec) == {"shape_id", "semantic class", "affordance", "full_shape"}
    assert rec["affordance"] == order and rec["semantic class"] == "Chair"
    assert rec["full_shape"]["coordinate"].shape == (N, 3)
    expected = (N, 1) if label_shape == "column" else (N,)
    assert all(v.shape == expected for v in rec["full_shape"]["label"].values())
    # the official loader's rule: Y[:, j] = label[names[j]] for names = record 0's list
    y = np.concatenate(
        [rec["full_shape"]["label"][a].reshape(-1, 1) for a in rec["affordance"]], axis=1
    )
    perm = [AFFORDANCES.index("display" if a == "displaY" else a.lower()) for a in order]
    np.testing.assert_array_equal(y, labels[2][:, perm])
    np.testing.assert_array_equal(read_samples(path)["labels"], labels)


def test_partial_views_become_one_sample_each(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    coords = rng.normal(size=(2, 4, N, 3)).astype(np.float32)
    labels = rng.uniform(size=(2, 4, N, 18)).astype(np.float32)
    path = write_partial_pickle(
        tmp_path / "partial_val_data.pkl",
        coords,
        labels,
        ["a", "b"],
        ["Bag", "Bed"],
        view_ids=[0, 1, 2, 3],
        affordance_order=_shuffled_order(1),
        label_shape="flat",
    )
    out = read_samples(path)
    assert out["kind"] == "partial"
    assert out["shape_id"] == [f"{s}/view{v}" for s in "ab" for v in range(4)]
    assert out["category"] == ["Bag"] * 4 + ["Bed"] * 4
    np.testing.assert_array_equal(out["coords"], coords.reshape(8, N, 3))
    np.testing.assert_array_equal(out["labels"], labels.reshape(8, N, 18))


@pytest.mark.parametrize("family", ["z", "so3"])
def test_rotate_file_applies_each_matrix_to_the_aligned_full_shape(
    tmp_path: Path, family: str
) -> None:
    coords, labels, ids, cats = _data(4)
    full = write_full_shape_pickle(tmp_path / "full_shape_val_data.pkl", coords, labels, ids, cats)
    rng = np.random.default_rng(0)
    mats = {
        m: np.stack(
            [
                np.stack([random_rotation(rng, "up" if m == "z" else "so3") for _ in range(3)])
                for _ in range(S)
            ]
        )
        for m in ("z", "so3")
    }
    path = write_rotate_pickle(tmp_path / "rotate_val_data.pkl", mats, ids, cats)
    out = read_samples(path, rotation=family)  # finds full_shape_val_data.pkl beside it
    assert out["kind"] == "rotate"
    assert out["shape_id"] == [f"{s}/{family}{r}" for s in ids for r in range(3)]
    stored = mats[family].astype(np.float32).astype(np.float64)
    for k in range(S * 3):
        i, r = divmod(k, 3)
        expected = (stored[i, r] @ coords[i].astype(np.float64).T).T
        np.testing.assert_allclose(out["coords"][k], expected, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(out["labels"][k], labels[i])
    assert read_samples(path, full_shape=full, rotation=family)["shape_id"] == out["shape_id"]


def test_rotate_file_must_align_with_its_full_shape_file(tmp_path: Path) -> None:
    coords, labels, ids, cats = _data(4)
    write_full_shape_pickle(
        tmp_path / "full_shape_val_data.pkl", coords[:3], labels[:3], ids[:3], cats[:3]
    )
    mats = {"z": np.broadcast_to(np.eye(3), (S, 1, 3, 3))}
    path = write_rotate_pickle(tmp_path / "rotate_val_data.pkl", mats, ids, cats)
    with pytest.raises(DataError, match="must align"):
        read_samples(path)


def test_kind_from_keys_when_the_name_does_not_say(tmp_path: Path) -> None:
    coords, labels, ids, cats = _data()
    path = write_full_shape_pickle(tmp_path / "mine.pkl", coords, labels, ids, cats)
    records = read_records(path)
    assert detect_kind(path, records) == "full_shape"
    with pytest.raises(DataError, match="cannot tell"):
        detect_kind(tmp_path / "other.pkl", [{"shape_id": "x"}])


def test_legacy_numpy_core_globals_are_admitted(tmp_path: Path) -> None:
    """numpy 1.x pickles name `numpy.core.multiarray`; they must load under numpy 2."""
    coords, labels, ids, cats = _data()
    records = _raw_records(coords, labels, ids, cats, list(AFFORDANCES), flat=False)
    data = pickle.dumps(records, protocol=2)
    legacy = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert legacy != data
    path = tmp_path / "full_shape_old.pkl"
    path.write_bytes(legacy)
    np.testing.assert_array_equal(read_samples(path)["labels"], labels)


# --- malformed records ---------------------------------------------------------------------------


def _write(path: Path, obj: object) -> Path:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=4)
    return path


def _good_records() -> list[dict]:
    coords, labels, ids, cats = _data(s=3)
    return _raw_records(coords, labels, ids, cats, list(AFFORDANCES), flat=False)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r: r[1].pop("full_shape"), "record 1: missing key 'full_shape'"),
        (lambda r: r[2].pop("semantic class"), "record 2: missing key 'semantic class'"),
        (
            lambda r: r[0]["full_shape"].pop("coordinate"),
            "record 0: missing key 'full_shape/coordinate'",
        ),
        (
            lambda r: r[1]["full_shape"]["label"].pop("stab"),
            "record 1: .*missing affordance 'stab'",
        ),
        (lambda r: r[2]["affordance"].pop(), "record 2: key 'affordance': expected 18 names"),
        (lambda r: r[0]["affordance"].__setitem__(0, "fly"), "record 0: key 'affordance': unknown"),
        (lambda r: r[0]["affordance"].__setitem__(0, "stab"), "record 0: .*names repeat"),
        (
            lambda r: r[1]["full_shape"]["label"].__setitem__("cut", np.zeros((N, 2))),
            r"record 1: key 'full_shape/label/cut': expected \(64, 1\) or \(64,\)",
        ),
        (
            lambda r: r[1]["full_shape"]["label"].__setitem__("cut", np.full((N, 1), 2.0)),
            r"record 1: .*\[0, 1\]",
        ),
        (
            lambda r: r[0]["full_shape"].__setitem__("coordinate", np.zeros((N, 2))),
            r"record 0: key 'full_shape/coordinate': expected \(N, 3\)",
        ),
        (
            lambda r: r[0]["full_shape"]["coordinate"].__setitem__((0, 0), np.nan),
            "record 0: .*non-finite",
        ),
        (
            lambda r: r[2]["full_shape"].__setitem__("coordinate", np.array(["a"] * 3)),
            "record 2: .*expected numbers",
        ),
        (lambda r: r.__setitem__(1, "not a dict"), "record 1: expected a dict"),
    ],
)
def test_malformed_records_are_named_by_index_and_key(tmp_path: Path, mutate, message) -> None:
    records = _good_records()
    mutate(records)
    path = _write(tmp_path / "full_shape_bad.pkl", records)
    with pytest.raises(DataError, match=message) as err:
        read_samples(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("obj", [{"a": 1}, (1, 2), "text"])
def test_top_level_must_be_a_list(tmp_path: Path, obj: object) -> None:
    path = _write(tmp_path / "full_shape_x.pkl", obj)
    with pytest.raises(DataError, match="expected a list of records"):
        read_records(path)


def test_not_a_pickle_and_truncated_and_missing(tmp_path: Path) -> None:
    text = tmp_path / "full_shape_text.pkl"
    text.write_text("hello, not a pickle\n")
    with pytest.raises(DataError, match="not a readable pickle"):
        read_records(text)
    good = _write(tmp_path / "full_shape_ok.pkl", _good_records())
    cut = tmp_path / "full_shape_cut.pkl"
    cut.write_bytes(good.read_bytes()[:-500])
    with pytest.raises(DataError, match="not a readable pickle"):
        read_records(cut)
    with pytest.raises(DataError, match="no such file"):
        read_records(tmp_path / "nope.pkl")


# --- untrusted pickles ---------------------------------------------------------------------------


class _Payload:
    """Pickles as `func(*args)`: what an attacker's pickle would call on load."""

    def __init__(self, func, *args) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _malicious(tmp_path: Path, payload: _Payload, nested: bool) -> Path:
    obj = payload
    if nested:  # hidden inside an otherwise well-formed record
        records = _good_records()
        records[1]["full_shape"]["label"]["grasp"] = payload
        obj = records
    return _write(tmp_path / "full_shape_evil.pkl", obj)


@pytest.mark.parametrize("nested", [False, True], ids=["top", "nested"])
def test_os_system_payload_never_runs(tmp_path: Path, nested: bool) -> None:
    marker = tmp_path / "pwned"
    path = _malicious(tmp_path, _Payload(os.system, f"touch {marker}"), nested)
    with pytest.raises(DataError) as err:
        read_records(path)
    msg = str(err.value)
    assert str(path) in msg
    assert f"refuses to unpickle {os.system.__module__}.system" in msg
    assert "not allowed in a dataset pickle" in msg
    assert not marker.exists()
    # the same file really is a working exploit with a plain unpickler (the test can fail)
    with open(path, "rb") as f:
        pickle.load(f)
    assert marker.exists()


@pytest.mark.parametrize(
    ("func", "args", "name"),
    [
        (builtins.eval, ("__import__('pathlib').Path({m!r}).touch()",), "builtins.eval"),
        (builtins.exec, ("open({m!r}, 'w').close()",), "builtins.exec"),
        (subprocess.call, (["touch", "{m}"],), "subprocess.call"),
        (importlib.import_module, ("os",), "importlib.import_module"),
    ],
)
def test_other_code_execution_globals_are_refused(tmp_path: Path, func, args, name) -> None:
    marker = str(tmp_path / "pwned")
    args = tuple(
        a.format(m=marker)
        if isinstance(a, str)
        else [x.format(m=marker) for x in a]
        if isinstance(a, list)
        else a
        for a in args
    )
    path = _malicious(tmp_path, _Payload(func, *args), nested=True)
    with pytest.raises(DataError, match=f"refuses to unpickle {name}"):
        load_pickle(path)
    assert not Path(marker).exists()


def test_functools_partial_is_refused(tmp_path: Path) -> None:
    import functools

    path = _write(tmp_path / "full_shape_p.pkl", [functools.partial(int, "3")])
    with pytest.raises(DataError, match="refuses to unpickle functools.partial"):
        load_pickle(path)


def test_plain_data_and_numpy_scalars_load(tmp_path: Path) -> None:
    obj = [
        {
            "a": (1, 2.5, "x", b"by", None, True),
            "s": {1, 2},
            "f": frozenset({3}),
            "c": complex(1, 2),
            "np": np.float32(1.5),
            "i": np.int64(7),
            "arr": np.arange(6, dtype=np.int16).reshape(2, 3)[:, ::2],
        }
    ]
    for protocol in range(0, pickle.HIGHEST_PROTOCOL + 1):
        path = tmp_path / f"p{protocol}.pkl"
        with open(path, "wb") as f:
            pickle.dump(obj, f, protocol=protocol)
        got = load_pickle(path)
        assert got[0]["a"] == obj[0]["a"] and got[0]["s"] == {1, 2}
        assert got[0]["np"] == np.float32(1.5) and got[0]["np"].dtype == np.float32
        np.testing.assert_array_equal(got[0]["arr"], obj[0]["arr"])
