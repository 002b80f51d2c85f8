"""The xpoint HDF5 dataset format (a public contract), its writer and its readers.

One file per split. Datasets (S shapes of N points, A = 18 affordances):

| name       | dtype               | shape      | meaning                                          |
|------------|---------------------|------------|--------------------------------------------------|
| `coords`   | float32             | (S, N, 3)  | coordinates as given (no normalisation baked in) |
| `labels`   | float32             | (S, N, 18) | soft scores in [0, 1], canonical affordance order|
| `shape_id` | UTF-8 string        | (S,)       | the shape's id                                   |
| `category` | UTF-8 string        | (S,)       | the object category (`semantic class`)           |
| `part_id`  | int32 (optional)    | (S, N)     | part index per point, -1 where unknown           |

Root attributes: `format = "xpoint.dataset"`, `format_version = 1`, `affordances` (the 18 names
in column order, `xpoint.affordances.AFFORDANCES`), `num_points` (N) and `provenance`, a JSON
string with at least `source`, `generator`, `seed`, `created`, `versions`.

Each shape is one chunk (`coords` chunk (1, N, 3), ...), so reading one shape touches one chunk
per dataset. Compression is LZF by default (`compression="none"` and `"gzip"` are also accepted).

**Files are untrusted input and stay inside themselves.** `open_checked`, which every reader goes
through (`ShapeDataset`, `read_split`, `load_shape("x.h5#i")`, `dataset_info`, the reports),
refuses before reading any data: a dataset reached through an external link or through a soft
link that does not end at a dataset of the file's root, virtual datasets (VDS) and datasets with
external raw storage (each would pull bytes from other files, e.g. `/etc/passwd`), more than
`MAX_POINTS` points a shape or `MAX_SHAPES` shapes, chunks over `MAX_CHUNK_BYTES`, and declared
shapes that the file does not store (a 7 KB file declaring 2^40 shapes), so what a reader
decompresses stays within the compression ratio of the file (at most about 1000x for gzip).
Readers then refuse non-finite coordinates and labels outside [0, 1] (`check_values`), naming
the file, the shape and the dataset.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Literal

import numpy as np

from xpoint.affordances import AFFORDANCES, NUM_AFFORDANCES, canonical_name
from xpoint.errors import DataError, UsageError

FORMAT = "xpoint.dataset"
FORMAT_VERSION = 1

MAX_POINTS = 1_000_000
"""Most points a shape of an xpoint file may have (the benchmark uses 2048)."""

MAX_SHAPES = 100_000_000
"""Most shapes an xpoint file may declare."""

MAX_CHUNK_BYTES = 64 << 20
"""Largest chunk of a dataset (the writer stores one shape a chunk: 147 KB of labels at N=2048)."""

MAX_ABS_COORD = 1e9
"""Largest coordinate magnitude read (squares stay finite in float32)."""

_LABEL_TOLERANCE = 1e-5
_MAX_PROVENANCE = 1 << 20
_DATASETS = ("coords", "labels", "shape_id", "category", "part_id")

Compression = Literal["lzf", "gzip", "none"]


def _string_dtype():
    import h5py

    return h5py.string_dtype(encoding="utf-8")


def _compression_kwargs(compression: Compression | None) -> dict[str, Any]:
    if compression in (None, "none"):
        return {}
    if compression == "lzf":
        return {"compression": "lzf"}  # byte-shuffle made LZF both larger and slower here
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    raise ValueError(f"compression must be lzf, gzip or none, got {compression!r}")


class DatasetWriter:
    """Write an xpoint HDF5 file shape batch by shape batch; nothing is left on failure.

        with DatasetWriter("train.h5", num_points=2048, provenance={"source": "synth"}) as w:
            w.add(coords, labels, shape_ids, categories)

    The file is written under a temporary name beside `path` and renamed onto `path` only when
    the block ends without an exception; otherwise the temporary file is removed.

    Args:
        path: destination `.h5` file.
        num_points: N, points per shape.
        provenance: merged into `xpoint.runtime.provenance()` (so `created` and `versions` are
            always present); should carry `source`, `generator` and `seed`.
        with_part_id: whether the file has a `part_id` dataset (then every `add` must pass one).
        overwrite: replace an existing `path`; otherwise an existing file is a `UsageError`.
        compression: `lzf` (default), `gzip` or `none`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        num_points: int,
        provenance: dict[str, Any] | None = None,
        with_part_id: bool = False,
        overwrite: bool = False,
        compression: Compression = "lzf",
    ) -> None:
        self.path = Path(path)
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        if self.path.is_dir():
            raise UsageError(f"{self.path}: is a folder; give the .h5 file to write")
        if self.path.exists() and not overwrite:
            raise UsageError(
                f"{self.path}: exists; pass overwrite=True (--overwrite) to replace it"
            )
        self.num_points = int(num_points)
        self.with_part_id = bool(with_part_id)
        self.provenance = dict(provenance or {})
        self._compression = _compression_kwargs(compression)
        self._stack: ExitStack | None = None
        self._file: Any = None
        self.count = 0

    def __enter__(self) -> DatasetWriter:
        import h5py

        from xpoint.io import atomic_path
        from xpoint.runtime import provenance

        stack = ExitStack()
        try:
            tmp = stack.enter_context(atomic_path(self.path))
            f = stack.enter_context(h5py.File(tmp, "w"))
            self._create(f, provenance(**self.provenance))
        except BaseException as exc:
            stack.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._stack, self._file = stack, f
        return self

    def _create(self, f: Any, record: dict[str, Any]) -> None:
        n, strings = self.num_points, _string_dtype()
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["affordances"] = list(AFFORDANCES)
        f.attrs["num_points"] = n
        f.attrs["provenance"] = json.dumps(record, default=str)
        kw = self._compression
        f.create_dataset(
            "coords",
            shape=(0, n, 3),
            maxshape=(None, n, 3),
            dtype=np.float32,
            chunks=(1, n, 3),
            **kw,
        )
        f.create_dataset(
            "labels",
            shape=(0, n, NUM_AFFORDANCES),
            maxshape=(None, n, NUM_AFFORDANCES),
            dtype=np.float32,
            chunks=(1, n, NUM_AFFORDANCES),
            **kw,
        )
        f.create_dataset("shape_id", shape=(0,), maxshape=(None,), dtype=strings, chunks=(1024,))
        f.create_dataset("category", shape=(0,), maxshape=(None,), dtype=strings, chunks=(1024,))
        if self.with_part_id:
            f.create_dataset(
                "part_id", shape=(0, n), maxshape=(None, n), dtype=np.int32, chunks=(1, n), **kw
            )

    def add(
        self,
        coords: np.ndarray,
        labels: np.ndarray,
        shape_id: Sequence[str] | np.ndarray,
        category: Sequence[str] | np.ndarray,
        part_id: np.ndarray | None = None,
    ) -> None:
        """Append S shapes.

        Args:
            coords: (S, N, 3) finite coordinates.
            labels: (S, N, 18) scores in [0, 1], canonical affordance order.
            shape_id: S strings.
            category: S strings.
            part_id: (S, N) integers; required when the writer has `with_part_id`, refused
                otherwise.

        Raises:
            ValueError: shapes disagree or values are out of range.
        """
        if self._file is None:
            raise RuntimeError("DatasetWriter.add called outside its `with` block")
        n = self.num_points
        coords = np.asarray(coords)
        labels = np.asarray(labels)
        if coords.ndim != 3 or coords.shape[1:] != (n, 3):
            raise ValueError(f"coords must be (S, {n}, 3), got {coords.shape}")
        s = coords.shape[0]
        if labels.shape != (s, n, NUM_AFFORDANCES):
            raise ValueError(
                f"labels must be ({s}, {n}, {NUM_AFFORDANCES}) to match coords "
                f"{coords.shape}, got {labels.shape}"
            )
        shape_id, category = [str(x) for x in shape_id], [str(x) for x in category]
        if len(shape_id) != s or len(category) != s:
            raise ValueError(
                f"need {s} shape ids and categories, got {len(shape_id)} and {len(category)}"
            )
        if not np.isfinite(coords).all():
            raise ValueError("coords contain non-finite values")
        if not (
            np.isfinite(labels).all() and labels.min(initial=0) >= 0 and labels.max(initial=0) <= 1
        ):
            raise ValueError("labels must be finite scores in [0, 1]")
        if self.with_part_id:
            if part_id is None:
                raise ValueError("this writer has with_part_id=True: pass part_id")
            part_id = np.asarray(part_id)
            if part_id.shape != (s, n) or not np.issubdtype(part_id.dtype, np.integer):
                raise ValueError(
                    f"part_id must be integers of shape ({s}, {n}), got "
                    f"{part_id.dtype} {part_id.shape}"
                )
        elif part_id is not None:
            raise ValueError("part_id given but the writer was made with with_part_id=False")
        f, start = self._file, self.count
        for name in ("coords", "labels", "shape_id", "category") + (
            ("part_id",) if self.with_part_id else ()
        ):
            f[name].resize(start + s, axis=0)
        f["coords"][start:] = coords.astype(np.float32, copy=False)
        f["labels"][start:] = labels.astype(np.float32, copy=False)
        f["shape_id"][start:] = shape_id
        f["category"][start:] = category
        if self.with_part_id:
            f["part_id"][start:] = np.asarray(part_id).astype(np.int32)
        self.count += s

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        stack, self._stack, self._file = self._stack, None, None
        if stack is not None:
            stack.__exit__(exc_type, exc, tb)


