"""Generate labelled shapes, whole splits, and the benchmark files.

One shape: its category's recipe builds parts from a seeded generator, `sample_parts` samples
exactly N points on them (area weighted, density jittered per part), the recipe's region
predicates mark each affordance's core, and `labels.propagate` turns the cores into soft scores
(1 on the core, a cosine ramp along the surface to 0). The ramp width is drawn per shape and per
affordance: `w = max(U(0.05, 0.08) x bbox diagonal, 2.5 x point spacing) x U(0.8, 1.25)`, where
the spacing is sqrt(surface area / N). Points are centred on their bounding box's centre and
left in metres (the data layer normalises); y is up.

Determinism: shape `index` of split `split` under `seed` is drawn from
`np.random.default_rng([seed, crc32(split), 0, index])`, and its category from a per-block
shuffle `np.random.default_rng([seed, crc32(split), 1, index // C]).permutation(C)` over the C
selected categories, so every block of C consecutive shapes holds each category once (a uniform
mix) and a shape depends only on (seed, split, index, categories) — not on how many shapes are
made, in which order, or in how many processes.
"""

from __future__ import annotations

import os
import time
import zlib
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.affordances import AFFORDANCES
from xpoint.data.synth.categories import PART_NAMES, get_recipe, resolve_categories
from xpoint.data.synth.labels import propagate
from xpoint.data.synth.parts import Part, PartPoints, sample_parts, to_trimesh
from xpoint.data.synth.recipe import evaluate
from xpoint.errors import UsageError, check_at_least

GENERATOR = "xpoint.data.synth"


@dataclass(frozen=True)
class SynthShape:
    """One synthetic shape with known affordance regions.

    Attributes:
        points: (N, 3) float32, metres, y up, centred on the bounding box.
        labels: (N, 18) float32 soft scores in [0, 1], canonical affordance order.
        part_id: (N,) int64 index into `part_names`.
        part_names: the category's part names.
        category: the category name.
        shape_id: e.g. "synth-train-000042" (or "synth-<category>" from `generate_shape`).
        normals: (N, 3) float32 unit outward normals of the faces the points lie on.
        regions: affordance -> (N,) bool core mask (where the score is exactly 1 by design).
    """

    points: np.ndarray
    labels: np.ndarray
    part_id: np.ndarray
    part_names: tuple[str, ...]
    category: str
    shape_id: str
    normals: np.ndarray
    regions: dict[str, np.ndarray] = field(default_factory=dict)


