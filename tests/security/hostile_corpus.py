"""The hostile inputs of the security probe (issue 11), rebuilt in a temporary folder.

Every builder writes one file (or a few) under `root` and returns the path a command is given.
Nothing here is committed as a binary: the tests build the corpus on the fly.

Pickles are written opcode by opcode (`_Pickle`), since `pickle.dump` cannot produce most of
them; each docstring says what the unguarded reader did with it.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from xpoint.affordances import NUM_AFFORDANCES

SECRET = "root:x:0:0:SECRET-LINE-FROM-OUTSIDE-THE-FILE"
"""What the "other file" of the HDF5 attacks holds; it must never reach any output."""


# --- pickles -------------------------------------------------------------------------------------


class _Pickle:
    """A protocol-2 opcode writer (enough for every attack below)."""

    def __init__(self) -> None:
        self.out = bytearray(b"\x80\x02")

    def raw(self, data: bytes) -> _Pickle:
        self.out += data
        return self

    def glob(self, module: str, name: str) -> _Pickle:
        return self.raw(b"c" + module.encode() + b"\n" + name.encode() + b"\n")

    def text(self, value: str) -> _Pickle:
        data = value.encode()
        return self.raw(b"X" + struct.pack("<I", len(data)) + data)

    def data(self, value: bytes) -> _Pickle:
        return self.raw(b"C" + bytes([len(value)]) + value if len(value) < 256 else b"")

    def int(self, value: int) -> _Pickle:
        return self.raw(b"J" + struct.pack("<i", value))

    def dtype(self, name: str, state: tuple) -> _Pickle:
        """`numpy.dtype(name, False, True)` followed by `BUILD state`."""
        self.glob("numpy", "dtype").text(name).raw(b"\x89\x88\x87R")
        self.raw(b"(")
        for item in state:
            if item is None:
                self.raw(b"N")
            elif isinstance(item, str):
                self.text(item)
            else:
                self.int(item)
        return self.raw(b"tb")

    def bytes(self) -> bytes:
        return bytes(self.out + b".")


_PLAIN_STATE = (3, "<", None, None, None, -1, -1, 0)


def pickle_payloads() -> dict[str, bytes]:
    """name -> hostile pickle bytes; every one must be refused with a `DataError`."""
    p: dict[str, bytes] = {}
    # F1: numpy.dtype('O') whose BUILD clears the object flags, then scalar(dtype, 8 bytes):
    # numpy takes the 8 attacker bytes as a PyObject* (segfault, or a live object of choice).
    p["dtype_build_scalar"] = (
        _Pickle()
        .glob("numpy._core.multiarray", "scalar")
        .dtype("O8", (3, "|", None, None, None, -1, -1, 0))
        .data(b"\x41" * 8)
        .raw(b"\x86R")
        .bytes()
    )
    # the same with a plain float dtype whose state sets flags it does not have
    p["dtype_flags_state"] = (
        _Pickle()
        .glob("numpy._core.multiarray", "scalar")
        .dtype("f8", (3, "<", None, None, None, -1, -1, 63))
        .data(b"\x41" * 8)
        .raw(b"\x86R")
        .bytes()
    )
    # a structured dtype for scalar (void kind)
    p["structured_scalar"] = (
        _Pickle()
        .glob("numpy._core.multiarray", "scalar")
        .dtype("V8", (3, "|", None, None, None, 8, 1, 16))
        .data(b"\x00" * 8)
        .raw(b"\x86R")
        .bytes()
    )
    # F1: a 200,000-deep tuple as a dict key: CPython hashes it recursively in C (segfault)
    p["deep_tuple_key"] = _Pickle().raw(b"}" + b")" + b"\x85" * 200_000 + b"Ns").bytes()
    # plain code execution attempts
    p["os_system"] = _Pickle().glob("os", "system").text("echo PWNED").raw(b"\x85R").bytes()
    p["eval_stack_global"] = (
        _Pickle()
        .text("builtins")
        .text("eval")
        .raw(b"\x93")
        .text("__import__('os').system('echo PWNED')")
        .raw(b"\x85R")
        .bytes()
    )
    # F7: tiny pickles asking for gigabytes
    p["bytearray_size"] = _Pickle().glob("builtins", "bytearray").int(1 << 30).raw(b"\x85R").bytes()
    p["ndarray_new"] = (
        _Pickle().glob("numpy", "ndarray").raw(b"(").int(1 << 30).int(64).raw(b"t\x85R").bytes()
    )
    p["reconstruct_huge_shape"] = (
        _Pickle()
        .glob("numpy._core.multiarray", "_reconstruct")
        .glob("numpy", "ndarray")
        .raw(b"K\x00\x85")
        .data(b"b")
        .raw(b"\x87R(K\x01")
        .int(1 << 30)
        .int(1 << 10)
        .raw(b"\x86")
        .dtype("f8", _PLAIN_STATE)
        .raw(b"\x89")
        .data(b"\x00" * 8)
        .raw(b"tb")
        .bytes()
    )
    dag = _Pickle().raw(b"]" + b"G" + struct.pack(">d", 1.0) + b"a")  # [1.0]
    for _ in range(60):  # each level holds the previous one twice: 2**60 floats expanded
        dag.raw(b"q\x000]h\x00ah\x00a")
    p["shared_reference_bomb"] = dag.bytes()
    p["self_reference"] = _Pickle().raw(b"]q\x00h\x00a").bytes()
    p["frombuffer_object"] = (
        _Pickle()
        .glob("numpy._core.numeric", "_frombuffer")
        .raw(b"(")
        .data(b"\x41" * 8)
        .dtype("O8", (3, "|", None, None, None, -1, -1, 63))
        .raw(b"K\x01\x85")
        .text("C")
        .raw(b"tR")
        .bytes()
    )
    p["persistent_id"] = _Pickle().text("x").raw(b"Q").bytes()
    p["newobj"] = _Pickle().glob("builtins", "set").raw(b")\x81").bytes()
    p["codecs_zlib"] = (
        _Pickle().glob("_codecs", "encode").text("x").text("zlib").raw(b"\x86R").bytes()
    )
    p["build_on_list"] = _Pickle().raw(b"]}b").bytes()
    # the scanner's own memory: a flood of stack values, a flood of memo entries
    p["stack_flood"] = _Pickle().raw(b"N" * 1_100_000 + b"0" * 1_099_999).bytes()
    p["memo_flood"] = _Pickle().raw(b"N\x940" * 1_100_000 + b"N").bytes()
    p["truncated"] = _Pickle().raw(b"]q\x00(X\xff\x00\x00\x00ab").bytes()[:-1]
    return p


def write_pickles(root: Path) -> dict[str, Path]:
    """Every payload as `root/full_shape_<name>.pkl`."""
    root.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, data in pickle_payloads().items():
        path = root / f"full_shape_{name}.pkl"
        path.write_bytes(data)
        out[name] = path
    return out


# --- HDF5 ----------------------------------------------------------------------------------------


def _valid_arrays(s: int = 3, n: int = 32) -> dict:
    rng = np.random.default_rng(0)
    return {
        "coords": rng.normal(size=(s, n, 3)).astype(np.float32),
        "labels": rng.uniform(size=(s, n, NUM_AFFORDANCES)).astype(np.float32),
        "shape_id": [f"s{i}" for i in range(s)],
        "category": ["Chair"] * s,
    }


def write_valid_h5(path: Path, s: int = 3, n: int = 32) -> Path:
    from xpoint.data.h5 import write_dataset

    a = _valid_arrays(s, n)
    return write_dataset(
        path, a["coords"], a["labels"], a["shape_id"], a["category"], overwrite=True
    )


def _replace(path: Path, name: str, make) -> Path:
    """Rewrite `path` with dataset `name` replaced by what `make(f, name)` creates."""
    import h5py

    with h5py.File(path, "a") as f:
        del f[name]
        make(f, name)
    return path


def write_h5_attacks(root: Path) -> dict[str, Path]:
    """name -> an xpoint `.h5` that reads data from outside itself or declares absurd sizes."""
    import h5py

    root.mkdir(parents=True, exist_ok=True)
    s, n = 3, 32
    secret_h5 = root / "other" / "secret.h5"
    secret_h5.parent.mkdir(exist_ok=True)
    with h5py.File(secret_h5, "w") as f:
        f["coords"] = np.full((s, n, 3), 7.0, dtype=np.float32)
        f["passwd"] = np.array([SECRET.encode()] * s)
    secret_raw = root / "other" / "secret.raw"
    secret_raw.write_bytes((SECRET.encode() * 1000)[: s * n * 3 * 4])
    out: dict[str, Path] = {}

    def fresh(name: str) -> Path:
        return write_valid_h5(root / f"{name}.h5", s, n)

    out["external_link_abs"] = _replace(
        fresh("external_link_abs"),
        "coords",
        lambda f, k: f.__setitem__(k, h5py.ExternalLink(str(secret_h5.resolve()), "/coords")),
    )
    out["external_link_rel"] = _replace(
        fresh("external_link_rel"),
        "shape_id",
        lambda f, k: f.__setitem__(k, h5py.ExternalLink("other/secret.h5", "/passwd")),
    )

    def soft_to_external(f, k):
        f["hidden"] = h5py.ExternalLink(str(secret_h5.resolve()), "/coords")
        f[k] = h5py.SoftLink("/hidden")

    out["soft_link_out"] = _replace(fresh("soft_link_out"), "coords", soft_to_external)

    def virtual(f, k):
        layout = h5py.VirtualLayout(shape=(s, n, 3), dtype=np.float32)
        layout[:] = h5py.VirtualSource(str(secret_h5.resolve()), "coords", shape=(s, n, 3))
        f.create_virtual_dataset(k, layout)

    out["virtual_dataset"] = _replace(fresh("virtual_dataset"), "coords", virtual)
    out["external_raw"] = _replace(
        fresh("external_raw"),
        "coords",
        lambda f, k: f.create_dataset(
            k, shape=(s, n, 3), dtype=np.float32, external=[(str(secret_raw), 0, s * n * 12)]
        ),
    )

    def huge(f: h5py.File, big: int) -> None:  # `big` shapes declared, none stored
        for key in ("coords", "labels", "shape_id", "category"):
            del f[key]
        f.create_dataset("coords", (big, n, 3), maxshape=(None, n, 3), chunks=(1, n, 3), dtype="f4")
        f.create_dataset(
            "labels", (big, n, NUM_AFFORDANCES), maxshape=(None, n, NUM_AFFORDANCES),
            chunks=(1, n, NUM_AFFORDANCES), dtype="f4",
        )  # fmt: skip
        strings = h5py.string_dtype()
        f.create_dataset("shape_id", (big,), maxshape=(None,), chunks=(1024,), dtype=strings)
        f.create_dataset("category", (big,), maxshape=(None,), chunks=(1024,), dtype=strings)

    for name, big in (("huge_declaration", 1 << 40), ("unstored_shapes", 10_000_000)):
        path = fresh(name)
        with h5py.File(path, "a") as f:
            huge(f, big)
        out[name] = path
    path = fresh("huge_chunks")
    with h5py.File(path, "a") as f:
        del f["labels"]
        f.create_dataset(
            "labels", (s, n, NUM_AFFORDANCES), chunks=(100_000, n, NUM_AFFORDANCES), dtype="f4",
            compression="gzip", maxshape=(None, n, NUM_AFFORDANCES),
        )  # fmt: skip
    out["huge_chunks"] = path
    for name, key, index, value in (
        ("nan_labels", "labels", (1, 3, 2), np.nan),
        ("labels_out_of_range", "labels", (0, 0, 0), 2.5),
        ("nan_coords", "coords", (2, 5, 1), np.nan),
        ("huge_coords", "coords", (0, 1, 0), 1e20),
    ):
        path = fresh(name)
        with h5py.File(path, "a") as f:
            ds = f[key]
            arr = ds[...]
            arr[index] = value
            ds[...] = arr
        out[name] = path
    return out


# --- YAML, special files, shape files ------------------------------------------------------------


def write_yaml_bomb(path: Path) -> Path:
    """The "billion laughs": 9 levels of 9 aliases (about 390 bytes, 387 million strings)."""
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        refs = ",".join([f"*a{i - 1}"] * 9)
        lines.append(f"a{i}: &a{i} [{refs}]")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_yaml_deep(path: Path, depth: int = 5000) -> Path:
    path.write_text("train: " + "[" * depth + "]" * depth + "\n")
    return path


def write_yaml_huge_value(path: Path) -> Path:
    path.write_text("train:\n  epochs: " + "x" * 200_000 + "\n")
    return path


def make_fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def write_points(path: Path, points: np.ndarray) -> Path:
    np.savetxt(path, points)
    return path


_PLY_HEADER = (
    "ply\nformat {fmt} 1.0\nelement vertex {n}\n"
    "property float x\nproperty float y\nproperty float z\nend_header\n"
)


def write_truncated_ply(path: Path) -> Path:
    """A binary PLY declaring a million vertices with 4 bytes of data (open3d returned a million
    invented points)."""
    path.write_bytes(
        _PLY_HEADER.format(fmt="binary_little_endian", n=1_000_000).encode() + b"\0" * 4
    )
    return path


def write_malformed_ascii_ply(path: Path) -> Path:
    """An ASCII PLY whose rows are short or not numbers (RPly printed several lines to stderr)."""
    path.write_text(_PLY_HEADER.format(fmt="ascii", n=20) + "1 2 3\n4 5\nabc\n" + "0 0 0\n" * 17)
    return path


def write_gltf_attacks(root: Path) -> dict[str, Path]:
    """glTF files whose buffer is another file: absolute, `../`, a symlink beside it. trimesh
    read the other file's bytes as vertex positions."""
    import json

    root.mkdir(parents=True, exist_ok=True)
    secret = root.parent / "gltf_secret.bin"
    secret.write_bytes((SECRET * 4).encode()[:36])
    (root / "link.bin").symlink_to(secret)
    out = {}
    for name, uri in (("abs", str(secret)), ("rel", "../gltf_secret.bin"), ("link", "link.bin")):
        doc = {
            "asset": {"version": "2.0"},
            "buffers": [{"uri": uri, "byteLength": 36}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}],
            "nodes": [{"mesh": 0}],
            "scenes": [{"nodes": [0]}],
            "scene": 0,
        }
        path = root / f"gltf_{name}.gltf"
        path.write_text(json.dumps(doc))
        out[name] = path
    return out


def write_deep_checkpoint(path: Path, like: Path) -> Path:
    """A torch zip checkpoint whose `data.pkl` is a dict keyed by a 200,000-deep tuple:
    `torch.load(weights_only=True)` segfaulted on it (CPython hashes the key recursively)."""
    import zipfile

    payload = _Pickle().raw(b"}" + b")" + b"\x85" * 200_000 + b"Ns").bytes()
    with zipfile.ZipFile(like) as src, zipfile.ZipFile(path, "w") as out:
        for name in src.namelist():
            out.writestr(name, payload if name.endswith("data.pkl") else src.read(name))
    return path