def write_dataset(
    path: str | os.PathLike[str],
    coords: np.ndarray,
    labels: np.ndarray,
    shape_id: Sequence[str] | np.ndarray,
    category: Sequence[str] | np.ndarray,
    part_id: np.ndarray | None = None,
    provenance: dict[str, Any] | None = None,
    overwrite: bool = False,
    compression: Compression = "lzf",
) -> Path:
    """Write a whole split at once (see `DatasetWriter` for the arguments). Returns the path."""
    coords = np.asarray(coords)
    if coords.ndim != 3:
        raise ValueError(f"coords must be (S, N, 3), got {coords.shape}")
    with DatasetWriter(
        path,
        coords.shape[1],
        provenance=provenance,
        with_part_id=part_id is not None,
        overwrite=overwrite,
        compression=compression,
    ) as writer:
        writer.add(coords, labels, shape_id, category, part_id=part_id)
    return Path(path)


def open_checked(path: str | os.PathLike[str]):
    """Open an xpoint HDF5 file read-only after checking it is one.

    Returns:
        An open `h5py.File` (the caller closes it).

    Raises:
        DataError: missing, a folder, not HDF5, not `xpoint.dataset`, a newer format version,
            or datasets whose shapes disagree. The message names the file.
    """
    import h5py

    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a folder; give one split file (e.g. {path / 'train.h5'})")
    if not path.exists():
        raise DataError(f"{path}: no such file")
    from xpoint.io import require_regular_file

    size = require_regular_file(path, "an .h5 file").st_size
    if not h5py.is_hdf5(path):
        raise DataError(f"{path}: not an HDF5 file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: not a readable HDF5 file ({_first_line(exc)})") from None
    try:
        check_contained(f, path)
        _validate(f, path)
        _check_declared_sizes(f, path, size)
    except BaseException:
        f.close()
        raise
    return f


