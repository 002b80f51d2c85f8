"""Per-point results as files robots and point-cloud tools read: `points.npz` and `points.ply`.

`points.npz` (NumPy, one row per point of the original file, in the file's order):

- `points` (M, 3) float64: coordinates as in the file;
- `points_y_up` (M, 3) float64: the same turned to the model's +y-up frame (`rotation` @ p);
- `rotation` (3, 3): that rotation (identity for `--up y`);
- `predicted` (M,) int64: predicted class, an index into `class_names` (18 = no_label);
- `probabilities` (M, 18) float32: per-affordance probability, columns in `affordances` order;
- `familiar` (M,) bool: whether the model has a training case for the point;
- `similarity` (M,) float64: best normalised similarity of a non-flat prototype, in [0, 1];
- `top_prototype` (M,) int64: the prototype with the highest activation (-1: not finite);
- `class_names`, `affordances`: string arrays. Non-finite input points hold NaN / 18 / -1.

`points.ply` (ASCII, opens in MeshLab and CloudCompare): the finite points (file coordinates),
coloured by predicted affordance (the report palette; unfamiliar points grey), with the scalar
properties `predicted`, `familiar`, `similarity`, `top_prototype` and one `p_<affordance>`
per affordance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from xpoint.affordances import AFFORDANCES, CLASS_NAMES
from xpoint.data.orient import rotation_to_y_up
from xpoint.explain.palette import AFFORDANCE_COLORS

UNFAMILIAR_GREY = (150, 150, 150)


def _rgb(classes: np.ndarray, familiar: np.ndarray, palette: tuple[str, ...]) -> np.ndarray:
    table = np.array([[int(h[i : i + 2], 16) for i in (1, 3, 5)] for h in palette], dtype=np.uint8)
    rgb = table[np.clip(classes, 0, len(table) - 1)]
    rgb[~familiar] = UNFAMILIAR_GREY
    return rgb


def points_arrays(expl: Any) -> dict[str, np.ndarray]:
    """The arrays of `points.npz` (module docstring) for an `Explanation`."""
    up = expl.orientation.up if expl.orientation is not None else "y"
    rot = rotation_to_y_up(up)
    oriented = np.asarray(expl.points, dtype=np.float64)
    m = len(oriented)
    sim = expl.similarity if expl.similarity is not None else np.full(m, np.nan)
    top = expl.top_prototype if expl.top_prototype is not None else np.full(m, -1)
    return {
        "points": oriented @ rot,  # back to the file's frame (rot is orthogonal)
        "points_y_up": oriented,
        "rotation": rot,
        "predicted": np.asarray(expl.predicted, dtype=np.int64),
        "probabilities": np.asarray(expl.probabilities, dtype=np.float32),
        "familiar": np.asarray(expl.familiar, dtype=bool),
        "similarity": np.asarray(sim, dtype=np.float64),
        "top_prototype": np.asarray(top, dtype=np.int64),
        "class_names": np.asarray(CLASS_NAMES),
        "affordances": np.asarray(AFFORDANCES),
    }


def write_ply(path: Path, arrays: dict[str, np.ndarray], palette: tuple[str, ...]) -> int:
    """Write the ASCII PLY of the finite points; returns how many were written."""
    pts = arrays["points"]
    finite = np.isfinite(pts).all(axis=1)
    idx = np.flatnonzero(finite)
    rgb = _rgb(arrays["predicted"][idx], arrays["familiar"][idx], palette)
    props = ["predicted", "familiar", "similarity", "top_prototype"]
    header = (
        [
            "ply",
            "format ascii 1.0",
            "comment xpoint explain --save-points: per-point affordance predictions",
            f"element vertex {idx.size}",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "property int predicted",
            "property uchar familiar",
            "property float similarity",
            "property int top_prototype",
        ]
        + [f"property float p_{a}" for a in AFFORDANCES]
        + ["end_header"]
    )
    cols: list[np.ndarray] = [
        pts[idx].astype(np.float32),
        rgb.astype(np.int64),
        np.stack([arrays[k][idx].astype(np.float64) for k in props], axis=1),
        arrays["probabilities"][idx].astype(np.float32),
    ]
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write("\n".join(header) + "\n")
        for i in range(idx.size):
            x, y, z = cols[0][i]
            r, g, b = cols[1][i]
            pr, fa, si, tp = cols[2][i]
            probs = " ".join(f"{v:.4f}" for v in cols[3][i])
            f.write(
                f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b} {int(pr)} {int(fa)} {si:.4f} {int(tp)} "
                f"{probs}\n"
            )
    return int(idx.size)


def write_points_files(expl: Any, out_dir: str | Path) -> dict[str, Path]:
    """Write points.npz and points.ply into `out_dir`, record them in `expl.points_files` (and
    its JSON), and return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = points_arrays(expl)
    named: dict[str, Any] = dict(arrays)  # name -> array (no name is one of savez's options)
    np.savez_compressed(out / "points.npz", **named)
    written = write_ply(out / "points.ply", arrays, AFFORDANCE_COLORS)
    expl.points_files = {
        "npz": "points.npz",
        "ply": "points.ply",
        "npz_arrays": sorted(arrays),
        "ply_points": written,
        "ply_properties": ["x", "y", "z", "red", "green", "blue", "predicted", "familiar",
                           "similarity", "top_prototype"] + [f"p_{a}" for a in AFFORDANCES],
        "doc": "see xpoint.explain.points_export",
    }  # fmt: skip
    expl.refresh()
    return {"npz": out / "points.npz", "ply": out / "points.ply"}
