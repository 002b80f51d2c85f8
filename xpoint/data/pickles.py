"""The official 3D-AffordanceNet pickles: a safe reader (`safe_pickle`), validation, writers.

**Pickles are untrusted input.** `load_pickle` (`xpoint.data.safe_pickle`) first scans the
opcode stream and refuses anything a dataset pickle does not need (other globals such as
`os.system`, deep nesting, self-references, an expanded size beyond a bound set by the file
size), then unpickles with strict stand-ins for the few NumPy globals that rebuild arrays and
scalars: only plain numeric, bool and string dtypes with their own pickled state, data taken
from byte strings of exactly the declared size. A tampered dtype state (the memory-corruption
attack on `numpy.dtype` + `scalar`) is refused before NumPy sees it.

Structure (see `docs/` and the 3D-AffordanceNet notes; each file is a `list` of `dict`s):

- `full_shape_*`: `{"shape_id", "semantic class", "affordance": [18 names],
  "full_shape": {"coordinate": (N, 3), "label": {name: (N, 1) or (N,)}}}` -> one sample.
- `partial_*`: the same keys with `"partial": {view_id: {"coordinate", "label"}}` instead of
  `"full_shape"` -> one sample per view, its shape id `f"{shape_id}/view{view_id}"`.
- `rotate_*`: `{"rotate": {"z": {rot_id: (3, 3)}, "so3": {rot_id: (3, 3)}}, ...}`, aligned
  index by index with the matching `full_shape_*` file -> one sample per (shape, matrix) of the
  chosen family, points `(R @ X.T).T`, labels unchanged, shape id `f"{shape_id}/{family}{rot_id}"`.

Label columns come in the order of each record's own `"affordance"` list and are reordered by
name into the canonical order (`xpoint.affordances.AFFORDANCES`); names match
case-insensitively (the configs' `displaY`) and accept the benchmark page's short names.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from xpoint.affordances import AFFORDANCES, NUM_AFFORDANCES, canonical_name
from xpoint.data.h5 import MAX_ABS_COORD, MAX_POINTS
from xpoint.data.safe_pickle import load_pickle
from xpoint.errors import DataError, UsageError

Kind = Literal["full_shape", "partial", "rotate"]
LabelShape = Literal["column", "flat"]

_LABEL_TOLERANCE = 1e-5


def read_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Load an official pickle safely and check its top level: a list of dicts.

    The records' contents are checked when samples are drawn from them (`iter_samples`).

    Raises:
        DataError: see `load_pickle`; not a list; a record that is not a dict.
    """
    obj = load_pickle(path)
    if not isinstance(obj, list):
        raise DataError(f"{path}: expected a list of records, got {type(obj).__name__}")
    for i, record in enumerate(obj):
        if not isinstance(record, dict):
            raise DataError(f"{path}: record {i}: expected a dict, got {type(record).__name__}")
    return obj


def detect_kind(path: str | os.PathLike[str], records: Sequence[Mapping[str, Any]]) -> Kind:
    """The kind of an official pickle: from its file name (`full_shape_*`, `partial_*`,
    `rotate_*`), else from the keys of its first record.

    Raises:
        DataError: neither the name nor the keys tell.
    """
    name = Path(path).name.lower()
    for kind in ("full_shape", "partial", "rotate"):
        if name.startswith(kind):
            return kind  # type: ignore[return-value]
    if records:
        for kind in ("full_shape", "partial", "rotate"):
            if kind in records[0]:
                return kind  # type: ignore[return-value]
    raise DataError(
        f"{path}: cannot tell whether this is a full_shape, partial or rotate file "
        f"(neither its name nor record 0's keys say)"
    )


@dataclass
class Sample:
    """One converted sample: `coords` (N, 3) float32 and `labels` (N, 18) float32, canonical."""

    coords: np.ndarray
    labels: np.ndarray
    shape_id: str
    category: str


class _Where:
    """Builds error messages that name the file, the record and the key."""

    def __init__(self, path: Path, index: int) -> None:
        self.path, self.index = path, index

    def error(self, msg: str) -> DataError:
        return DataError(f"{self.path}: record {self.index}: {msg}")


def _require(record: Mapping[str, Any], key: str, where: _Where) -> Any:
    if key not in record:
        raise where.error(f"missing key {key!r}")
    return record[key]