def _first_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 160 else text[:157] + "..."


def _resolve_link(f: Any, name: str, path: Path) -> str | None:
    """The root-level name that `name` finally denotes (following soft links inside the
    root), None when absent; refuse external links and soft links elsewhere."""
    import h5py

    seen: list[str] = []
    origin = name
    while True:
        link = f.get(name, getlink=True)
        if link is None:
            return None
        if isinstance(link, h5py.ExternalLink):
            via = f" (through soft link {'/' + name!r})" if seen else ""
            raise DataError(
                f"{path}: dataset {origin!r}{via} is an external link to "
                f"{link.filename}:{link.path}; refused: xpoint reads only data inside the file"
            )
        if isinstance(link, h5py.HardLink):
            return name
        target = str(link.path)
        inner = target[1:] if target.startswith("/") else target
        if "/" in inner or not inner or inner in (".", "..") or inner in seen or len(seen) > 8:
            raise DataError(
                f"{path}: dataset {origin!r} is a soft link to {target!r}; refused: only "
                f"datasets stored at the root of the file are read"
            )
        seen.append(name)
        name = inner


def check_contained(f: Any, path: str | os.PathLike[str]) -> None:
    """Refuse datasets that would read data from outside the file (see the module docstring).

    Raises:
        DataError: naming the file, the dataset and the link or storage kind.
    """
    import h5py

    path = Path(path)
    for name in _DATASETS:
        real = _resolve_link(f, name, path)
        if real is None:
            continue
        obj = f[real]
        if not isinstance(obj, h5py.Dataset):
            raise DataError(f"{path}: {name!r} is not a dataset")
        if obj.is_virtual:
            raise DataError(
                f"{path}: dataset {name!r} is a virtual dataset (it maps data of other files); "
                f"refused: xpoint reads only data inside the file"
            )
        if obj.external or obj.id.get_create_plist().get_external_count() > 0:
            raise DataError(
                f"{path}: dataset {name!r} keeps its data in external raw files; refused: "
                f"xpoint reads only data inside the file"
            )


