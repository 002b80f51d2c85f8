"""Hostile dataset pickles (issue 11, F1 and F7): every one refused, none crashes the reader.

The payloads are loaded in a child process, so a reader that segfaults shows up as a failed
test (a negative return code) instead of killing pytest.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import hostile_corpus as hc
import numpy as np
import pytest

from xpoint.data.pickles import read_samples, write_full_shape_pickle
from xpoint.data.safe_pickle import load_pickle
from xpoint.errors import DataError

ROOT = Path(__file__).resolve().parents[2]

_CHILD = """
import json, sys
from xpoint.data.safe_pickle import load_pickle
from xpoint.errors import DataError
out = {}
for path in sys.argv[1:]:
    try:
        load_pickle(path)
        out[path] = "LOADED"
    except DataError as exc:
        out[path] = str(exc)
    print(json.dumps(out), flush=True)
"""


@pytest.fixture(scope="module")
def refusals(tmp_path_factory) -> dict[str, str]:
    paths = hc.write_pickles(tmp_path_factory.mktemp("pickles"))
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, *map(str, paths.values())],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"the reader died (rc {proc.returncode}): {proc.stderr[-500:]}"
    by_path = json.loads(proc.stdout.strip().splitlines()[-1])
    return {name: by_path[str(path)] for name, path in paths.items()}


@pytest.mark.parametrize("name", sorted(hc.pickle_payloads()))
def test_hostile_pickle_is_refused_with_one_line_naming_the_file(refusals, name) -> None:
    message = refusals[name]
    assert message != "LOADED"
    assert f"full_shape_{name}.pkl" in message and "\n" not in message
    assert "refuse" in message or "not a readable pickle" in message


def test_the_reasons_are_specific(refusals) -> None:
    assert "os.system" in refusals["os_system"]
    assert "builtins.eval" in refusals["eval_stack_global"]
    assert "dtype object is not allowed" in refusals["dtype_build_scalar"]
    assert "pickled state is not its own" in refusals["dtype_flags_state"]
    assert "nesting deeper" in refusals["deep_tuple_key"]
    assert "MiB in memory" in refusals["shared_reference_bomb"]
    assert "needs 8796093022208 bytes" in refusals["reconstruct_huge_shape"]
    assert "self-reference" in refusals["self_reference"]
    assert "values on the stack at once" in refusals["stack_flood"]
    assert "memoised values" in refusals["memo_flood"]


@pytest.mark.parametrize("name", ["dtype_build_scalar", "deep_tuple_key"])
def test_the_crash_payloads_are_real(tmp_path, name) -> None:
    """The corpus is live: the standard unpickler segfaults on both F1 payloads."""
    path = tmp_path / "p.pkl"
    path.write_bytes(hc.pickle_payloads()[name])
    proc = subprocess.run(
        [
            sys.executable,
            "-W",
            "ignore",
            "-c",
            "import pickle,sys; pickle.load(open(sys.argv[1],'rb'))",
            str(path),
        ],
        capture_output=True,
        timeout=60,
    )
    if proc.returncode >= 0:
        pytest.skip(f"this numpy / CPython no longer crashes on {name} (rc {proc.returncode})")
    assert proc.returncode < 0


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_honest_pickles_of_every_protocol_still_load(tmp_path, protocol) -> None:
    rng = np.random.default_rng(protocol)
    coords = rng.normal(size=(2, 16, 3)).astype(np.float32)
    labels = rng.uniform(size=(2, 16, 18)).astype(np.float32)
    path = write_full_shape_pickle(
        tmp_path / "full_shape_x.pkl", coords, labels, ["a", "b"], ["Chair", "Mug"],
        protocol=protocol,
    )  # fmt: skip
    out = read_samples(path)
    np.testing.assert_array_equal(out["coords"], coords)
    np.testing.assert_allclose(out["labels"], labels)
    assert out["shape_id"] == ["a", "b"]


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_values_round_trip_as_plain_arrays(tmp_path, protocol) -> None:
    values = {
        "f": np.float32(1.5),
        "i": np.int64(-3),
        "s": np.str_("héllo"),
        "b": np.bytes_(b"ab"),
        "big_endian": np.arange(6, dtype=">f8").reshape(2, 3),
        "fortran": np.asfortranarray(np.arange(6, dtype=np.int16).reshape(2, 3)),
        "bools": np.array([True, False]),
        "complex": np.array([1 + 2j]),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "tuple": (np.arange(2), np.arange(3)),
        "set": {1, 2},
        "shared": [np.arange(3)] * 2,
        "bytes": bytearray(b"xyz"),
    }
    path = tmp_path / "v.pkl"
    path.write_bytes(pickle.dumps(values, protocol=protocol))
    out = load_pickle(path)
    for key, value in values.items():
        if isinstance(value, np.ndarray):
            assert type(out[key]) is np.ndarray and out[key].dtype == value.dtype
            np.testing.assert_array_equal(out[key], value)
        elif key in ("tuple", "shared"):
            assert all(type(a) is np.ndarray for a in out[key])
        else:
            assert out[key] == value and type(out[key]) is type(value)


def test_object_arrays_are_refused(tmp_path) -> None:
    path = tmp_path / "o.pkl"
    path.write_bytes(pickle.dumps(np.array([1, "x"], dtype=object), protocol=4))
    with pytest.raises(DataError, match="dtype object is not allowed"):
        load_pickle(path)


def test_special_files_are_refused_without_opening(tmp_path) -> None:
    fifo = hc.make_fifo(tmp_path / "full_shape_fifo.pkl")
    with pytest.raises(DataError, match="is a FIFO"):
        load_pickle(fifo)
    link = tmp_path / "full_shape_zero.pkl"
    link.symlink_to("/dev/zero")
    with pytest.raises(DataError, match="is a device"):
        load_pickle(link)