def _string(value: Any, key: str, where: _Where) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, (str, int, np.integer, np.str_)):
        return str(value)
    raise where.error(f"key {key!r}: expected a string, got {type(value).__name__}")


def _numeric_array(value: Any, key: str, where: _Where) -> np.ndarray:
    if isinstance(value, np.ndarray):
        arr = np.asarray(value)
    elif isinstance(value, (list, tuple)):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise where.error(f"key {key!r}: not a numeric array") from None
    else:
        raise where.error(f"key {key!r}: expected an array, got {type(value).__name__}")
    if arr.dtype.kind not in "fiub":
        raise where.error(f"key {key!r}: expected numbers, got dtype {arr.dtype}")
    return arr


def _affordance_columns(record: Mapping[str, Any], where: _Where) -> list[str]:
    """The record's `"affordance"` list, validated: 18 names, each affordance once."""
    names = _require(record, "affordance", where)
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise where.error("key 'affordance': expected a list of names")
    if len(names) != NUM_AFFORDANCES:
        raise where.error(f"key 'affordance': expected {NUM_AFFORDANCES} names, got {len(names)}")
    try:
        canon = [canonical_name(n) for n in names]
    except KeyError as exc:
        raise where.error(f"key 'affordance': {exc.args[0]}") from None
    if sorted(canon) != sorted(AFFORDANCES):
        missing = sorted(set(AFFORDANCES) - set(canon))
        raise where.error(f"key 'affordance': names repeat; missing {', '.join(missing)}")
    return list(names)


def _cloud(
    entry: Any, names: Sequence[str], key: str, where: _Where
) -> tuple[np.ndarray, np.ndarray]:
    """Validate `{"coordinate": (N, 3), "label": {name: (N, 1) | (N,)}}` -> coords, labels."""
    if not isinstance(entry, Mapping):
        raise where.error(f"key {key!r}: expected a dict, got {type(entry).__name__}")
    coords = _numeric_array(
        _require(entry, "coordinate", _Sub(where, key)), f"{key}/coordinate", where
    )
    if coords.ndim != 2 or coords.shape[1] != 3 or coords.shape[0] < 1:
        raise where.error(f"key '{key}/coordinate': expected (N, 3), got {coords.shape}")
    if not np.isfinite(coords).all():
        raise where.error(f"key '{key}/coordinate': non-finite coordinates")
    if float(np.abs(coords).max()) > MAX_ABS_COORD or coords.shape[0] > MAX_POINTS:
        raise where.error(
            f"key '{key}/coordinate': {coords.shape[0]} points up to "
            f"{float(np.abs(coords).max()):.3g} in magnitude; refused (at most {MAX_POINTS} "
            f"points within +-{MAX_ABS_COORD:g})"
        )
    n = coords.shape[0]
    label = _require(entry, "label", _Sub(where, key))
    if not isinstance(label, Mapping):
        raise where.error(f"key '{key}/label': expected a dict, got {type(label).__name__}")
    by_canon: dict[str, Any] = {}
    for k in label:
        try:
            by_canon[canonical_name(str(k))] = k
        except KeyError:
            raise where.error(f"key '{key}/label': unknown affordance {k!r}") from None
    labels = np.empty((n, NUM_AFFORDANCES), dtype=np.float32)
    for name in names:
        canon = canonical_name(name)
        if canon not in by_canon:
            raise where.error(f"key '{key}/label': missing affordance {name!r}")
        sub = f"{key}/label/{by_canon[canon]}"
        column = _numeric_array(label[by_canon[canon]], sub, where)
        if column.shape not in ((n,), (n, 1)):
            raise where.error(f"key {sub!r}: expected ({n}, 1) or ({n},), got {column.shape}")
        column = column.reshape(-1).astype(np.float64)
        if not np.isfinite(column).all():
            raise where.error(f"key {sub!r}: non-finite scores")
        lo, hi = column.min(), column.max()
        if lo < -_LABEL_TOLERANCE or hi > 1 + _LABEL_TOLERANCE:
            raise where.error(f"key {sub!r}: scores must lie in [0, 1], got [{lo:g}, {hi:g}]")
        labels[:, AFFORDANCES.index(canon)] = np.clip(column, 0.0, 1.0)
    return coords.astype(np.float32), labels


