"""The development set of shape-level familiarity: what the OOD test was designed and tuned on.

    OMP_NUM_THREADS=1 python studies/ood_devset.py [--model M] [--data data/synth] [--json F]

Nothing here reads /work/shared/realworld (evaluation only, `bench/bench_realworld.py`).

* **ID** (should read familiar): the training split's *selection holdout* (the shapes of
  `train.h5` that training held out for model selection, so neither trained on nor in the
  projection set that calibrates familiarity) as they are, and perturbed as a real user's object
  would be: jitter, resampling to other point counts, a random yaw with a tilt of up to 10
  degrees, mild non-uniform density; and fresh shapes of the 23 categories drawn by the
  generator with a seed no split uses. A stress group beyond those (`STRESS`: a partial view,
  one side thinned to 20 %) is reported with and without.
* **OOD** (should read unfamiliar): the kinds `bench/bench_realworld.py` generates (noise, blob,
  sphere, plane, clusters) with other seeds, and proxies for real shapes of no known category:
  tori, random superquadrics, lumpy deformed spheres, random unions of primitives, extruded star
  prisms, stick figures of capsules, cones, helical tubes, and a bumpy terrain patch.

Prints, for every input group, the mean shape-level unfamiliar fraction with the model's
familiarity as it is (`explain_shapes`), which shape test failed, and the AUROC (OOD positive)
with the means. `--json` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_realworld import auroc, synthetic_ood, table  # noqa: E402  (reads no data)

N_RAW = 2048
"""Points of every generated input (what the bench generates too)."""
STRESS = ("one side thinned",)
"""ID groups beyond the brief's mild perturbations (a partial scan): shown, and reported both
outside and inside the ID aggregate."""
FRESH_SEED = 424_242
"""The generator seed of the fresh ID shapes (the benchmark's splits use 0)."""


# ------------------------------------------------------------------------ sampling helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) a uniformly random rotation."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _mesh_points(mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return np.asarray(pts, dtype=np.float64)


def _displaced_sphere(radius: Callable[[np.ndarray], np.ndarray], n: int, rng) -> np.ndarray:
    """Area-uniform points on the star-shaped surface r(d) * d of directions d (a mesh of a
    subdivided icosphere with displaced vertices, sampled by area)."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=4)
    d = np.asarray(ico.vertices)
    mesh = trimesh.Trimesh(d * radius(d)[:, None], ico.faces, process=False)
    return _mesh_points(mesh, n, rng)


# -------------------------------------------------------------------------- OOD generators


def torus(rng: np.random.Generator) -> np.ndarray:
    import trimesh

    major = 1.0
    minor = rng.uniform(0.1, 0.6)
    mesh = trimesh.creation.torus(major, minor, major_sections=64, minor_sections=32)
    pts = _mesh_points(mesh, N_RAW, rng) * rng.uniform(0.6, 1.4, 3)
    return pts @ random_rotation(rng).T


def superquadric(rng: np.random.Generator) -> np.ndarray:
    """|x/a|^(2/e) + |y/b|^(2/e) + |z/c|^(2/e) = 1 with random exponent e and axes."""
    e = rng.uniform(0.2, 3.0)
    axes = rng.uniform(0.3, 1.0, 3)

    def radius(d: np.ndarray) -> np.ndarray:
        s = (np.abs(d / axes) ** (2.0 / e)).sum(-1)
        return s ** (-e / 2.0)

    return _displaced_sphere(radius, N_RAW, rng) @ random_rotation(rng).T


def lumpy_sphere(rng: np.random.Generator) -> np.ndarray:
    """A sphere with a few smooth random bumps and dents (radius 1 + sum of Gaussian lobes)."""
    k = int(rng.integers(3, 9))
    centres = _unit(rng.normal(size=(k, 3)))
    amp = rng.uniform(-0.35, 0.6, k)
    width = rng.uniform(0.2, 0.6, k)

    def radius(d: np.ndarray) -> np.ndarray:
        cos = d @ centres.T
        return 1.0 + (amp * np.exp(-(1.0 - cos) / width**2)).sum(-1)

    return _displaced_sphere(lambda d: np.clip(radius(d), 0.2, None), N_RAW, rng)


def primitive_union(rng: np.random.Generator) -> np.ndarray:
    """3 to 6 random boxes, spheres, cylinders and capsules at random poses (no category's
    arrangement), sampled by area."""
    import trimesh

    parts = []
    for _ in range(int(rng.integers(3, 7))):
        kind = rng.integers(4)
        size = rng.uniform(0.1, 0.6, 3)
        if kind == 0:
            m = trimesh.creation.box(extents=size * 2)
        elif kind == 1:
            m = trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
        elif kind == 2:
            m = trimesh.creation.cylinder(radius=float(size[0]), height=float(size[1] * 3))
        else:
            m = trimesh.creation.capsule(radius=float(size[0] / 2), height=float(size[1] * 3))
        tf = np.eye(4)
        tf[:3, :3] = random_rotation(rng)
        tf[:3, 3] = rng.uniform(-0.8, 0.8, 3)
        m.apply_transform(tf)
        parts.append(m)
    return _mesh_points(trimesh.util.concatenate(parts), N_RAW, rng)


def star_prism(rng: np.random.Generator) -> np.ndarray:
    """A star polygon (5 to 9 spikes) extruded to a random height: side walls and both caps,
    sampled by area."""
    spikes = int(rng.integers(5, 10))
    inner = rng.uniform(0.25, 0.7)
    height = rng.uniform(0.1, 1.5)
    ang = np.arange(2 * spikes) * np.pi / spikes
    rad = np.where(np.arange(2 * spikes) % 2 == 0, 1.0, inner)
    poly = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    a, b = poly, np.roll(poly, -1, axis=0)
    edge_len = np.linalg.norm(b - a, axis=1)
    tri_area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])  # fan from the centre
    side, cap = edge_len.sum() * height, tri_area.sum()
    n_side = int(round(N_RAW * side / (side + 2 * cap)))
    e = rng.choice(len(a), n_side, p=edge_len / edge_len.sum())
    t = rng.uniform(0, 1, n_side)[:, None]
    wall = np.c_[a[e] + t * (b[e] - a[e]), rng.uniform(-height / 2, height / 2, n_side)]
    n_cap = N_RAW - n_side
    f = rng.choice(len(a), n_cap, p=tri_area / tri_area.sum())
    u, v = rng.uniform(0, 1, (2, n_cap))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    xy = u[:, None] * a[f] + v[:, None] * b[f]
    z = np.where(rng.uniform(0, 1, n_cap) < 0.5, -height / 2, height / 2)
    pts = np.r_[wall, np.c_[xy, z]]
    return pts @ random_rotation(rng).T


def stick_figure(rng: np.random.Generator) -> np.ndarray:
    """A torso capsule with a head sphere and four limb capsules at random angles (a crude
    articulated body: not one of the categories)."""
    import trimesh

    parts = [trimesh.creation.capsule(radius=0.18, height=0.7)]
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.16)
    head.apply_translation([0, 0, 0.75])
    parts.append(head)
    for side, z in ((1, 0.3), (-1, 0.3), (1, -0.45), (-1, -0.45)):
        limb = trimesh.creation.capsule(radius=0.06, height=rng.uniform(0.5, 0.8))
        tilt = np.deg2rad(rng.uniform(10, 80)) * side
        rot = trimesh.transformations.rotation_matrix(tilt, [1, 0, 0])
        limb.apply_transform(rot)
        limb.apply_translation([0, side * 0.25, z - (0.3 if z < 0 else 0)])
        parts.append(limb)
    pts = _mesh_points(trimesh.util.concatenate(parts), N_RAW, rng)
    return pts @ random_rotation(rng).T if rng.uniform() < 0.5 else pts[:, [1, 2, 0]]


def cone(rng: np.random.Generator) -> np.ndarray:
    import trimesh

    m = trimesh.creation.cone(radius=rng.uniform(0.2, 1.0), height=rng.uniform(0.3, 2.0))
    return _mesh_points(m, N_RAW, rng) @ random_rotation(rng).T


def helix(rng: np.random.Generator) -> np.ndarray:
    """A tube of radius 0.05-0.15 around a helix of 2 to 5 turns."""
    turns = rng.uniform(2, 5)
    t = rng.uniform(0, 2 * np.pi * turns, N_RAW)
    pitch = rng.uniform(0.1, 0.4)
    centre = np.c_[np.cos(t), np.sin(t), pitch * t / (2 * np.pi)]
    tangent = _unit(np.c_[-np.sin(t), np.cos(t), np.full_like(t, pitch / (2 * np.pi))])
    normal = np.c_[np.cos(t), np.sin(t), np.zeros_like(t)]
    binormal = np.cross(tangent, normal)
    phi = rng.uniform(0, 2 * np.pi, N_RAW)[:, None]
    r = rng.uniform(0.05, 0.15)
    pts = centre + r * (np.cos(phi) * normal + np.sin(phi) * binormal)
    return pts @ random_rotation(rng).T


def terrain(rng: np.random.Generator) -> np.ndarray:
    """A bumpy height field over a square (a patch of ground: no object)."""
    xy = rng.uniform(-1, 1, (N_RAW, 2))
    k = int(rng.integers(3, 8))
    c = rng.uniform(-1, 1, (k, 2))
    h = (rng.uniform(-0.3, 0.3, k) * np.exp(-((xy[:, None] - c) ** 2).sum(-1) / 0.1)).sum(-1)
    return np.c_[xy[:, 0], h, xy[:, 1]]


SHAPE_KINDS: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    "torus": torus,
    "superquadric": superquadric,
    "lumpy sphere": lumpy_sphere,
    "primitive union": primitive_union,
    "star prism": star_prism,
    "stick figure": stick_figure,
    "cone": cone,
    "helix": helix,
    "terrain": terrain,
}


def ood_inputs(seed: int, per_kind: int) -> list[tuple[str, np.ndarray]]:
    """(kind, (2048, 3) points) for `per_kind` inputs of every OOD kind (module docstring)."""
    rng = np.random.default_rng([seed, 1])
    out = synthetic_ood(rng, per_kind)  # the bench's five kinds, its exact recipes
    for name, make in SHAPE_KINDS.items():
        out += [(name, make(rng)) for _ in range(per_kind)]
    return out


# --------------------------------------------------------------------------- ID inputs


def tilt_yaw(rng: np.random.Generator, max_tilt_deg: float = 10.0) -> np.ndarray:
    """A random yaw about +y, then a tilt of up to `max_tilt_deg` about a horizontal axis."""
    t = rng.uniform(0, 2 * np.pi)
    yaw = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    a = np.deg2rad(rng.uniform(0, max_tilt_deg))
    h = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(h), 0.0, np.sin(h)])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return (np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k) @ yaw


def perturbations(pts: np.ndarray, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """The perturbed copies of one ID shape (2048, 3) a real user's object would show."""
    scale = np.linalg.norm(pts - pts.mean(0), axis=1).max()
    out = [("jitter", pts + rng.normal(0, 0.01 * scale, pts.shape))]
    out.append(("resampled 700", pts[rng.choice(len(pts), 700, replace=False)]))
    out.append(("resampled 1400", pts[rng.choice(len(pts), 1400, replace=False)]))
    out.append(("yaw + tilt <= 10", pts @ tilt_yaw(rng).T))
    d = _unit(rng.normal(size=3))
    s = (pts - pts.mean(0)) @ d / scale  # in [-1, 1]
    keep = rng.uniform(0, 1, len(pts)) < 0.55 + 0.45 * (s + 1) / 2  # density 55 % .. 100 %
    out.append(("density gradient", pts[keep]))
    back = rng.uniform(0, 1, len(pts)) < np.where(s < -0.2, 0.2, 1.0)  # one side mostly gone
    out.append(("one side thinned", pts[back]))
    return out


def selection_holdout(data: Path, ckpt: dict) -> tuple[np.ndarray, list[str]]:
    """The raw (2048-point) shapes of `train.h5` the checkpoint's run held out for selection,
    and their categories. Falls back to re-deriving the split from the run's config."""
    import h5py

    from xpoint.config import from_dict
    from xpoint.train import _carve_selection, _resolve_data

    cfg = from_dict(dict(ckpt["config"]))
    splits = _carve_selection(_resolve_data(data, cfg), cfg)
    idx = sorted(splits.select_indices or [])
    with h5py.File(splits.train_file) as f:
        coords = np.stack([f["coords"][i] for i in idx]).astype(np.float64)
        cats = [c.decode() if isinstance(c, bytes) else str(c) for c in f["category"][idx]]
    return coords, cats


def fresh_shapes(per_category: int) -> list[tuple[str, np.ndarray]]:
    """`per_category` new shapes of every category from the generator (seed `FRESH_SEED`)."""
    from xpoint.data.synth import CATEGORIES, generate_shape

    out = []
    for i, c in enumerate(CATEGORIES):
        for j in range(per_category):
            rng = np.random.default_rng([FRESH_SEED, i, j])
            out.append((c, generate_shape(c, rng, N_RAW).points.astype(float)))
    return out


def id_inputs(data: Path, ckpt: dict, seed: int, fresh: int) -> list[tuple[str, np.ndarray]]:
    """(group, points) of every ID input (module docstring)."""
    coords, _ = selection_holdout(data, ckpt)
    rng = np.random.default_rng([seed, 2])
    out = [("holdout", p) for p in coords]
    for p in coords:
        out += perturbations(p, rng)
    out += [("fresh synthetic", p) for _, p in fresh_shapes(fresh)]
    return out


# ---------------------------------------------------------------------------- evaluation


def measure(model, ckpt, items: list[tuple[str, np.ndarray]]) -> list[dict]:
    """Explain every input (up='y') and keep its shape-level familiarity."""
    from xpoint.explain.explanation import explain_shapes

    ex = explain_shapes(model, ckpt, [p for _, p in items])
    out = []
    for (name, _), e in zip(items, ex):
        fam = e.familiarity
        out.append(
            {
                "input": name,
                "unfamiliar": fam.unfamiliar_fraction,
                "mostly_unfamiliar": fam.mostly_unfamiliar,
                "shape": getattr(fam, "shape", None),
            }
        )
    return out


def report(results: dict[str, list[dict]]) -> dict:
    """Print the per-input table and the AUROC; return the numbers."""
    rows = []
    for group, vals in results.items():
        kinds: dict[str, list[dict]] = {}
        for v in vals:
            kinds.setdefault(v["input"], []).append(v)
        for k, vs in kinds.items():
            u = [v["unfamiliar"] for v in vs]
            failed = sum(bool((v["shape"] or {}).get("failed")) for v in vs)
            hedged = sum(v["mostly_unfamiliar"] for v in vs)
            rows.append([group, k, len(vs), f"{np.mean(u):.3f}", f"{min(u):.3f}",
                         f"{max(u):.3f}", failed, hedged])  # fmt: skip
    print(table(rows, ["group", "input", "n", "mean unf.", "min", "max", "shape test", "hedged"]))
    oodv = np.array([v["unfamiliar"] for v in results["OOD"]])
    out: dict = {"rows": rows, "ood_mean": float(oodv.mean())}
    for label, ids in (
        ("ID without the stress group", [v for v in results["ID"] if v["input"] not in STRESS]),
        ("ID with the stress group", results["ID"]),
    ):
        idv = np.array([v["unfamiliar"] for v in ids])
        a = auroc(idv, oodv)
        print(f"AUROC OOD vs {label}: {a:.3f}  (OOD mean {oodv.mean():.3f}, n={len(oodv)}; "
              f"ID mean {idv.mean():.3f}, n={len(idv)})")  # fmt: skip
        out[label] = {"auroc": a, "id_mean": float(idv.mean()), "n": len(idv)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "examples/models/xpointnet_pn2_synth.pt"))
    ap.add_argument("--data", default=str(ROOT / "data/synth"), help="the run's data folder")
    ap.add_argument("--per-kind", type=int, default=6, help="OOD inputs per kind")
    ap.add_argument("--fresh", type=int, default=2, help="fresh synthetic shapes per category")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args()
    import torch

    from xpoint.checkpoint import load_model

    threads = os.environ.get("OMP_NUM_THREADS", "?")
    print(f"command: OMP_NUM_THREADS={threads} python {' '.join(map(shlex.quote, sys.argv))}")
    print(f"model: {args.model}  torch threads: {torch.get_num_threads()}")
    t0 = time.perf_counter()
    model, ckpt = load_model(args.model, "cpu")
    groups = {
        "ID": id_inputs(Path(args.data), ckpt, args.seed, args.fresh),
        "OOD": ood_inputs(args.seed, args.per_kind),
    }
    results = {g: measure(model, ckpt, items) for g, items in groups.items()}
    out = report(results)
    print(f"total {time.perf_counter() - t0:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
