"""Which score finds a shape's up axis (`--up auto`)? Measured on synthetic shapes: by default
the training-split shapes the xpoint model never trained on (the selection holdout its
checkpoint records), with `--split val` the validation split (neither the xpoint model nor the
up-axis classifier trained or selected on it). Never on real objects.

    OMP_NUM_THREADS=1 python bench/bench_orientation.py [--model M] [--data data/synth] \
        [--shapes 40] [--seed 0] [--split holdout|val] [--up-model F] [--only-classifier]

Every holdout shape is turned so that each of the six axes in turn is its up direction, after a
random yaw and a tilt of up to 10 degrees (as `bench/bench_realworld.py` turns real objects);
`--up auto`'s six candidates are run on each, and each score below picks one. The table gives
how often each score picks the true up axis. Scores (higher = chosen):

- `current`: `explain.explanation.orientation_score` (familiar share + 0.01 x mean best log
  similarity).
- `feature`: minus the mean of the familiarity feature test's statistic (the distance of a
  point's feature to training features, pooled over its neighbours): the orientation whose
  features look most like training features.
- `confidence`: the mean over points of the largest class probability.
- `similarity`: the mean best log similarity to a non-flat prototype (clipped at -10).
- `classifier`: the up-axis classifier's probability (`xpoint.orientation`, `--up-model`,
  default the shipped `examples/models/up_axis_synth.pt`; what `--up auto` uses). It trained on
  90 % of the training split, so only `--split val` measures it on unseen shapes (with the
  default split its row is marked). `--only-classifier` skips the xpoint model's scores (fast).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


def _scores(fw: object) -> dict[str, float]:
    from xpoint.explain.explanation import orientation_score

    logits = np.asarray(fw.logits)  # type: ignore[attr-defined]
    z = logits - logits.max(1, keepdims=True)
    p = np.exp(z) / np.exp(z).sum(1, keepdims=True)
    logq = np.clip(np.nan_to_num(fw.logq, neginf=-10.0), -10.0, 0.0)  # type: ignore[attr-defined]
    feature = fw.feature_stat  # type: ignore[attr-defined]
    return {
        "current": orientation_score(fw),  # type: ignore[arg-type]
        "feature": float(-np.mean(feature)) if feature is not None else float("nan"),
        "confidence": float(p.max(1).mean()),
        "similarity": float(logq.mean()),
    }


def _shapes(args: argparse.Namespace, ckpt: dict) -> tuple[list[np.ndarray], list[str], str]:
    """The y-up shapes to turn, their categories, and what they are."""
    from xpoint.data.h5 import read_split

    if args.split == "val":
        path = Path(args.data) / "val.h5"
        import h5py

        with h5py.File(path) as f:
            total = len(f["coords"])
        pick = np.linspace(0, total - 1, min(args.shapes, total)).round().astype(int)
        split = read_split(path, pick)
        return list(split["coords"]), split["category"], f"{len(pick)} val shapes ({path})"
    indices = sorted(ckpt["provenance"]["data"]["selection"]["indices"])
    pick = np.linspace(0, len(indices) - 1, min(args.shapes, len(indices))).round().astype(int)
    chosen = [indices[i] for i in pick]
    split = read_split(Path(args.data) / "train.h5", chosen)
    return list(split["coords"]), split["category"], f"{len(chosen)} selection-holdout shapes"


def main(argv: list[str] | None = None) -> int:
    from bench_realworld import tilt_yaw

    from xpoint.checkpoint import load_model
    from xpoint.data.orient import CANDIDATE_UPS, rotation_to_y_up
    from xpoint.explain.explanation import ExplainOptions, _forward_batch, _oriented
    from xpoint.explain.familiarity import calibration_for
    from xpoint.explain.preparation import _prepare, model_num_points
    from xpoint.orientation.classify import load_up_classifier

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "examples/models/xpointnet_pn2_synth.pt"))
    ap.add_argument("--data", default=str(ROOT / "data/synth"))
    ap.add_argument("--shapes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", choices=("holdout", "val"), default="holdout")
    ap.add_argument("--up-model", default=None, help="up-axis model (default: the shipped one)")
    ap.add_argument("--only-classifier", action="store_true", help="skip the model's scores")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    model, ckpt = load_model(args.model)
    shapes, categories, what = _shapes(args, ckpt)
    per_category: dict[str, list[int]] = {}
    clf = load_up_classifier(args.up_model)
    rng = np.random.default_rng(args.seed)
    opt = ExplainOptions(up="auto")
    n = model_num_points(ckpt)
    calibration = calibration_for(model, ckpt)
    hits: dict[str, int] = {}
    total = 0
    classifier = "classifier" + (" (trained on most of these shapes)" * (args.split != "val"))
    for y_up, category in zip(shapes, categories):
        y_up = np.asarray(y_up, dtype=np.float64)
        for true_up in CANDIDATE_UPS:
            pts = y_up @ tilt_yaw(rng).T @ rotation_to_y_up(true_up)  # file frame, up = true_up
            prep = _prepare(pts.astype(np.float32), "shape", None, opt, n).prep
            per: dict[str, list[float]] = {}
            if not args.only_classifier:
                xyz = np.stack([_oriented(prep, u).points for u in CANDIDATE_UPS])
                fws = _forward_batch(model, ckpt, xyz, "cpu", calibration, None)
                per = {k: [_scores(fw)[k] for fw in fws] for k in _scores(fws[0])}
            per[classifier] = list(clf.probabilities(prep.points))
            for name, values in per.items():
                chosen = CANDIDATE_UPS[int(np.argmax(values))]
                hits[name] = hits.get(name, 0) + int(chosen == true_up)
                if name == classifier:
                    per_category.setdefault(category, []).append(int(chosen == true_up))
            total += 1
    print(f"command: OMP_NUM_THREADS=1 python {' '.join(map(shlex.quote, sys.argv))}")
    print(f"model: {args.model}\nup-axis model: {clf.path}")
    print(f"{what} x 6 up axes (random yaw, tilt <= 10 deg)\n")
    print(f"{'score':<12}  {'right up axis':>14}")
    for name, h in hits.items():
        print(f"{name:<12}  {h:>5} / {total:<4} {100 * h / total:5.1f} %")
    print(f"\n{classifier} by category (right of inputs):")
    print("  ".join(f"{c} {sum(v)}/{len(v)}" for c, v in sorted(per_category.items())))
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