class _Sub(_Where):
    """A `_Where` whose missing-key messages carry a key prefix (`full_shape/label`)."""

    def __init__(self, where: _Where, prefix: str) -> None:
        super().__init__(where.path, where.index)
        self.prefix = prefix

    def error(self, msg: str) -> DataError:
        if msg.startswith("missing key "):
            msg = f"missing key '{self.prefix}/{msg[len('missing key ') :].strip(chr(39))}'"
        return super().error(msg)


def _header(record: Mapping[str, Any], where: _Where) -> tuple[str, str, list[str]]:
    shape_id = _string(_require(record, "shape_id", where), "shape_id", where)
    category = _string(_require(record, "semantic class", where), "semantic class", where)
    return shape_id, category, _affordance_columns(record, where)


def _rotation_matrix(value: Any, key: str, where: _Where) -> np.ndarray:
    matrix = _numeric_array(value, key, where).astype(np.float64)
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise where.error(f"key {key!r}: expected a finite (3, 3) matrix, got {matrix.shape}")
    if not np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-3) or np.linalg.det(matrix) < 0:
        raise where.error(f"key {key!r}: not a rotation (orthonormal, determinant +1)")
    return matrix


def iter_samples(
    path: str | os.PathLike[str],
    records: Sequence[Mapping[str, Any]],
    kind: Kind,
    full_records: Sequence[Mapping[str, Any]] | None = None,
    rotation: Literal["z", "so3"] = "z",
    full_path: str | os.PathLike[str] | None = None,
) -> Iterator[Sample]:
    """Validate records one by one and yield their samples (see the module docstring).

    Args:
        path: the file the records came from (named in errors).
        records: from `read_records`.
        kind: from `detect_kind`.
        full_records: for `rotate`: the records of the matching `full_shape_*` file.
        rotation: for `rotate`: which family of stored matrices to apply.
        full_path: the full-shape file's name, for errors.

    Raises:
        DataError: a malformed record, named by index and key.
    """
    path = Path(path)
    if kind == "full_shape":
        for i, record in enumerate(records):
            where = _Where(path, i)
            shape_id, category, names = _header(record, where)
            coords, labels = _cloud(
                _require(record, "full_shape", where), names, "full_shape", where
            )
            yield Sample(coords, labels, shape_id, category)
    elif kind == "partial":
        for i, record in enumerate(records):
            where = _Where(path, i)
            shape_id, category, names = _header(record, where)
            views = _require(record, "partial", where)
            if not isinstance(views, Mapping) or not views:
                raise where.error("key 'partial': expected a non-empty dict of views")
            for view_id, entry in views.items():
                coords, labels = _cloud(entry, names, f"partial/{view_id}", where)
                yield Sample(coords, labels, f"{shape_id}/view{view_id}", category)
    elif kind == "rotate":
        if full_records is None:
            raise UsageError(f"{path}: a rotate file needs its full_shape file")
        if len(full_records) != len(records):
            raise DataError(
                f"{path}: {len(records)} records, but the full-shape file "
                f"{full_path} has {len(full_records)}; they must align"
            )
        full_name = Path(full_path) if full_path is not None else Path("<full_shape>")
        for i, (record, full) in enumerate(zip(records, full_records)):
            where, full_where = _Where(path, i), _Where(full_name, i)
            shape_id, category, names = _header(full, full_where)
            coords, labels = _cloud(
                _require(full, "full_shape", full_where), names, "full_shape", full_where
            )
            if "shape_id" in record:
                own = _string(record["shape_id"], "shape_id", where)
                if own != shape_id:
                    raise where.error(
                        f"shape_id {own!r} does not match record {i} of {full_name} ({shape_id!r})"
                    )
            families = _require(record, "rotate", where)
            if not isinstance(families, Mapping) or rotation not in families:
                raise where.error(f"missing key 'rotate/{rotation}'")
            mats = families[rotation]
            if not isinstance(mats, Mapping) or not mats:
                raise where.error(f"key 'rotate/{rotation}': expected a non-empty dict of matrices")
            for rot_id, value in mats.items():
                matrix = _rotation_matrix(value, f"rotate/{rotation}/{rot_id}", where)
                rotated = (matrix @ coords.astype(np.float64).T).T.astype(np.float32)
                yield Sample(rotated, labels, f"{shape_id}/{rotation}{rot_id}", category)
    else:
        raise ValueError(f"unknown pickle kind {kind!r}")


