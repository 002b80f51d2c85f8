"""Add the shape test's calibration to a projected checkpoint, changing nothing else.

    OMP_NUM_THREADS=2 python studies/recalibrate_familiarity.py \\
        --model examples/models/xpointnet_pn2_synth.pt --data data/synth [--out OUT]

A checkpoint projected before calibration record version 2 has the three point tests' calibration
(`ckpt["projection"]["familiarity_calibration"]`) but no shape test. This rebuilds the run's
projection set from the checkpoint's config and `--data` (`xpoint.train.projection_set`: the
training split without the selection holdout, at the model's input size), calibrates the shape
test on it (`xpoint.explain.shape_familiarity.calibrate_shapes_on_dataset`, exactly what
`xpoint project` now does) and writes the record back with `version` 2. The weights, the
prototypes and the point tests' calibration are left as they are (checked before writing).
Without this, `xpoint explain` calibrates the shape test lazily on the training shapes the
checkpoint records (`familiarity.lazy_shape_calibration`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def recalibrate(model_path: str, data: str, out: str | None = None) -> Path:
    """Add the shape calibration to `model_path` (written to `out`, default in place)."""
    import torch

    from xpoint.checkpoint import load_checkpoint, load_model, write_checkpoint_dict
    from xpoint.config import from_dict
    from xpoint.errors import UsageError
    from xpoint.explain.familiarity import CALIBRATION_VERSION
    from xpoint.explain.shape_familiarity import calibrate_shapes_on_dataset
    from xpoint.train import projection_set

    model, loaded = load_model(model_path, "cpu")
    ckpt = dict(load_checkpoint(model_path))
    projection = dict(ckpt.get("projection") or {})
    stored = dict(projection.get("familiarity_calibration") or {})
    if not stored:
        raise UsageError(f"{model_path}: no familiarity calibration to add to (project it first)")
    dataset = projection_set(from_dict(dict(loaded["config"])), data)
    recorded = (projection.get("projection_set") or {}).get("shapes")
    if recorded is not None and int(recorded) != len(dataset):
        raise UsageError(
            f"{data}: the projection set has {len(dataset)} shapes, the checkpoint records "
            f"{recorded}: not the data this model was projected on"
        )
    shape = calibrate_shapes_on_dataset(model, dataset)
    if shape is None:
        raise UsageError(f"{data}: too few shapes to calibrate the shape test")
    before = {k: v.clone() for k, v in ckpt["state_dict"].items()}
    stored["shape"] = shape.to_record()
    stored["version"] = CALIBRATION_VERSION
    projection["familiarity_calibration"] = stored
    ckpt["projection"] = projection
    assert all(torch.equal(before[k], v) for k, v in ckpt["state_dict"].items())
    path = write_checkpoint_dict(out or model_path, ckpt)
    print(
        f"{path}: shape test calibrated on {shape.shapes} projection-set shapes "
        f"({int(shape.groups.numel())} bank entries, blocks {', '.join(shape.blocks)}), "
        f"threshold {shape.threshold:.4f} (held-out 0.5/0.9/0.99 quantiles "
        f"{', '.join(f'{v:.3f}' for v in shape.held_out)})"
    )
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", default=str(ROOT / "data/synth"), help="the run's data folder")
    ap.add_argument("--out", default=None, help="write here instead of in place")
    args = ap.parse_args()
    recalibrate(args.model, args.data, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