def _stored_rows(ds: Any) -> int:
    """How many leading-axis rows of `ds` the file actually stores (not fill values)."""
    if ds.shape[0] == 0:
        return 0
    if ds.chunks is None:
        need = ds.size * ds.dtype.itemsize
        return ds.shape[0] if ds.id.get_storage_size() >= need else 0
    return ds.id.get_num_chunks() * ds.chunks[0]


def _check_declared_sizes(f: Any, path: Path, file_size: int) -> None:
    """Refuse declarations a file of this size cannot hold (before anything iterates them)."""
    s, n = (int(x) for x in f["coords"].shape[:2])
    if n > MAX_POINTS:
        raise DataError(f"{path}: declares {n} points a shape; refused (at most {MAX_POINTS})")
    if s > MAX_SHAPES:
        raise DataError(f"{path}: declares {s} shapes; refused (at most {MAX_SHAPES})")
    if n == 0 and s > 0:
        raise DataError(f"{path}: declares {s} shapes of 0 points")
    for name in ("coords", "labels", "shape_id", "category", "part_id"):
        if name in f and f[name].chunks is not None:
            chunk = int(np.prod(f[name].chunks)) * f[name].dtype.itemsize
            if chunk > MAX_CHUNK_BYTES:  # every row read would decompress all of it
                raise DataError(
                    f"{path}: dataset {name!r} has chunks of {chunk >> 20} MiB; refused "
                    f"(at most {MAX_CHUNK_BYTES >> 20} MiB)"
                )
        if name in f:
            stored = _stored_rows(f[name])
            if stored < s:
                raise DataError(
                    f"{path}: dataset {name!r} declares {s} shapes but the file "
                    f"({file_size} bytes) stores data for only {stored}; refused"
                )


def value_problem(coords: np.ndarray | None, labels: np.ndarray | None) -> str | None:
    """What is wrong with coordinates (..., 3) and labels (..., 18), or None: non-finite
    coordinates, coordinates beyond `MAX_ABS_COORD`, non-finite labels, labels outside [0, 1]."""
    if coords is not None and coords.size:
        if not np.isfinite(coords).all():
            return "dataset 'coords' holds non-finite values"
        if float(np.abs(coords).max()) > MAX_ABS_COORD:
            return f"dataset 'coords' holds coordinates beyond +-{MAX_ABS_COORD:g}"
    if labels is not None and labels.size:
        if not np.isfinite(labels).all():
            return "dataset 'labels' holds non-finite values"
        lo, hi = float(labels.min()), float(labels.max())
        if lo < -_LABEL_TOLERANCE or hi > 1 + _LABEL_TOLERANCE:
            return f"dataset 'labels' holds scores outside [0, 1] (from {lo:g} to {hi:g})"
    return None


def check_values(
    path: str | os.PathLike[str],
    coords: np.ndarray | None,
    labels: np.ndarray | None,
    shape_ids: Sequence[str],
    indices: Sequence[int] | np.ndarray,
) -> None:
    """Refuse bad values of S shapes read from `path` (see `value_problem`).

    Args:
        coords: (S, N, 3) or None; labels: (S, N, 18) or None.
        shape_ids: the S shape ids; indices: their S indices in the file (named in errors).

    Raises:
        DataError: `"<file>: shape 3 ('chair_01'): dataset 'labels' holds non-finite values"`.
    """
    if value_problem(coords, labels) is None:
        return
    for j in range(len(shape_ids)):
        problem = value_problem(
            None if coords is None else coords[j], None if labels is None else labels[j]
        )
        if problem is not None:
            raise DataError(f"{path}: shape {int(indices[j])} ({shape_ids[j]!r}): {problem}")
    raise DataError(f"{path}: {value_problem(coords, labels)}")  # pragma: no cover