def matching_full_shape(path: str | os.PathLike[str]) -> Path:
    """The `full_shape_*` file beside a `rotate_*` file (`rotate_val_data.pkl` ->
    `full_shape_val_data.pkl`)."""
    path = Path(path)
    name = path.name
    if not name.lower().startswith("rotate"):
        raise UsageError(f"{path}: cannot guess the matching full_shape file; pass --full-shape")
    return path.with_name("full_shape" + name[len("rotate") :])


def read_samples(
    path: str | os.PathLike[str],
    full_shape: str | os.PathLike[str] | None = None,
    rotation: Literal["z", "so3"] = "z",
) -> dict[str, Any]:
    """Read a whole official pickle into canonical arrays (for small files and tests).

    Returns:
        `coords` (S, N, 3) float32, `labels` (S, N, 18) float32, `shape_id`, `category`
        (lists), `kind`.
    """
    records = read_records(path)
    kind = detect_kind(path, records)
    full_records, full_path = None, None
    if kind == "rotate":
        full_path = Path(full_shape) if full_shape is not None else matching_full_shape(path)
        full_records = read_records(full_path)
    samples = list(iter_samples(path, records, kind, full_records, rotation, full_path))
    if not samples:
        raise DataError(f"{path}: holds no records")
    sizes = {s.coords.shape[0] for s in samples}
    if len(sizes) > 1:
        raise DataError(f"{path}: clouds have different point counts {sorted(sizes)}")
    return {
        "coords": np.stack([s.coords for s in samples]),
        "labels": np.stack([s.labels for s in samples]),
        "shape_id": [s.shape_id for s in samples],
        "category": [s.category for s in samples],
        "kind": kind,
    }


# --- writing (tests, the synthetic benchmark) ----------------------------------------------------


def _label_dict(
    labels: np.ndarray, order: Sequence[str], label_shape: LabelShape
) -> dict[str, np.ndarray]:
    out = {}
    for name in order:
        column = np.ascontiguousarray(
            labels[:, AFFORDANCES.index(canonical_name(name))], dtype=np.float32
        )
        out[name] = column.reshape(-1, 1) if label_shape == "column" else column
    return out


def _check_order(affordance_order: Sequence[str] | None) -> list[str]:
    order = list(AFFORDANCES if affordance_order is None else affordance_order)
    if sorted(canonical_name(n) for n in order) != sorted(AFFORDANCES):
        raise ValueError(
            f"affordance_order must name each of the {NUM_AFFORDANCES} affordances "
            f"once, got {order}"
        )
    return order


def _check_label_shape(label_shape: str) -> None:
    if label_shape not in ("column", "flat"):
        raise ValueError(f"label_shape must be 'column' or 'flat', got {label_shape!r}")


def _dump(path: str | os.PathLike[str], records: list[dict[str, Any]], protocol: int) -> Path:
    from xpoint.io import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        pickle.dump(records, f, protocol=protocol)
    return Path(path)


def write_full_shape_pickle(
    path: str | os.PathLike[str],
    coords: np.ndarray,
    labels: np.ndarray,
    shape_ids: Sequence[str],
    categories: Sequence[str],
    affordance_order: Sequence[str] | None = None,
    label_shape: LabelShape = "column",
    protocol: int = 4,
) -> Path:
    """Write `full_shape_*` records exactly in the official structure (a plain `pickle.dump`).

    Args:
        path: the `.pkl` to write (atomically).
        coords: (S, N, 3).
        labels: (S, N, 18) in the canonical order.
        shape_ids, categories: S strings each.
        affordance_order: the names of each record's `"affordance"` list and label keys, in
            the column order to store (any spelling `canonical_name` accepts, e.g. `displaY`);
            default the canonical order.
        label_shape: store each label column as (N, 1) (`"column"`, as the real files) or (N,).
        protocol: pickle protocol.
    """
    coords, labels = np.asarray(coords), np.asarray(labels)
    _check_shapes(coords, labels, shape_ids, categories, point_axes=1)
    _check_label_shape(label_shape)
    order = _check_order(affordance_order)
    records = [
        {
            "shape_id": str(sid),
            "semantic class": str(cat),
            "affordance": list(order),
            "full_shape": {
                "coordinate": np.ascontiguousarray(coords[i], dtype=np.float32),
                "label": _label_dict(labels[i], order, label_shape),
            },
        }
        for i, (sid, cat) in enumerate(zip(shape_ids, categories))
    ]
    return _dump(path, records, protocol)


