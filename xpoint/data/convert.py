"""Convert an official 3D-AffordanceNet pickle into the xpoint HDF5 format.

    convert("full_shape_val_data.pkl", "val.h5")
    convert("rotate_val_data.pkl", "val_so3.h5", rotation="so3")  # uses full_shape_val_data.pkl

The pickle is read with the safe reader (`xpoint.data.safe_pickle`); records are validated
one by one and streamed into a `DatasetWriter` in batches, so a malformed record stops the
conversion and no destination file is left behind.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import numpy as np

from xpoint.errors import DataError, UsageError

_BATCH = 256


def convert(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    full_shape: str | os.PathLike[str] | None = None,
    rotation: Literal["z", "so3"] = "z",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Convert one official pickle (`full_shape_*`, `partial_*` or `rotate_*`) to HDF5.

    The kind comes from the file name, else from record 0's keys. Partial files give one sample
    per (shape, view); rotate files one sample per (shape, stored matrix of `rotation`), applied
    to the matching full-shape file (`full_shape`, default the `full_shape_*` file beside `src`).

    Args:
        src: the `.pkl` file.
        dst: the `.h5` file to write.
        full_shape: for rotate files, the matching full-shape pickle.
        rotation: for rotate files, `"z"` (about the up axis) or `"so3"`.
        overwrite: replace an existing `dst`.

    Returns:
        `{"source", "destination", "kind", "shapes", "points", "categories"}`
        (+ `"rotation"`, `"full_shape"` for rotate files); `shapes` counts written samples.

    Raises:
        UsageError: `dst` exists without `overwrite`, or `dst` is `src`.
        DataError: the pickle is unsafe or malformed (nothing is written).
    """
    from xpoint.data.h5 import DatasetWriter
    from xpoint.data.pickles import detect_kind, iter_samples, matching_full_shape, read_records
    from xpoint.runtime import file_sha256

    src, dst = Path(src), Path(dst)
    if rotation not in ("z", "so3"):
        raise UsageError(f"rotation must be 'z' or 'so3', got {rotation!r}")
    if dst.exists() and not overwrite:
        raise UsageError(f"{dst}: exists; pass --overwrite to replace it")
    if dst.is_dir():
        raise UsageError(f"{dst}: is a folder; give the .h5 file to write")
    if src.exists() and dst.exists() and src.resolve() == dst.resolve():
        raise UsageError(f"{dst}: is the source file")
    records = read_records(src)
    if not records:
        raise DataError(f"{src}: holds no records")
    kind = detect_kind(src, records)
    full_records, full_path = None, None
    if kind == "rotate":
        full_path = Path(full_shape) if full_shape is not None else matching_full_shape(src)
        if not full_path.exists():
            raise UsageError(
                f"{src}: is a rotate file; its full-shape file {full_path} does not "
                f"exist (pass --full-shape PKL)"
            )
        full_records = read_records(full_path)
    samples = iter_samples(src, records, kind, full_records, rotation, full_path)
    first = next(samples)  # records is non-empty, so at least one sample or an error
    num_points = first.coords.shape[0]
    provenance: dict[str, Any] = {
        "source": str(src),
        "source_sha256": file_sha256(src),
        "generator": "xpoint.data.convert",
        "kind": kind,
        "seed": None,
    }
    if kind == "rotate":
        provenance.update(
            rotation=rotation, full_shape=str(full_path), full_shape_sha256=file_sha256(full_path)
        )
    categories: dict[str, int] = {}
    batch = [first]
    with DatasetWriter(dst, num_points, provenance=provenance, overwrite=overwrite) as writer:
        for sample in samples:
            if sample.coords.shape[0] != num_points:
                raise DataError(
                    f"{src}: sample {sample.shape_id!r} has "
                    f"{sample.coords.shape[0]} points, earlier ones {num_points}"
                )
            batch.append(sample)
            if len(batch) >= _BATCH:
                _flush(writer, batch, categories)
        _flush(writer, batch, categories)
        count = writer.count
    summary: dict[str, Any] = {
        "source": str(src),
        "destination": str(dst),
        "kind": kind,
        "shapes": count,
        "points": int(num_points),
        "categories": dict(sorted(categories.items())),
    }
    if kind == "rotate":
        summary.update(rotation=rotation, full_shape=str(full_path))
    return summary


def _flush(writer: Any, batch: list[Any], categories: dict[str, int]) -> None:
    if not batch:
        return
    writer.add(
        np.stack([s.coords for s in batch]),
        np.stack([s.labels for s in batch]),
        [s.shape_id for s in batch],
        [s.category for s in batch],
    )
    for s in batch:
        categories[s.category] = categories.get(s.category, 0) + 1
    batch.clear()
