"""Preparing shapes for a model: loading, the scene checks and clean-up, resampling to the
model's point count. Needs no model, only the checkpoint's config (the report prepares the next
shapes on a thread, `xpoint.reports.report_prepare`); `xpoint.explain.explanation` runs it
first.

    ready = prepare_shapes(ckpt, ["scan.ply"], remove_plane=True)    # needs ckpt's config only
    expls = explain_shapes(model, ckpt, ready, remove_plane=True)    # the same options

A `PreparedShape` is used as it is only with the same preparation settings (its `key`);
otherwise `explain_shapes` prepares its shape again.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.errors import CheckpointError
from xpoint.explain.options import ExplainOptions


def model_num_points(ckpt: Mapping[str, Any]) -> int:
    """The points per shape the checkpoint's model takes (its `data.num_points`).

    Raises:
        xpoint.CheckpointError: the config does not say.
    """
    try:
        return int(ckpt["config"]["data"]["num_points"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(
            f"{ckpt.get('path', 'checkpoint')}: its config has no data.num_points"
        ) from None


def _resolve_shape(
    shape: Any, index: int | None, sample_points: int
) -> tuple[Any, str, str | None, int | None]:
    """(LoadedShape, format, path, h5 index) from a LoadedShape, an array or a path."""
    from xpoint.data.shapes import LoadedShape, load_shape, split_h5_index

    if isinstance(shape, LoadedShape):
        return shape, shape.format, str(shape.path), index
    if isinstance(shape, (str, os.PathLike)):
        loaded = load_shape(shape, index=index, mesh_samples=sample_points)
        if loaded.format == "h5" and index is None:
            index = split_h5_index(shape)[1] or 0
        return loaded, loaded.format, str(loaded.path), index
    arr = np.asarray(shape)
    return LoadedShape(points=arr, path=Path("<array>"), format="array"), "array", None, None


def _default_name(loaded: Any, path: str | None) -> str:
    if loaded.format == "h5" and loaded.category:
        return str(loaded.category).lower()
    if path is None:
        return "shape"
    from xpoint.data.shapes import split_h5_index

    return split_h5_index(path)[0].stem


@dataclass
class Prepared:
    """One shape, loaded, cleaned and resampled, before the forward pass."""

    loaded: Any
    fmt: str
    path: str | None
    index: int | None
    name: str
    points: np.ndarray  # (M, 3) in the file's frame
    prep: Any  # Preprocessed, in the file's frame (rotated per candidate later)
    removed: dict[str, int]
    warnings: list[str]
    timing: dict[str, float]


def _prepare(shape: Any, name: str | None, index: int | None, opt: ExplainOptions, n: int):
    from xpoint.data.preprocess import preprocess
    from xpoint.data.scans import clean_scan, scene_warnings

    t0 = time.perf_counter()
    loaded, fmt, path, index = _resolve_shape(shape, index, opt.sample_points)
    timing = {"load_shape": time.perf_counter() - t0}
    t0 = time.perf_counter()
    points = np.asarray(loaded.points)
    finite = np.isfinite(points).all(axis=1) if points.ndim == 2 and points.shape[-1] == 3 else None
    removed: dict[str, int] = {}
    warnings: list[str] = []
    cleaned = points
    if finite is not None and finite.sum() >= 16:
        if opt.remove_plane or opt.largest_cluster:
            fin_idx = np.flatnonzero(finite)
            res = clean_scan(
                points[fin_idx],
                remove_plane=opt.remove_plane,
                largest_cluster=opt.largest_cluster,
                seed=opt.seed,
                path=path,
            )
            cleaned = points.astype(np.float64, copy=True)
            cleaned[fin_idx[~res.keep]] = np.nan  # dropped before sampling, mapped back below
            removed.update(res.removed)
            warnings += res.warnings
        else:
            warnings += scene_warnings(points[finite], opt.seed)
    prep = preprocess(
        cleaned, num_points=n, remove_outliers=opt.remove_outliers, seed=opt.seed, path=path
    )
    if opt.remove_outliers:
        removed["outliers"] = int((prep.finite & ~prep.kept).sum())
    if cleaned is not points:  # points dropped by the clean-up still map to a model point
        prep = _map_all_points(prep, points)
    timing["preprocess"] = time.perf_counter() - t0
    return Prepared(
        loaded, fmt, path, index, name or _default_name(loaded, path), points, prep, removed,
        warnings, timing,
    )  # fmt: skip


@dataclass
class PreparedShape:
    """A shape loaded, cleaned and resampled for a model (`prepare_shapes`): what
    `explain_shapes` does before its forward pass, done apart (ahead, in another thread) and
    handed to it in place of the shape. It is used as it is only with the same preparation
    settings (`key`); otherwise `explain_shapes` prepares its shape again."""

    prepared: Prepared
    key: tuple[Any, ...]
    source: tuple[Any, str | None, int | None]  # (shape, name, index) as given


def _preparation_key(opt: ExplainOptions, n: int) -> tuple[Any, ...]:
    """The settings a preparation depends on (the orientation is applied later)."""
    return (n, opt.remove_outliers, opt.remove_plane, opt.largest_cluster, opt.sample_points,
            opt.seed)  # fmt: skip


def prepare_one(shape: Any, name: str | None, index: int | None, opt: ExplainOptions, n: int):
    """`_prepare`, or a `PreparedShape`'s preparation when its settings are these."""
    if isinstance(shape, PreparedShape):
        if shape.key == _preparation_key(opt, n):
            return dataclasses.replace(shape.prepared, timing=dict(shape.prepared.timing))
        given, given_name, given_index = shape.source
        shape, name = given, name or given_name
        index = index if index is not None else given_index
    return _prepare(shape, name, index, opt, n)


def prepare_shapes(
    ckpt: Mapping[str, Any],
    shapes: Sequence[Any],
    *,
    names: Sequence[str | None] | None = None,
    indices: Sequence[int | None] | None = None,
    **options: Any,
) -> list[PreparedShape]:
    """Load, clean and resample shapes for the checkpoint's model, as `explain_shapes` does
    first; pass the results to `explain_shapes` (with the same options) in place of the shapes.
    Needs no model. Arguments as `explain_shapes`'s; options other than the preparation's
    (`up`, `top_k`, ...) are checked and otherwise not used here."""
    opt = ExplainOptions(**options)
    opt.check()
    n = model_num_points(ckpt)
    names = list(names) if names is not None else [None] * len(shapes)
    indices = list(indices) if indices is not None else [None] * len(shapes)
    key = _preparation_key(opt, n)
    return [
        PreparedShape(_prepare(s, nm, ix, opt, n), key, (s, nm, ix))
        for s, nm, ix in zip(shapes, names, indices)
    ]


def _map_all_points(prep: Any, points: np.ndarray) -> Any:
    """Re-map every finite original point (also those the clean-up dropped) to its nearest
    sampled point, so that the whole file gets a result."""
    from scipy.spatial import cKDTree

    finite = np.isfinite(points).all(axis=1)
    sampled = prep.points.astype(np.float64) * prep.scale + prep.centroid
    nearest = np.full(len(points), -1, dtype=np.int64)
    _, nn = cKDTree(sampled).query(points[finite], k=1)
    nearest[np.flatnonzero(finite)] = nn
    _, first = np.unique(prep.indices, return_index=True)
    nearest[prep.indices[first]] = first
    kept = prep.kept & np.isfinite(points).all(axis=1)
    return dataclasses.replace(prep, finite=finite, kept=kept, nearest_sample=nearest)


__all__ = ["Prepared", "PreparedShape", "model_num_points", "prepare_shapes", "prepare_one"]
