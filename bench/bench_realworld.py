"""Does `xpoint explain` hold up on real objects? Category consistency, `--up auto`, OOD.

    xpoint data synth --out data/synth --train 800 --val 200 --seed 0      # once
    OMP_NUM_THREADS=2 python bench/bench_realworld.py [--model M] [--val data/synth/val.h5]

The real objects in /work/shared/realworld are EVALUATION ONLY: nothing here tunes on them
(every threshold comes from the checkpoint's training shapes; the up-axis classifier, the
orientation score and the familiarity tests were designed on synthetic data). Prints three
tables:

(a) real objects turned to y-up with MANIFEST.json's `to_y_up`: the *category-consistent
    fraction* per object = of the points predicted as some affordance (No Label excluded),
    the share whose affordance is in the object's category set (`CATEGORY_AFFORDANCES`).
(a') the two noisy scans with each clean-up option.
(b) the same objects re-oriented (each of the six up directions, a random yaw, a random tilt of
    up to 10 degrees) and explained with `up="auto"`: the same fraction, and how often auto
    found the up direction (`--up-model`: the up-axis classifier's file, default the shipped
    one; `none`: the model's own familiarity score).
(c) OOD: the shape-level unfamiliar fraction (the points' tests and the shape test together,
    `xpoint.explain.familiarity`) of out-of-distribution inputs (synthetic noise,
    blobs, spheres, planes, clusters; the files in realworld/ood: noise, blob, bunny, human,
    scene) against in-distribution ones (synthetic val shapes; the real objects, y-up, with and
    without the two noisy scans): AUROC (OOD = positive), means.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

REALWORLD = Path(os.environ.get("XPOINT_REALWORLD", "/work/shared/realworld"))
SCANS = ("pcl_milk.pcd", "pcl_scene_mug_crop.pcd")


def auroc(neg: np.ndarray, pos: np.ndarray) -> float:
    """P(score of a positive > a negative), ties counted half (Mann-Whitney)."""
    neg, pos = np.asarray(neg, float), np.asarray(pos, float)
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(neg) * len(pos)))


def consistent_fraction(expl, category: str) -> float:
    from xpoint.affordances import CATEGORY_AFFORDANCES, CLASS_NAMES, NO_LABEL_INDEX

    allowed = {CLASS_NAMES.index(a) for a in CATEGORY_AFFORDANCES[category]}
    pred = np.asarray(expl.predicted)
    pred = pred[pred != NO_LABEL_INDEX]
    return float(np.isin(pred, list(allowed)).mean()) if pred.size else 1.0


def real_objects() -> list[dict]:
    from xpoint.data.shapes import load_shape

    man = json.loads((REALWORLD / "objects" / "MANIFEST.json").read_text())
    out = []
    for o in man["objects"]:
        pts = load_shape(REALWORLD / "objects" / o["file"]).points
        pts = pts[np.isfinite(pts).all(axis=1)]
        y_up = pts @ np.asarray(o["to_y_up"], dtype=np.float64).T
        out.append({"file": o["file"], "category": o["category"], "y_up": y_up})
    return out


def synthetic_ood(rng: np.random.Generator, per_kind: int) -> list[tuple[str, np.ndarray]]:
    out = []
    for _ in range(per_kind):
        out.append(("noise", rng.uniform(-1, 1, (2048, 3))))
        out.append(("blob", rng.normal(size=(2048, 3)) * rng.uniform(0.5, 1.5, 3)))
        v = rng.normal(size=(2048, 3))
        out.append(("sphere", v / np.linalg.norm(v, axis=1, keepdims=True)))
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        plane = np.c_[rng.uniform(-1, 1, (2048, 2)), rng.normal(0, 0.005, 2048)] @ q.T
        out.append(("plane", plane))
        k = int(rng.integers(3, 8))
        centres = rng.uniform(-1, 1, (k, 3))
        out.append(("clusters", centres[rng.integers(0, k, 2048)] + rng.normal(0, 0.05, (2048, 3))))
    return out


def tilt_yaw(rng: np.random.Generator, max_tilt_deg: float = 10.0) -> np.ndarray:
    """A random yaw about +y followed by a tilt of up to `max_tilt_deg` about a random
    horizontal axis."""
    t = rng.uniform(0, 2 * np.pi)
    yaw = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    axis = np.array([np.cos(rng.uniform(0, 2 * np.pi)), 0.0, 0.0])
    axis[2] = np.sqrt(max(0.0, 1 - axis[0] ** 2))
    a = np.deg2rad(rng.uniform(0, max_tilt_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    tilt = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    return tilt @ yaw


def table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "examples/models/xpointnet_pn2_synth.pt"))
    ap.add_argument("--val", default=str(ROOT / "data/synth/val.h5"))
    ap.add_argument("--val-shapes", type=int, default=100, help="synthetic val shapes used")
    ap.add_argument("--per-kind", type=int, default=5, help="synthetic OOD inputs per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the numbers here")
    ap.add_argument("--parts", default="asbc", help="which tables: any of a, s, b, c")
    ap.add_argument(
        "--up-model",
        default=None,
        help="(b): the up-axis model --up auto asks (default: the shipped one; 'none': the "
        "model's own familiarity score, as before the classifier)",
    )
    args = ap.parse_args()
    import torch

    from xpoint.checkpoint import load_model

    threads = os.environ.get("OMP_NUM_THREADS", "?")
    print(f"command: OMP_NUM_THREADS={threads} python {' '.join(map(shlex.quote, sys.argv))}")
    print(f"model: {args.model}  torch threads: {torch.get_num_threads()}")
    t_start = time.perf_counter()
    model, ckpt = load_model(args.model, "cpu")
    rng = np.random.default_rng(args.seed)
    objs = real_objects()
    results: dict = {}

    if "a" in args.parts:
        results["y_up"] = part_a(model, ckpt, objs)
    if "s" in args.parts:
        results["scans"] = part_s(model, ckpt, objs)
    if "b" in args.parts:
        results["auto"] = part_b(model, ckpt, objs, rng, args.up_model)
    if "c" in args.parts:
        results["ood"] = part_c(model, ckpt, objs, np.random.default_rng(args.seed + 1), args)
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def part_a(model, ckpt, objs: list[dict]) -> dict:
    """(a) the objects turned to y-up, up='y'."""
    from xpoint.explain.explanation import explain_shapes

    ex = explain_shapes(model, ckpt, [o["y_up"] for o in objs], names=[o["file"] for o in objs])
    rows, fr = [], []
    for o, e in zip(objs, ex):
        f = consistent_fraction(e, o["category"])
        fr.append(f)
        guess = ", ".join(f"{g.category} {100 * g.share:.0f}%" for g in e.looks_like[:2])
        rows.append([o["file"], o["category"], f"{f:.3f}",
                     f"{100 * e.familiarity.unfamiliar_fraction:.1f}%", guess])  # fmt: skip
    print("\n(a) real objects turned to y-up (MANIFEST to_y_up), up='y'")
    print(table(rows, ["object", "category", "consistent", "unfamiliar", "looks most like"]))
    print(f"mean category-consistent fraction: {np.mean(fr):.3f} over {len(fr)} objects "
          f"({sum(f >= 0.9 for f in fr)} of {len(fr)} at >= 0.9)")  # fmt: skip
    return {"mean": float(np.mean(fr)), "per_object": dict(zip([o["file"] for o in objs], fr))}


def part_s(model, ckpt, objs: list[dict]) -> dict:
    """(a') the two noisy scans with each clean-up option (reported, nothing chosen)."""
    from xpoint.explain.explanation import explain_shapes

    scans = [o for o in objs if o["file"] in SCANS]
    settings = {
        "none": {},
        "--remove-outliers": {"remove_outliers": True},
        "--largest-cluster": {"largest_cluster": True},
        "--remove-outliers --largest-cluster": {"remove_outliers": True, "largest_cluster": True},
    }
    rows, out = [], {}
    for label, kw in settings.items():
        ex = explain_shapes(model, ckpt, [o["y_up"] for o in scans], **kw)
        fr = [consistent_fraction(e, o["category"]) for o, e in zip(scans, ex)]
        out[label] = dict(zip([o["file"] for o in scans], fr))
        rows.append([label] + [f"{f:.3f}" for f in fr])
    print("\n(a') the two scans, y-up, with the clean-up options")
    print(table(rows, ["options"] + [o["file"] for o in scans]))
    return out


def part_b(model, ckpt, objs: list[dict], rng: np.random.Generator, up_model=None) -> dict:
    """(b) re-oriented, up='auto' (`up_model`: see --up-model)."""
    from xpoint.data.orient import CANDIDATE_UPS, rotation_to_y_up
    from xpoint.explain.explanation import explain_shapes

    inputs, meta = [], []
    for o in objs:
        for u in CANDIDATE_UPS:
            pts = o["y_up"] @ tilt_yaw(rng).T @ rotation_to_y_up(u)  # file frame with up = u
            inputs.append(pts)
            meta.append((o, u))
    ex = explain_shapes(model, ckpt, inputs, up="auto", up_model=up_model)
    per_obj: dict[str, list[float]] = {}
    found = 0
    uncertain = 0
    for (o, u), e in zip(meta, ex):
        per_obj.setdefault(o["file"], []).append(consistent_fraction(e, o["category"]))
        found += e.orientation.up == u
        uncertain += e.orientation.uncertain
    rows = [[k, f"{np.mean(v):.3f}", f"{min(v):.3f}"] for k, v in per_obj.items()]
    allf = [f for v in per_obj.values() for f in v]
    method = ex[0].orientation.method if ex else None
    used = f"{method}: {ex[0].orientation.up_model}" if method == "classifier" else method
    print("\n(b) the same objects, each up direction x random yaw x tilt <= 10 deg, up='auto'")
    print(f"    orientation chosen by: {used}")
    print(table(rows, ["object", "mean consistent", "worst"]))
    print(
        f"mean category-consistent fraction: {np.mean(allf):.3f} over {len(allf)} inputs; "
        f"auto found the up axis in {found} of {len(allf)} ({uncertain} flagged uncertain)"
    )
    return {"mean": float(np.mean(allf)), "found_up": found, "inputs": len(allf),
            "uncertain": uncertain, "method": method}  # fmt: skip


def part_c(model, ckpt, objs: list[dict], rng: np.random.Generator, args) -> dict:
    """(c) OOD vs ID unfamiliar fractions."""
    import h5py

    from xpoint.data.shapes import load_shape
    from xpoint.explain.explanation import explain_shapes

    with h5py.File(args.val) as f:
        idx = np.linspace(0, len(f["coords"]) - 1, args.val_shapes).round().astype(int)
        val = [f["coords"][i] for i in idx]
    ood = synthetic_ood(rng, args.per_kind)
    real_ood = []
    for p in sorted((REALWORLD / "ood").iterdir()):
        pts = load_shape(p).points
        real_ood.append((p.stem, pts[np.isfinite(pts).all(axis=1)]))
    groups = {
        "synthetic val": [("val", v) for v in val],
        "real objects, y-up": [(o["file"], o["y_up"]) for o in objs],
        "synthetic OOD": ood,
        "realworld/ood": real_ood,
    }
    unf: dict[str, list[tuple[str, float]]] = {}
    shape_failed: dict[str, list[bool]] = {}
    for g, items in groups.items():
        ex = explain_shapes(model, ckpt, [p for _, p in items])
        unf[g] = [(n, e.familiarity.unfamiliar_fraction) for (n, _), e in zip(items, ex)]
        shape_failed[g] = [bool((e.familiarity.shape or {}).get("failed")) for e in ex]
    rows = []
    for g, vals in unf.items():
        kinds: dict[str, list[float]] = {}
        failed: dict[str, int] = {}
        for (n, v), f in zip(vals, shape_failed[g]):
            key = n if g != "synthetic val" else "val"
            kinds.setdefault(key, []).append(v)
            failed[key] = failed.get(key, 0) + f
        for k, v in kinds.items():
            rows.append([g, k, len(v), f"{np.mean(v):.3f}", failed[k]])
    print("\n(c) shape-level unfamiliar fraction (up='y'; 'shape test': inputs failing it)")
    print(table(rows, ["group", "input", "n", "mean unfamiliar", "shape test"]))
    idv = [v for g in ("synthetic val", "real objects, y-up") for _, v in unf[g]]
    idv_clean = [v for _, v in unf["synthetic val"]] + [
        v for n, v in unf["real objects, y-up"] if n not in SCANS
    ]
    oodv = [v for g in ("synthetic OOD", "realworld/ood") for _, v in unf[g]]
    for label, neg in (("ID incl. the 2 scans", idv), ("ID, clean real objects", idv_clean)):
        print(f"AUROC OOD vs {label}: {auroc(np.array(neg), np.array(oodv)):.3f}  "
              f"(OOD mean {np.mean(oodv):.3f}, n={len(oodv)}; ID mean {np.mean(neg):.3f}, "
              f"n={len(neg)})")  # fmt: skip
    return {
        "auroc_clean": auroc(np.array(idv_clean), np.array(oodv)),
        "auroc_with_scans": auroc(np.array(idv), np.array(oodv)),
        "ood_mean": float(np.mean(oodv)),
        "id_mean_clean": float(np.mean(idv_clean)),
        "id_mean_with_scans": float(np.mean(idv)),
        "per_input": {g: v for g, v in unf.items()},
        "shape_failed": shape_failed,
    }


if __name__ == "__main__":
    sys.exit(main())