def _attr_str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _validate(f: Any, path: Path) -> None:
    fmt = _attr_str(f.attrs.get("format", ""))
    if fmt != FORMAT:
        raise DataError(
            f"{path}: not an xpoint dataset (format attribute {fmt!r}, expected {FORMAT!r})"
        )
    try:
        version = int(f.attrs["format_version"])
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{path}: missing or invalid format_version attribute") from None
    if version > FORMAT_VERSION:
        raise DataError(
            f"{path}: format_version {version} is newer than this xpoint reads "
            f"({FORMAT_VERSION}); upgrade xpoint"
        )
    if version < 1:
        raise DataError(f"{path}: invalid format_version {version}")
    try:
        names = [_attr_str(a) for a in np.atleast_1d(f.attrs.get("affordances", []))]
    except (TypeError, ValueError, OSError):
        raise DataError(f"{path}: unreadable affordances attribute") from None
    try:
        canon = tuple(canonical_name(a) for a in names)
    except KeyError as exc:
        raise DataError(f"{path}: affordances attribute: {exc.args[0]}") from None
    if canon != AFFORDANCES:
        raise DataError(
            f"{path}: affordances attribute {names} is not the canonical order {list(AFFORDANCES)}"
        )
    for name in ("coords", "labels", "shape_id", "category"):
        if name not in f:
            raise DataError(f"{path}: missing dataset {name!r}")
    coords, labels = f["coords"], f["labels"]
    if coords.ndim != 3 or coords.shape[2] != 3:
        raise DataError(f"{path}: coords must be (S, N, 3), got {coords.shape}")
    s, n = coords.shape[:2]
    expected = {"labels": (s, n, NUM_AFFORDANCES), "shape_id": (s,), "category": (s,)}
    if "part_id" in f:
        expected["part_id"] = (s, n)
    for name, shape in expected.items():
        if f[name].shape != shape:
            raise DataError(
                f"{path}: {name} has shape {f[name].shape}, expected {shape} "
                f"to match coords {coords.shape}"
            )
    for name in ("coords", "labels"):
        if f[name].dtype.kind != "f":
            raise DataError(f"{path}: {name} must be floating point, got {f[name].dtype}")
    import h5py

    for name in ("shape_id", "category"):
        if h5py.check_string_dtype(f[name].dtype) is None:
            raise DataError(f"{path}: {name} must hold strings, got {f[name].dtype}")
    if "part_id" in f and f["part_id"].dtype.kind not in "iu":
        raise DataError(f"{path}: part_id must be integers, got {f['part_id'].dtype}")
    del labels


def read_provenance(f: Any) -> dict[str, Any]:
    """The `provenance` attribute of an open file, parsed (an empty dict when absent)."""
    raw = f.attrs.get("provenance")
    if raw is None:
        return {}
    text = _attr_str(raw)
    if len(text) > _MAX_PROVENANCE:
        return {"raw": f"<{len(text)} characters, not shown>"}
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return {"raw": text}
    return value if isinstance(value, dict) else {"raw": value}


def _read_strings(ds: Any, index: Any = slice(None)) -> list[str]:
    return [str(x) for x in ds.asstr()[index]]


def read_split(
    path: str | os.PathLike[str], indices: Sequence[int] | np.ndarray | None = None
) -> dict[str, Any]:
    """Load a split (or the shapes at `indices`, in the order given) into memory.

    Meant for small sets; `ShapeDataset` reads lazily.

    Returns:
        `coords` (S, N, 3) float32, `labels` (S, N, 18) float32, `shape_id` and `category`
        (lists of S strings), and `part_id` (S, N) int64 only when the file has it.
    """
    with open_checked(path) as f:
        total = f["coords"].shape[0]
        if indices is None:
            sel: Any = slice(None)
            order = None
        else:
            idx = np.asarray(indices, dtype=np.int64).reshape(-1)
            if idx.size and (idx.min() < -total or idx.max() >= total):
                raise IndexError(f"{path}: indices out of range for {total} shapes")
            idx = np.where(idx < 0, idx + total, idx)
            sel, order = np.unique(idx, return_inverse=True)  # h5py wants increasing indices
        out: dict[str, Any] = {
            "coords": np.asarray(f["coords"][sel], dtype=np.float32),
            "labels": np.asarray(f["labels"][sel], dtype=np.float32),
            "shape_id": _read_strings(f["shape_id"], sel),
            "category": _read_strings(f["category"], sel),
        }
        if "part_id" in f:
            out["part_id"] = np.asarray(f["part_id"][sel], dtype=np.int64)
    rows = np.arange(total) if order is None else sel
    check_values(path, out["coords"], out["labels"], out["shape_id"], rows)
    if order is not None:
        for key in ("coords", "labels", "part_id"):
            if key in out:
                out[key] = out[key][order]
        out["shape_id"] = [out["shape_id"][i] for i in order]
        out["category"] = [out["category"][i] for i in order]
    return out


