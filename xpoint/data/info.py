"""`dataset_info(path)`: a JSON-able summary of an xpoint HDF5 split (or a folder of splits)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.errors import DataError

SPLITS: tuple[str, ...] = ("train", "val", "test")
"""Split files `dataset_info` looks for in a folder (`<split>.h5`)."""

_CHUNK_SHAPES = 256


def dataset_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Summarise an HDF5 split, streaming it in chunks of shapes (bounded memory).

    Args:
        path: an `.h5` file, or a folder holding `train.h5` / `val.h5` (/ `test.h5`).

    Returns:
        For a file: `path`, `format_version`, `shapes`, `points` (per shape), `categories`
        (name -> shape count, sorted by name), `affordances` (the 18 names),
        `positive_fraction` (affordance -> fraction of all points with score >= 0.5),
        `has_part_id`, `provenance`. For a folder: `{"path": ..., "train": {...}, "val": {...}}`
        with the splits found.

    Raises:
        DataError: missing path, a folder without split files, or an invalid file.
    """
    path = Path(path)
    if path.is_dir():
        found = {
            split: path / f"{split}.h5" for split in SPLITS if (path / f"{split}.h5").is_file()
        }
        if not found:
            raise DataError(f"{path}: folder holds none of {', '.join(f'{s}.h5' for s in SPLITS)}")
        return {"path": str(path), **{split: _file_info(p) for split, p in found.items()}}
    return _file_info(path)


def _file_info(path: Path) -> dict[str, Any]:
    from xpoint.data.h5 import _attr_str, open_checked, read_provenance, value_problem

    with open_checked(path) as f:
        labels = f["labels"]
        s, n = (int(x) for x in f["coords"].shape[:2])
        affordances = [_attr_str(a) for a in f.attrs["affordances"]]
        positives = np.zeros(labels.shape[2], dtype=np.int64)
        for start in range(0, s, _CHUNK_SHAPES):
            block = labels[start : start + _CHUNK_SHAPES]
            problem = value_problem(None, block)
            if problem is not None:
                bad = next(i for i in range(len(block)) if value_problem(None, block[i]))
                raise DataError(f"{path}: shape {start + bad}: {problem}")
            positives += (block >= 0.5).sum(axis=(0, 1))
        categories: dict[str, int] = {}
        cat_ds = f["category"].asstr()
        for start in range(0, s, 8192):
            names, counts = np.unique(
                np.asarray(cat_ds[start : start + 8192], dtype=object).astype(str),
                return_counts=True,
            )
            for name, count in zip(names, counts):
                categories[str(name)] = categories.get(str(name), 0) + int(count)
        total = s * n
        return {
            "path": str(path),
            "format_version": int(f.attrs["format_version"]),
            "shapes": s,
            "points": n,
            "categories": dict(sorted(categories.items())),
            "affordances": affordances,
            "positive_fraction": {
                a: (float(positives[j]) / total if total else 0.0)
                for j, a in enumerate(affordances)
            },
            "has_part_id": "part_id" in f,
            "provenance": read_provenance(f),
        }