def write_partial_pickle(
    path: str | os.PathLike[str],
    coords: np.ndarray,
    labels: np.ndarray,
    shape_ids: Sequence[str],
    categories: Sequence[str],
    view_ids: Sequence[Any] | None = None,
    affordance_order: Sequence[str] | None = None,
    label_shape: LabelShape = "column",
    protocol: int = 4,
) -> Path:
    """Write `partial_*` records: one record per shape with V views.

    Args:
        coords: (S, V, N, 3); labels: (S, V, N, 18), canonical order.
        view_ids: the V keys of each record's `"partial"` dict (default 0..V-1).
        Others as `write_full_shape_pickle`.
    """
    coords, labels = np.asarray(coords), np.asarray(labels)
    _check_shapes(coords, labels, shape_ids, categories, point_axes=2)
    _check_label_shape(label_shape)
    order = _check_order(affordance_order)
    views = list(range(coords.shape[1])) if view_ids is None else list(view_ids)
    if len(views) != coords.shape[1]:
        raise ValueError(f"need {coords.shape[1]} view ids, got {len(views)}")
    records = []
    for i, (sid, cat) in enumerate(zip(shape_ids, categories)):
        partial = {
            v: {
                "coordinate": np.ascontiguousarray(coords[i, j], dtype=np.float32),
                "label": _label_dict(labels[i, j], order, label_shape),
            }
            for j, v in enumerate(views)
        }
        records.append(
            {
                "shape_id": str(sid),
                "semantic class": str(cat),
                "affordance": list(order),
                "partial": partial,
            }
        )
    return _dump(path, records, protocol)


def write_rotate_pickle(
    path: str | os.PathLike[str],
    rotations: Mapping[str, np.ndarray],
    shape_ids: Sequence[str],
    categories: Sequence[str],
    affordance_order: Sequence[str] | None = None,
    protocol: int = 4,
) -> Path:
    """Write `rotate_*` records aligned index by index with a `full_shape_*` file.

    Args:
        rotations: family name (`"z"`, `"so3"`) -> (S, R, 3, 3) matrices; rotation ids 0..R-1.
        shape_ids, categories: the S shapes of the matching full-shape file, in its order.
    """
    s = len(shape_ids)
    if len(categories) != s:
        raise ValueError(f"need {s} categories, got {len(categories)}")
    mats = {name: np.asarray(m, dtype=np.float32) for name, m in rotations.items()}
    for name, m in mats.items():
        if m.ndim != 4 or m.shape[0] != s or m.shape[2:] != (3, 3):
            raise ValueError(f"rotations[{name!r}] must be ({s}, R, 3, 3), got {m.shape}")
    order = _check_order(affordance_order)
    records = [
        {
            "shape_id": str(sid),
            "semantic class": str(cat),
            "affordance": list(order),
            "rotate": {
                name: {r: np.ascontiguousarray(m[i, r]) for r in range(m.shape[1])}
                for name, m in mats.items()
            },
        }
        for i, (sid, cat) in enumerate(zip(shape_ids, categories))
    ]
    return _dump(path, records, protocol)


def _check_shapes(
    coords: np.ndarray,
    labels: np.ndarray,
    shape_ids: Sequence[str],
    categories: Sequence[str],
    point_axes: int,
) -> None:
    lead = coords.shape[:point_axes]
    if coords.ndim != point_axes + 2 or coords.shape[-1] != 3:
        raise ValueError(f"coords must have {point_axes + 2} axes ending in 3, got {coords.shape}")
    if labels.shape != coords.shape[:-1] + (NUM_AFFORDANCES,):
        raise ValueError(
            f"labels must be {coords.shape[:-1] + (NUM_AFFORDANCES,)}, got {labels.shape}"
        )
    if len(shape_ids) != lead[0] or len(categories) != lead[0]:
        raise ValueError(
            f"need {lead[0]} shape ids and categories, got {len(shape_ids)} and {len(categories)}"
        )
