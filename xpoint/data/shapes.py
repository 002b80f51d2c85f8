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
"""

from __future__ import annotations

import os
import re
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

    Raises:
        DataError: missing file, unsupported extension, unreadable or mislabelled file, wrong
            array shape, empty cloud.
    """
    path, hash_index = split_h5_index(path)
    if hash_index is not None:
        if index is not None and index != hash_index:
            raise DataError(f"{path}: index {index} given, but the path selects #{hash_index}")
        index = hash_index
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a shape file")
    if not path.exists():
        raise DataError(f"{path}: no such file")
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
        shape = LoadedShape(_xyz(_load_text(path), path), path, ext[1:])
    elif ext == ".pcd" or (ext == ".ply" and not _ply_has_faces(path)):
        shape = _load_open3d_cloud(path)
    elif ext in (".h5", ".hdf5"):
        shape = _load_h5(path, 0 if index is None else index)
    else:
        shape = _load_mesh(path, mesh_samples, seed)
    if shape.points.shape[0] == 0:
        raise DataError(f"{path}: holds no points")
    if up != "y":
        from xpoint.data.orient import orient_points

        shape.points = orient_points(shape.points, up)
        if shape.vertices is not None:
            shape.vertices = orient_points(shape.vertices, up)
    return shape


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


def _ply_has_faces(path: Path) -> bool:
    """Read the PLY header: does it declare a non-empty `face` element?"""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise DataError(f"{path}: not a PLY file (no 'ply' magic line)")
        for _ in range(10000):
            line = f.readline()
            if not line:
                break
            words = line.split()
            if words[:1] == [b"end_header"]:
                return False
            if len(words) == 3 and words[0] == b"element" and words[1] == b"face":
                try:
                    if int(words[2]) > 0:
                        return True
                except ValueError:
                    raise DataError(f"{path}: malformed PLY header line {line!r}") from None
    raise DataError(f"{path}: malformed PLY header (no end_header)")


def _load_open3d_cloud(path: Path) -> LoadedShape:
    import open3d as o3d

    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        cloud = o3d.io.read_point_cloud(str(path), format="auto")
    finally:
        o3d.utility.set_verbosity_level(level)
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise DataError(f"{path}: open3d read no points (empty or not a valid {path.suffix} file)")
    return LoadedShape(points.reshape(-1, 3), path, path.suffix[1:].lower())


def _load_mesh(path: Path, mesh_samples: int, seed: int) -> LoadedShape:
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False)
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


def _load_h5(path: Path, index: int) -> LoadedShape:
    from xpoint.data.h5 import open_checked

    with open_checked(path) as f:
        s = f["coords"].shape[0]
        if not -s <= index < s:
            raise DataError(f"{path}: shape index {index} out of range (the file holds {s})")
        index %= s
        points = np.asarray(f["coords"][index], dtype=np.float32)
        labels = np.asarray(f["labels"][index], dtype=np.float32)
        part_id = np.asarray(f["part_id"][index], dtype=np.int64) if "part_id" in f else None
        shape_id = str(f["shape_id"].asstr()[index])
        category = str(f["category"].asstr()[index])
    return LoadedShape(
        points, path, "h5", labels=labels, part_id=part_id, category=category, shape_id=shape_id
    )