class _RowReader:
    """Reads row `i` of an (S, ...) dataset into a preallocated array through h5py's low-level
    API (about 0.1 ms per call less than `Dataset.read_direct`'s selection machinery). HDF5
    converts the stored dtype to the buffer's (e.g. int32 part ids into int64)."""

    def __init__(self, dataset: Any) -> None:
        import h5py

        self._id = dataset.id
        self._row = tuple(dataset.shape[1:])
        self._file_space = self._id.get_space()
        self._mem_space = h5py.h5s.create_simple((1,) + self._row)

    def read(self, index: int, out: np.ndarray) -> np.ndarray:
        self._file_space.select_hyperslab((index,) + (0,) * len(self._row), (1,) + self._row)
        self._id.read(self._mem_space, self._file_space, out)
        return out


class ShapeDataset:
    """A lazy map-style dataset over one xpoint HDF5 split: one shape read per item.

    It is a plain class with `__len__` and `__getitem__`, which is all `torch.utils.data.
    DataLoader` needs, so importing this module (e.g. to write data) does not load torch.

    The file is opened on first access in each process (DataLoader workers each open their own
    handle; the handle is never pickled). Item `i` is a dict:

    - `points` float32 tensor (N, 3), unit-sphere normalised when `normalize` is set,
    - `labels` float32 (N, 18), `part_id` int64 (N,) (-1 when the file has none),
    - `index` int, `shape_id` str, `category` str.

    Pipeline per item: read -> resample to `num_points` when it differs from the file's N
    (farthest point sampling from point 0 when fewer are wanted, deterministic; every point plus
    repeats drawn with `default_rng([seed, index])` when more; the indices are cached per
    process) -> normalise -> `transform`.
    `transform(sample, rng)` receives the sample with NumPy arrays and
    `rng = np.random.default_rng([seed, epoch, index])`, so augmentation depends only on
    (seed, epoch, index), whatever the worker count. Call `set_epoch` before each epoch; with
    `persistent_workers=True` DataLoader workers keep the epoch they were started with.

    Args:
        path: an `.h5` split file (a folder is refused).
        num_points: points per sample (default: the file's N).
        transform: `(sample, rng) -> sample`, e.g. `xpoint.data.transforms.Augmentation`.
        normalize: unit-sphere normalise the points before `transform`.
        seed: seeds resampling and `transform`.
        limit: use only the first `limit` shapes.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        num_points: int | None = None,
        transform: Callable[[dict[str, Any], np.random.Generator], dict[str, Any]] | None = None,
        normalize: bool = True,
        seed: int = 0,
        limit: int | None = None,
    ) -> None:
        self.path = Path(path)
        with open_checked(self.path) as f:
            total, self._file_points = (int(x) for x in f["coords"].shape[:2])
            self._affordances = tuple(_attr_str(a) for a in f.attrs["affordances"])
            self._provenance = read_provenance(f)
            self._has_part_id = "part_id" in f
            count = total if limit is None else max(0, min(int(limit), total))
            self._shape_ids = _read_strings(f["shape_id"], slice(0, count))
            self._categories = _read_strings(f["category"], slice(0, count))
        if num_points is not None and num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        self._num_points = int(num_points) if num_points is not None else self._file_points
        self._len = count
        self.transform = transform
        self.normalize = normalize
        self.seed = int(seed)
        self.epoch = 0
        self._h5: Any = None
        self._pid: int | None = None
        self._resample_cache: dict[int, np.ndarray] = {}

    # --- metadata -------------------------------------------------------------------------
    @property
    def affordances(self) -> tuple[str, ...]:
        """The 18 affordance names in label-column order."""
        return self._affordances

    @property
    def shape_ids(self) -> list[str]:
        """The S shape ids, in item order."""
        return list(self._shape_ids)

    @property
    def categories(self) -> list[str]:
        """The S categories, in item order."""
        return list(self._categories)

    @property
    def num_points(self) -> int:
        """N, points per returned sample."""
        return self._num_points

    @property
    def file_num_points(self) -> int:
        """Points per shape stored in the file."""
        return self._file_points

    @property
    def has_part_id(self) -> bool:
        """Whether the file stores part ids."""
        return self._has_part_id

    @property
    def provenance(self) -> dict[str, Any]:
        """The file's provenance record."""
        return dict(self._provenance)

    def __len__(self) -> int:
        return self._len

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch that seeds `transform` (see the class docstring)."""
        self.epoch = int(epoch)

    # --- reading --------------------------------------------------------------------------
    def _handle(self) -> Any:
        pid = os.getpid()
        if self._h5 is None or self._pid != pid:
            import h5py

            self._h5 = h5py.File(self.path, "r")
            self._pid = pid
            names = ("coords", "labels") + (("part_id",) if self._has_part_id else ())
            self._readers = {name: _RowReader(self._h5[name]) for name in names}
        return self._h5

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_h5"] = None
        state["_pid"] = None
        state.pop("_readers", None)
        return state

    def close(self) -> None:
        """Close this process's file handle (it reopens on the next access)."""
        if self._h5 is not None:
            self._h5.close()
        self._h5 = None
        self._pid = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: h5py may already be gone
            pass

    def read_raw(self, index: int) -> dict[str, Any]:
        """Item `index` as stored: NumPy `points` (N_file, 3), `labels`, `part_id`; no resampling,
        no normalisation."""
        index = int(index)
        if not -self._len <= index < self._len:
            raise IndexError(f"index {index} out of range for {self._len} shapes")
        index = index % self._len if self._len else index
        self._handle()
        readers = self._readers
        n = self._file_points
        points = readers["coords"].read(index, np.empty((n, 3), dtype=np.float32))
        labels = readers["labels"].read(index, np.empty((n, NUM_AFFORDANCES), dtype=np.float32))
        if "part_id" in readers:
            part_id = readers["part_id"].read(index, np.empty(n, dtype=np.int64))
        else:
            part_id = np.full(n, -1, dtype=np.int64)
        problem = value_problem(points, labels)
        if problem is not None:
            shape_id = self._shape_ids[index] if index < len(self._shape_ids) else "?"
            raise DataError(f"{self.path}: shape {index} ({shape_id!r}): {problem}")
        return {
            "points": points,
            "labels": labels,
            "part_id": part_id,
            "index": int(index),
            "shape_id": self._shape_ids[index],
            "category": self._categories[index],
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        sample = self.read_raw(index)
        index = sample["index"]
        if self._num_points != self._file_points:
            pick = self._resample_cache.get(index)
            if pick is None:
                from xpoint.data.preprocess import resample_indices

                rng = np.random.default_rng([self.seed, index])
                pick = resample_indices(
                    self._file_points, self._num_points, sample["points"], rng
                ).astype(np.int32)
                # FPS costs ~10 ms a shape; the indices depend only on (seed, index), so each
                # process computes them once (4 bytes a point).
                self._resample_cache[index] = pick
            for key in ("points", "labels", "part_id"):
                sample[key] = sample[key][pick]
        if self.normalize:
            from xpoint.data.transforms import normalize_unit_sphere

            sample["points"] = normalize_unit_sphere(sample["points"])[0]
        if self.transform is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            sample = self.transform(sample, rng)
        sample["points"] = torch.as_tensor(
            np.ascontiguousarray(sample["points"]), dtype=torch.float32
        )
        sample["labels"] = torch.as_tensor(
            np.ascontiguousarray(sample["labels"]), dtype=torch.float32
        )
        sample["part_id"] = torch.as_tensor(
            np.ascontiguousarray(sample["part_id"]), dtype=torch.int64
        )
        return sample

    def __repr__(self) -> str:
        return (
            f"ShapeDataset({str(self.path)!r}, shapes={self._len}, num_points={self._num_points})"
        )
