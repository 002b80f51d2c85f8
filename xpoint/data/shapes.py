"""`load_shape(path)`: one shape from a point-cloud, mesh or xpoint `.h5` file.

Formats (by extension, case-insensitive):

- `.npy`: an (M, 3) or (M, >=3) array, first three columns xyz.
- `.npz`: key `points`, `coords` or `xyz`, else the only array; optional `labels` (M, 18) and
  `part_id` (M,) are kept.
- `.txt` `.xyz` `.pts` `.csv`: rows of >= 3 numbers separated by whitespace, commas or
  semicolons; non-numeric header lines before the data and `#` comments are skipped.
- `.ply` without faces, `.pcd`: point clouds, read with open3d.
- `.ply` with faces, `.obj` `.off` `.stl` `.glb` `.gltf`: meshes, read with trimesh;
  `mesh_samples` points are sampled uniformly by area over the surface (seeded). An `.obj`
  holding only vertices is read as a point cloud.
- `.h5` `.hdf5`: shape `index` (default 0) of an xpoint dataset with its labels, part ids,
  shape id and category. `"file.h5#12"` selects shape 12 (a `#` suffix, since `:` clashes with
  Windows drive letters).

NumPy files are always read with `allow_pickle=False`. Every refusal is a `DataError` that
names the file and says why.

Untrusted-input bounds: only regular files are opened (a FIFO would block, `/dev/zero` never
ends); text point files larger than `MAX_TEXT_BYTES` and `.npz` members that expand beyond
`MAX_ARRAY_BYTES` are refused before they are read; finite coordinates beyond
`xpoint.data.h5.MAX_ABS_COORD` in magnitude are refused (non-finite points are kept here and
dropped by `preprocess`; a cloud with no finite point is refused).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.affordances import NUM_AFFORDANCES
from xpoint.errors import DataError

POINT_CLOUD_EXTENSIONS = (".npy", ".npz", ".txt", ".xyz", ".pts", ".csv", ".pcd")
MESH_EXTENSIONS = (".obj", ".off", ".stl", ".glb", ".gltf")
SUPPORTED_EXTENSIONS = POINT_CLOUD_EXTENSIONS + (".ply",) + MESH_EXTENSIONS + (".h5", ".hdf5")
"""Every extension `load_shape` reads."""

MAX_TEXT_BYTES = 256 << 20
"""Largest text point file read (about 8 million xyz rows)."""

MAX_ARRAY_BYTES = 2 << 30
"""Largest uncompressed array read from an `.npz` archive."""

_H5_INDEX = re.compile(r"^(?P<file>.+\.(?:h5|hdf5))#(?P<index>-?\d+)$", re.IGNORECASE)
_NPZ_KEYS = ("points", "coords", "xyz")


@dataclass
class LoadedShape:
    """One shape as loaded from a file.

    Attributes:
        points: (M, 3) float coordinates, as stored (not normalised; may hold non-finite values,
            which `preprocess` drops).
        path: the file.
        format: the extension without the dot (`"ply"`, `"h5"`, ...).
        labels: (M, 18) scores when the file carries them (`.h5`, `.npz`), else None.
        part_id: (M,) int64 when the file carries them, else None.
        category, shape_id: when the file carries them (`.h5`), else None.
        vertices, faces: the mesh, for mesh files (points were sampled from it), else None.
        face_index: (M,) the face each sampled point lies on, for mesh files.
    """

    points: np.ndarray
    path: Path
    format: str
    labels: np.ndarray | None = None
    part_id: np.ndarray | None = None
    category: str | None = None
    shape_id: str | None = None
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    face_index: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        """Whether the points were sampled from a mesh surface."""
        return self.faces is not None

    @property
    def num_points(self) -> int:
        """M."""
        return int(self.points.shape[0])


def split_h5_index(path: str | os.PathLike[str]) -> tuple[Path, int | None]:
    """Split `"data/val.h5#12"` into `(Path("data/val.h5"), 12)`; other paths give `(path, None)`.

    A file whose real name contains `#` wins over the syntax.
    """
    text = os.fspath(path)
    match = _H5_INDEX.match(text)
    if match and not Path(text).exists():
        return Path(match["file"]), int(match["index"])
    return Path(text), None


def load_shape(
    path: str | os.PathLike[str],
    index: int | None = None,
    mesh_samples: int = 10000,
    seed: int = 0,
    up: str = "y",
    splits: OpenSplits | None = None,
) -> LoadedShape:
    """Load one shape (see the module docstring for the formats).

    Args:
        path: the file; for `.h5`, `"file.h5#INDEX"` selects a shape.
        index: the shape of an `.h5` file (default 0, or the `#INDEX` of `path`); refused for
            other formats.
        mesh_samples: points sampled from a mesh surface.
        seed: seeds the surface sampling.
        up: the file's up axis ("y", "-y", "z", "-z", "x", "-x"); points and vertices are
            turned so that it becomes +y, the models' convention (`xpoint.data.orient`).
        splits: `.h5` files kept open between calls (`OpenSplits`; None: opened and checked
            for this shape alone).

    Raises:
        DataError: missing file, unsupported extension, unreadable or mislabelled file, wrong
            array shape, empty cloud.
    """
    path, hash_index = split_h5_index(path)
    if hash_index is not None:
        if index is not None and index != hash_index:
            raise DataError(f"{path}: index {index} given, but the path selects #{hash_index}")
        index = hash_index
    from xpoint.io import require_regular_file

    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a shape file")
    size = require_regular_file(path, "a shape file").st_size
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise DataError(
            f"{path}: unsupported extension {ext or '(none)'!r}; supported: "
            f"{' '.join(SUPPORTED_EXTENSIONS)}"
        )
    if index is not None and ext not in (".h5", ".hdf5"):
        raise DataError(f"{path}: an index only selects a shape of an .h5 file")
    if mesh_samples < 1:
        raise ValueError(f"mesh_samples must be >= 1, got {mesh_samples}")
    if ext == ".npy":
        shape = _load_npy(path)
    elif ext == ".npz":
        shape = _load_npz(path)
    elif ext in (".txt", ".xyz", ".pts", ".csv"):
        if size > MAX_TEXT_BYTES:
            raise DataError(
                f"{path}: a {size >> 20} MiB text file; refused (text point files are read up "
                f"to {MAX_TEXT_BYTES >> 20} MiB; save large clouds as .npy or .ply)"
            )
        shape = LoadedShape(_xyz(_load_text(path), path), path, ext[1:])
    elif ext == ".pcd" or (ext == ".ply" and not _ply_has_faces(path)):
        shape = _load_open3d_cloud(path)
    elif ext in (".h5", ".hdf5"):
        shape = _load_h5(path, 0 if index is None else index, splits)
    else:
        shape = _load_mesh(path, mesh_samples, seed)
    if shape.points.shape[0] == 0:
        raise DataError(f"{path}: holds no points")
    _check_magnitudes(shape.points, path)
    if up != "y":
        from xpoint.data.orient import orient_points

        shape.points = orient_points(shape.points, up)
        if shape.vertices is not None:
            shape.vertices = orient_points(shape.vertices, up)
    return shape


def _check_magnitudes(points: np.ndarray, path: Path) -> None:
    """Refuse a cloud without finite points or with finite coordinates beyond `MAX_ABS_COORD`."""
    from xpoint.data.h5 import MAX_ABS_COORD

    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise DataError(f"{path}: none of its {points.shape[0]} points has finite coordinates")
    biggest = float(np.abs(points[finite]).max())
    if biggest > MAX_ABS_COORD:
        raise DataError(
            f"{path}: coordinates up to {biggest:.3g} in magnitude; refused (at most "
            f"{MAX_ABS_COORD:g}; rescale the cloud)"
        )


# --- arrays -------------------------------------------------------------------------------------


def _xyz(arr: np.ndarray, path: Path, what: str = "array") -> np.ndarray:
    """The first three columns of an (M, >=3) real array, as float64 (float32 kept)."""
    if arr.dtype == object:
        raise DataError(f"{path}: holds an object {what}; only numeric arrays are read")
    if arr.dtype.kind not in "fiu":
        raise DataError(f"{path}: {what} has dtype {arr.dtype}; expected real numbers")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(
            f"{path}: {what} has shape {arr.shape}; expected (M, 3) or (M, >=3) with xyz first"
        )
    dtype = np.float32 if arr.dtype == np.float32 else np.float64
    return np.ascontiguousarray(arr[:, :3], dtype=dtype)


def _np_load(path: Path) -> Any:
    """`np.load(allow_pickle=False)` after checking the magic bytes (NumPy would otherwise
    report any non-NumPy file as pickled data)."""
    with open(path, "rb") as f:
        head = f.read(6)
    if head == b"\x93NUMPY":
        kind = ".npy array"
    elif head[:4] == b"PK\x03\x04":
        kind = ".npz archive"
    elif head[:1] == b"\x80":
        raise DataError(
            f"{path}: holds a Python pickle, which is never loaded; save a numeric "
            f"array with np.save / np.savez"
        )
    else:
        raise DataError(f"{path}: not a valid {path.suffix} file (no NumPy or zip magic bytes)")
    if kind == ".npy array":
        with open(path, "rb") as f:
            _check_npy_header(f, path.stat().st_size, path, "the array")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise DataError(
                f"{path}: holds pickled (object) data, which is never loaded; save a numeric array"
            ) from None
        raise DataError(f"{path}: not a valid {kind} ({exc})") from None
    except (OSError, EOFError) as exc:
        raise DataError(f"{path}: not a valid {kind} ({exc})") from None


def _check_npy_header(fp: Any, available: int, path: Path, what: str) -> None:
    """Refuse a `.npy` header whose shape needs more bytes than the file (or zip member) holds,
    before NumPy allocates the array."""
    from numpy.lib import format as npformat

    try:
        version = npformat.read_magic(fp)
        read = (
            npformat.read_array_header_1_0 if version == (1, 0) else npformat.read_array_header_2_0
        )
        shape, _fortran, dtype = read(fp)
    except (ValueError, OSError, EOFError, SyntaxError):
        return  # a malformed header: np.load reports it
    count = 1
    for d in shape:
        count *= int(d)
    need = count * dtype.itemsize
    if need > available:
        raise DataError(
            f"{path}: {what} declares shape {tuple(shape)} {dtype} ({need} bytes) but the file "
            f"holds {available}; refused"
        )


def _load_npy(path: Path) -> LoadedShape:
    arr = _np_load(path)
    if not isinstance(arr, np.ndarray):  # an .npz archive renamed to .npy
        arr.close()
        raise DataError(f"{path}: is a .npz archive, not a .npy array; rename it to .npz")
    return LoadedShape(_xyz(arr, path), path, "npy")


def _load_npz(path: Path) -> LoadedShape:
    archive = _np_load(path)
    if isinstance(archive, np.ndarray):
        raise DataError(f"{path}: is a .npy array, not a .npz archive; rename it to .npy")
    with archive:
        keys = list(archive.files)
        key = next((k for k in _NPZ_KEYS if k in keys), None)
        if key is None:
            if len(keys) != 1:
                raise DataError(
                    f"{path}: no array named {', '.join(_NPZ_KEYS)} among {keys or 'no arrays'}"
                )
            key = keys[0]
        for k in (key, "labels", "part_id"):
            member = (
                archive.zip.getinfo(f"{k}.npy") if f"{k}.npy" in archive.zip.namelist() else None
            )
            if member is not None and member.file_size > MAX_ARRAY_BYTES:
                raise DataError(
                    f"{path}: array {k!r} expands to {member.file_size >> 20} MiB; refused "
                    f"(at most {MAX_ARRAY_BYTES >> 20} MiB)"
                )
            if member is not None:
                with archive.zip.open(member) as fp:
                    _check_npy_header(fp, member.file_size, path, f"array {k!r}")
        try:
            arrays = {k: archive[k] for k in (key, "labels", "part_id") if k in keys}
        except ValueError:
            raise DataError(f"{path}: holds pickled (object) data, which is never loaded") from None
    points = _xyz(arrays[key], path, f"array {key!r}")
    m = points.shape[0]
    labels = arrays.get("labels") if key != "labels" else None
    if labels is not None and (labels.shape != (m, NUM_AFFORDANCES) or labels.dtype.kind != "f"):
        raise DataError(
            f"{path}: 'labels' has shape {labels.shape}, expected ({m}, {NUM_AFFORDANCES}) floats"
        )
    part_id = arrays.get("part_id") if key != "part_id" else None
    if part_id is not None:
        if part_id.shape != (m,) or part_id.dtype.kind not in "iu":
            raise DataError(f"{path}: 'part_id' has shape {part_id.shape}, expected ({m},) ints")
        part_id = part_id.astype(np.int64)
    return LoadedShape(points, path, "npz", labels=labels, part_id=part_id)


def _load_text(path: Path) -> np.ndarray:
    """Rows of >= 3 numbers; skip leading non-numeric lines and `#` comments."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file (it is not UTF-8)") from None
    rows: list[list[float]] = []
    width = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in re.split(r"[,\s;]+", line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows:
                continue  # a header line before the data
            raise DataError(f"{path}: line {lineno}: not numeric: {raw.strip()[:60]!r}") from None
        if width is None:
            width = len(values)
            if width < 3:
                raise DataError(f"{path}: line {lineno}: {width} columns; need at least 3 (xyz)")
        elif len(values) != width:
            raise DataError(f"{path}: line {lineno}: {len(values)} columns, earlier rows {width}")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: holds no points (no numeric rows)")
    return np.asarray(rows, dtype=np.float64)


# --- open3d / trimesh ---------------------------------------------------------------------------


_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip
_MAX_PLY_ELEMENTS = 100_000_000


def _ply_has_faces(path: Path) -> bool:
    """Read the PLY header: does it declare a non-empty `face` element? Refuse a header whose
    element counts need more data than the file holds (open3d would invent the missing points)."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise DataError(f"{path}: not a PLY file (no 'ply' magic line)")
        fmt = b""
        elements: list[list[Any]] = []  # [name, count, minimal bytes a row]
        for _ in range(10000):
            line = f.readline()
            if not line:
                break
            words = line.split()
            if words[:1] == [b"end_header"]:
                _check_ply_sizes(path, fmt, elements, f.tell())
                return any(name == b"face" and count > 0 for name, count, _ in elements)
            if words[:1] == [b"format"] and len(words) >= 2:
                fmt = words[1]
            elif len(words) == 3 and words[0] == b"element":
                try:
                    count = int(words[2])
                except ValueError:
                    raise DataError(f"{path}: malformed PLY header line {line[:80]!r}") from None
                if not 0 <= count <= _MAX_PLY_ELEMENTS:
                    raise DataError(f"{path}: PLY header declares {count} {words[1].decode()}s")
                elements.append([words[1], count, 0])
            elif words[:1] == [b"property"] and elements and len(words) >= 3:
                kind = words[2] if words[1] == b"list" else words[1]  # a list: its count type
                elements[-1][2] += _PLY_SIZES.get(kind.decode("ascii", "replace"), 1)
    raise DataError(f"{path}: malformed PLY header (no end_header)")


def _check_ply_sizes(path: Path, fmt: bytes, elements: list, header_bytes: int) -> None:
    """Refuse element counts that the data after the header cannot hold."""
    data_bytes = path.stat().st_size - header_bytes
    if fmt.startswith(b"binary"):
        need = sum(count * row for _, count, row in elements)
    else:  # ascii: one line a row at least two bytes ("0\n")
        need = 2 * sum(count for _, count, _ in elements)
    if need > data_bytes:
        declared = ", ".join(
            f"{count} {name.decode('ascii', 'replace')!r} elements" for name, count, _ in elements
        )
        raise DataError(
            f"{path}: PLY header declares {declared}, which needs at least {need} bytes, but "
            f"the file holds {data_bytes} after the header (truncated or malformed)"
        )


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Collect what C libraries write to file descriptor 2 inside the block (the list is filled
    when the block ends), so their multi-line messages become one `DataError`."""
    import tempfile

    lines: list[str] = []
    with _STDERR_LOCK:
        sys.stderr.flush()
        saved = os.dup(2)
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield lines
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                sink.seek(0)
                lines.extend(sink.read(1 << 16).decode("utf-8", "replace").splitlines())


_STDERR_LOCK = threading.Lock()


def _load_open3d_cloud(path: Path) -> LoadedShape:
    import open3d as o3d

    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        with _captured_stderr() as messages:  # RPly / open3d print parse errors to fd 2
            # a str: open3d's stubs say PathLike, but older releases (>= 0.17) take str only
            cloud = o3d.io.read_point_cloud(str(path), format="auto")  # type: ignore[arg-type]
    finally:
        o3d.utility.set_verbosity_level(level)
    errors = [line.strip() for line in messages if line.strip().startswith(("RPly", "[Open3D"))]
    others = [line for line in messages if line.strip() and line.strip() not in errors]
    if others:  # not ours (another thread wrote meanwhile): pass it on
        print("\n".join(others), file=sys.stderr)
    if errors:
        raise DataError(f"{path}: not a valid {path.suffix} file ({errors[0][:160]})")
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise DataError(f"{path}: open3d read no points (empty or not a valid {path.suffix} file)")
    return LoadedShape(points.reshape(-1, 3), path, path.suffix[1:].lower())


def _gltf_json(path: Path) -> Any:
    """The JSON part of a `.gltf` file or of a `.glb` container (None when unreadable)."""
    import json
    import struct

    with open(path, "rb") as f:
        if path.suffix.lower() == ".glb":
            head = f.read(20)
            if len(head) < 20 or head[:4] != b"glTF" or head[16:20] != b"JSON":
                return None
            (length,) = struct.unpack("<I", head[12:16])
            raw = f.read(min(length, MAX_TEXT_BYTES))
        else:
            raw = f.read(MAX_TEXT_BYTES)
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None


def _check_gltf_references(path: Path) -> None:
    """Refuse a glTF whose buffers or images are read from other files than plain regular files
    beside it (an absolute or `../` URI, or a symlink, would pull another file's bytes into the
    points, as HDF5 external links would)."""
    doc = _gltf_json(path)
    if not isinstance(doc, dict):
        return  # trimesh reports it
    for kind in ("buffers", "images"):
        for i, entry in enumerate(doc.get(kind) or []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            name = uri.split("?")[0]
            companion = path.parent / name
            if (
                "/" in name
                or "\\" in name
                or ":" in name
                or name.startswith(".")
                or companion.is_symlink()
                or not companion.is_file()
            ):
                raise DataError(
                    f"{path}: {kind[:-1]} {i} refers to {uri[:80]!r}; refused: only data: URIs "
                    f"and plain files beside the glTF are read"
                )


def _load_mesh(path: Path, mesh_samples: int, seed: int) -> LoadedShape:
    import trimesh

    if path.suffix.lower() in (".gltf", ".glb"):
        _check_gltf_references(path)

    try:
        loaded: Any = trimesh.load(str(path), process=False)  # a Trimesh, Scene or PointCloud
    except Exception as exc:  # trimesh raises many kinds on malformed files
        raise DataError(f"{path}: cannot read as a mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else None
    if isinstance(loaded, trimesh.PointCloud):
        points = np.asarray(loaded.vertices, dtype=np.float64)
        return LoadedShape(points, path, path.suffix[1:].lower())
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise DataError(f"{path}: holds no mesh faces to sample points from")
    area = float(loaded.area)
    if not np.isfinite(area) or area <= 0:
        raise DataError(f"{path}: mesh has zero surface area")
    points, face_index = trimesh.sample.sample_surface(loaded, mesh_samples, seed=seed)
    return LoadedShape(
        np.asarray(points, dtype=np.float64),
        path,
        path.suffix[1:].lower(),
        vertices=np.asarray(loaded.vertices, dtype=np.float64),
        faces=np.asarray(loaded.faces, dtype=np.int64),
        face_index=np.asarray(face_index, dtype=np.int64),
    )


class OpenSplits:
    """`.h5` splits kept open between `load_shape(..., splits=...)` calls, each opened and
    checked (`xpoint.data.h5.open_checked`) once, for reading many shapes of a split: a report
    reads its shapes this way on its read-ahead thread. For one thread; close it (or use it in a
    `with` block) when done."""

    def __init__(self) -> None:
        self._files: dict[str, Any] = {}

    def file(self, path: Path) -> Any:
        """The open, checked `h5py.File` of `path`."""
        key = os.fspath(path)
        if key not in self._files:
            from xpoint.data.h5 import open_checked

            self._files[key] = open_checked(path)
        return self._files[key]

    def close(self) -> None:
        files, self._files = list(self._files.values()), {}
        for f in files:
            f.close()

    def __enter__(self) -> OpenSplits:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _load_h5(path: Path, index: int, splits: OpenSplits | None = None) -> LoadedShape:
    if splits is not None:
        return _read_h5(splits.file(path), path, index)
    from xpoint.data.h5 import open_checked

    with open_checked(path) as f:
        return _read_h5(f, path, index)


def _read_h5(f: Any, path: Path, index: int) -> LoadedShape:
    """Shape `index` of the checked, open split `f` (`xpoint.data.h5.open_checked`)."""
    from xpoint.data.h5 import check_values

    s = f["coords"].shape[0]
    if not -s <= index < s:
        raise DataError(f"{path}: shape index {index} out of range (the file holds {s})")
    index %= s
    points = np.asarray(f["coords"][index], dtype=np.float32)
    labels = np.asarray(f["labels"][index], dtype=np.float32)
    part_id = np.asarray(f["part_id"][index], dtype=np.int64) if "part_id" in f else None
    shape_id = str(f["shape_id"].asstr()[index])
    category = str(f["category"].asstr()[index])
    check_values(path, points[None], labels[None], [shape_id], [index])
    return LoadedShape(
        points, path, "h5", labels=labels, part_id=part_id, category=category, shape_id=shape_id
    )