def _as_generator(rng: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise TypeError(f"rng must be a numpy Generator or an int seed, got {type(rng).__name__}")


def build_parts(category: str, rng: np.random.Generator | int) -> list[Part]:
    """The parts of one object of `category`, centred on their bounding box (metres, y up).

    Checks that the recipe uses only its own part names and affordances.
    """
    recipe = get_recipe(category)
    rng = _as_generator(rng)
    parts = recipe.build(rng)
    for p in parts:
        if p.name not in recipe.part_names:
            raise RuntimeError(f"recipe {category}: part {p.name!r} not in {recipe.part_names}")
        extra = set(p.regions) - set(recipe.affordances)
        if extra:
            raise RuntimeError(
                f"recipe {category}: part {p.name!r} labels {sorted(extra)}, "
                f"not among {recipe.affordances}"
            )
    return parts


def build_mesh(category: str, rng: np.random.Generator | int):
    """One object of `category` as a `trimesh.Trimesh` (its parts concatenated, not centred).

    With the same seed this is the mesh `generate_shape(category, seed)` samples.
    """
    return to_trimesh(build_parts(category, rng))


def generate_shape(
    category: str,
    rng: np.random.Generator | int,
    num_points: int = 2048,
    shape_id: str | None = None,
) -> SynthShape:
    """Make one labelled shape of `category`.

    Args:
        category: one of `CATEGORIES`.
        rng: a numpy Generator (consumed) or an int seed.
        num_points: N, exactly this many points.
        shape_id: stored on the result (default "synth-<category>").

    Returns:
        SynthShape with points (N, 3), labels (N, 18), part_id (N,), normals (N, 3), regions.
    """
    if int(num_points) < 1:
        raise UsageError(f"num_points must be >= 1, got {num_points}")
    recipe = get_recipe(category)
    rng = _as_generator(rng)
    parts = build_parts(category, rng)
    sample = sample_parts(parts, int(num_points), rng)
    n = len(sample.points)
    order = np.argsort(sample.part, kind="stable")
    bounds = np.searchsorted(sample.part[order], np.arange(len(parts) + 1))
    name_to_id = {name: i for i, name in enumerate(recipe.part_names)}
    part_id = np.asarray([name_to_id[p.name] for p in parts], dtype=np.int64)[sample.part]
    cores: dict[str, np.ndarray] = {a: np.zeros(n, dtype=bool) for a in recipe.affordances}
    for i, p in enumerate(parts):
        idx = order[bounds[i] : bounds[i + 1]]
        if not p.regions or len(idx) == 0:
            continue
        pts = PartPoints(
            sample.points[idx], sample.normals[idx], sample.local[idx], sample.tag[idx]
        )
        for aff, pred in p.regions.items():
            cores[aff][idx[evaluate(pred, pts)]] = True
    lo, hi = sample.points.min(axis=0), sample.points.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    base = max(rng.uniform(0.05, 0.08) * diag, 2.5 * np.sqrt(sample.area / n))
    widths = {a: base * rng.uniform(0.8, 1.25) for a in recipe.affordances}
    # tags are only comparable within a part, and parts are told apart by index
    labels = propagate(
        sample.points,
        sample.normals,
        cores,
        widths,
        part=sample.part,
        tag=sample.tag,
        face_vertices=sample.face_vertices,
    )
    points = (sample.points - 0.5 * (lo + hi)).astype(np.float32)
    return SynthShape(
        points=points,
        labels=labels,
        part_id=part_id,
        part_names=recipe.part_names,
        category=category,
        shape_id=shape_id if shape_id is not None else f"synth-{category}",
        normals=sample.normals.astype(np.float32),
        regions={a: m for a, m in cores.items()},
    )


# ----------------------------------------------------------------------------- splits


def split_stream(split: str) -> int:
    """The stream number of a split name (CRC-32 of its UTF-8 bytes: stable across runs)."""
    return zlib.crc32(split.encode("utf-8"))


def shape_category(seed: int, split: str, index: int, categories: Sequence[str]) -> str:
    """The category of shape `index`: a per-block shuffle, each block of C holds each once."""
    c = len(categories)
    perm = np.random.default_rng([seed, split_stream(split), 1, index // c]).permutation(c)
    return categories[int(perm[index % c])]


def split_shape(
    seed: int,
    split: str,
    index: int,
    num_points: int = 2048,
    categories: Sequence[str] | None = None,
) -> SynthShape:
    """Shape `index` of a split, exactly as `generate_split` makes it."""
    cats = resolve_categories(categories)
    rng = np.random.default_rng([seed, split_stream(split), 0, index])
    return generate_shape(
        shape_category(seed, split, index, cats),
        rng,
        num_points,
        shape_id=f"synth-{split}-{index:06d}",
    )


def _make_chunk(
    args: tuple[int, str, list[int], int, tuple[str, ...]],
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, str, str]]:
    """Shapes `indices` of a split as (points, labels, part_id, shape_id, category) tuples
    (only what a split keeps, so little crosses the process boundary)."""
    seed, split, indices, num_points, cats = args
    out = []
    for i in indices:
        s = split_shape(seed, split, i, num_points, cats)
        out.append((s.points, s.labels, s.part_id, s.shape_id, s.category))
    return out


def generate_split(
    n: int,
    seed: int,
    split: str = "train",
    num_points: int = 2048,
    categories: Sequence[str] | None = None,
    workers: int = 1,
) -> dict[str, np.ndarray]:
    """Make `n` shapes of a split.

    Args:
        n: number of shapes S.
        seed: the benchmark seed.
        split: the split name (its own random streams).
        num_points: N points per shape.
        categories: which categories (default all of `CATEGORIES`), mixed uniformly.
        workers: processes to use (results are identical for any number).

    Returns:
        dict with coords (S, N, 3) float32, labels (S, N, 18) float32, part_id (S, N) int64,
        shape_id (S,) str, category (S,) str.
    """
    if int(n) < 0:
        raise UsageError(f"number of shapes must be >= 0, got {n}")
    if int(num_points) < 1:
        raise UsageError(f"num_points must be >= 1, got {num_points}")
    if int(workers) < 1:
        raise UsageError(f"workers must be >= 1, got {workers}")
    cats = resolve_categories(categories)
    n, num_points = int(n), int(num_points)
    coords = np.empty((n, num_points, 3), dtype=np.float32)
    labels = np.empty((n, num_points, len(AFFORDANCES)), dtype=np.float32)
    part_id = np.empty((n, num_points), dtype=np.int64)
    shape_id, category = [""] * n, [""] * n
    chunk = max(1, min(64, n // (4 * int(workers)) or 1))
    jobs = [
        (int(seed), split, list(range(s, min(n, s + chunk))), num_points, cats)
        for s in range(0, n, chunk)
    ]
    if int(workers) == 1 or n <= chunk:
        results: Iterable[Any] = map(_make_chunk, jobs)
        pool = None
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(int(workers))
        results = pool.imap(_make_chunk, jobs)
    try:
        for job, shapes in zip(jobs, results, strict=True):
            for i, (pts, lab, pid, sid, cat) in zip(job[2], shapes, strict=True):
                coords[i], labels[i], part_id[i], shape_id[i], category[i] = pts, lab, pid, sid, cat
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {
        "coords": coords,
        "labels": labels,
        "part_id": part_id,
        "shape_id": np.asarray(shape_id, dtype=str),
        "category": np.asarray(category, dtype=str),
    }


# ----------------------------------------------------------------------------- files


def write_benchmark(
    out_dir: str | os.PathLike[str],
    n_train: int = 1000,
    n_val: int = 200,
    num_points: int = 2048,
    seed: int = 0,
    pickle: bool = False,
    categories: Sequence[str] | None = None,
    overwrite: bool = False,
    workers: int = 1,
) -> dict[str, Any]:
    """Write the synthetic benchmark: DIR/train.h5 and DIR/val.h5 (xpoint HDF5 format).

    With `pickle`, also DIR/full_shape_train_data.pkl and DIR/full_shape_val_data.pkl in the
    official 3D-AffordanceNet structure. A split with 0 shapes is not written. Existing files
    are refused (UsageError naming them) unless `overwrite`; each file is written atomically.

    Returns:
        A JSON-able summary: out, seed, num_points, categories, per split its shapes, category
        counts and files, seconds, shapes_per_second.
    """
    from xpoint.data.h5 import write_dataset

    out = Path(out_dir)
    cats = resolve_categories(categories)
    check_at_least("num_points", num_points, 1)
    check_at_least("n_train", n_train, 0)
    check_at_least("n_val", n_val, 0)
    sizes = {"train": int(n_train), "val": int(n_val)}
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    files = {
        split: [out / f"{split}.h5"] + ([out / f"full_shape_{split}_data.pkl"] if pickle else [])
        for split, n in sizes.items()
        if n > 0
    }
    if not overwrite:
        existing = [str(p) for paths in files.values() for p in paths if p.exists()]
        if existing:
            raise UsageError(f"{', '.join(existing)} exists; pass --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    summary: dict[str, Any] = {
        "out": str(out),
        "seed": int(seed),
        "num_points": int(num_points),
        "categories": list(cats),
        "splits": {},
    }
    for split, paths in files.items():
        data = generate_split(sizes[split], seed, split, num_points, cats, workers=workers)
        provenance = {
            "source": "synthetic",
            "generator": GENERATOR,
            "seed": int(seed),
            "split": split,
            "categories": list(cats),
            "part_names": {c: list(PART_NAMES[c]) for c in cats},
        }
        write_dataset(
            paths[0],
            data["coords"],
            data["labels"],
            list(data["shape_id"]),
            list(data["category"]),
            part_id=data["part_id"],
            provenance=provenance,
            overwrite=overwrite,
        )
        if pickle:
            from xpoint.data.pickles import write_full_shape_pickle

            write_full_shape_pickle(
                paths[1],
                data["coords"],
                data["labels"],
                list(data["shape_id"]),
                list(data["category"]),
            )
        counts = Counter(data["category"].tolist())
        summary["splits"][split] = {
            "shapes": sizes[split],
            "files": [str(p) for p in paths],
            "categories": {c: counts.get(c, 0) for c in cats},
        }
    seconds = time.perf_counter() - start
    total = sum(sizes[s] for s in files)
    summary["seconds"] = round(seconds, 3)
    summary["shapes_per_second"] = round(total / seconds, 1) if seconds > 0 else None
    return summary
