"""The report's prototype gallery: per prototype its class, μ, σ, and the training patch it was
projected onto (from the checkpoint's projection record), as PNGs or small viewers.

PNGs go to `DIR/prototypes/prototype-<j>.png`, rendered once per model (a `done.json` records
the model's SHA-256), in the report's rendering processes and only through its `ReportFolder`.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from xpoint.affordances import CLASS_NAMES, NO_LABEL_INDEX
from xpoint.explain.palette import AFFORDANCE_COLORS

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.reports.report_pool import RenderPool

MARKER = "done.json"


def _tensor_np(x: Any, dtype: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy() if dtype != np.int64 else x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def prototype_gallery(model: Any, ckpt: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One entry per prototype: its class, μ, σ, projection source and top training examples.

    Entries carry arrays (`patch_coords`, `patch_heat`, `patch_index`) of the shape the prototype
    was projected onto (or its best example), or None when it was not projected.
    """
    protos = model.prototypes
    if protos is None:
        return []
    mu = protos.mu.detach().double().cpu().numpy()
    sigma = protos.sigma.detach().double().cpu().numpy()
    cls = protos.prototype_class.detach().cpu().numpy()
    names = list(getattr(model, "class_names", CLASS_NAMES))
    records = {
        int(r["prototype"]): r for r in ((ckpt.get("projection") or {}).get("prototypes") or [])
    }
    gallery = []
    for j in range(int(mu.shape[0])):
        rec = records.get(j) or {}
        c = int(cls[j])
        entry: dict[str, Any] = {
            "prototype": j,
            "class": names[c] if 0 <= c < len(names) else "shared",
            "color": AFFORDANCE_COLORS[c if 0 <= c < len(CLASS_NAMES) else NO_LABEL_INDEX],
            "mu": float(mu[j]),
            "sigma": float(sigma[j]),
            "projected": bool(rec.get("projected")),
            "activation": rec.get("best_activation_after"),
            "examples": [
                {
                    "shape_id": str(e["shape_id"]),
                    "category": str(e["category"]),
                    "activation": float(e["activation"]),
                    "point_index": int(e["point_index"]),
                }
                for e in rec.get("examples") or []
            ],
            "source": None,
            "patch_coords": None,
            "patch_heat": None,
            "patch_index": None,
        }
        shown = rec.get("source") or ((rec.get("examples") or [None])[0])
        if shown is not None and shown.get("coords") is not None:
            entry["source"] = {
                "shape_id": str(shown["shape_id"]),
                "category": str(shown["category"]),
                "point_index": int(shown["point_index"]),
            }
            entry["patch_coords"] = _tensor_np(shown["coords"], np.float32)
            entry["patch_heat"] = _tensor_np(shown["heatmap"], np.float32)
            entry["patch_index"] = _tensor_np(shown["patch"], np.int64)
        gallery.append(entry)
    return gallery


def _gallery_png(args: tuple[Path, str, dict[str, Any]]) -> str:
    from xpoint.reports.figures import render_values_png
    from xpoint.reports.report_folder import ReportFolder

    root, rel, entry = args
    src = entry["source"]
    with ReportFolder(root).writing(rel) as tmp:
        render_values_png(
            entry["patch_coords"],
            tmp,
            f"{src['category']} {src['shape_id']}, point {src['point_index']}",
            values=entry["patch_heat"],
            highlight=entry["patch_index"],
        )
    return rel


def render_gallery(
    folder: Any,
    gallery: list[dict[str, Any]],
    png: bool,
    model_sha: str,
    pool: cf.Executor | RenderPool,
) -> list[dict[str, str]]:
    """prototypes/prototype-<j>.png for every projected prototype (skipped when up to date).

    Args:
        folder: the `ReportFolder` (every write goes through it).
        pool: where the PNGs are drawn (the report's rendering processes).

    Returns:
        The prototypes whose picture failed: [{"shape": "prototype j", "error": ...}].
    """
    todo = [e for e in gallery if e["patch_coords"] is not None]
    if not png or not todo:
        return []
    rels = {e["prototype"]: f"prototypes/prototype-{e['prototype']}.png" for e in todo}
    try:
        marker = json.loads(folder.read_text(f"prototypes/{MARKER}") or "{}")
    except ValueError:
        marker = {}
    if marker.get("model_sha256") == model_sha and all(folder.exists(r) for r in rels.values()):
        return []
    folder.write_json(f"prototypes/{MARKER}", {"model_sha256": None, "complete": False})
    futures = {pool.submit(_gallery_png, (folder.root, rels[e["prototype"]], e)): e for e in todo}
    failed = []
    for fut, entry in futures.items():
        exc = fut.exception()
        if exc is not None:
            failed.append({"shape": f"prototype {entry['prototype']}", "error": _reason(exc)})
    if not failed:
        folder.write_json(
            f"prototypes/{MARKER}", {"model_sha256": model_sha, "prototypes": len(todo)}
        )
    return failed


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def gallery_cards(gallery: list[dict[str, Any]], png: bool) -> Iterator[dict[str, Any]]:
    from xpoint.reports.viewer import Layer, viewer_block

    for e in gallery:
        card = {
            k: v for k, v in e.items() if k not in ("patch_coords", "patch_heat", "patch_index")
        }
        card["label"] = str(e["class"]).replace("_", " ")
        card["img"] = None
        card["viewer"] = None
        if e["patch_coords"] is not None:
            if png:
                card["img"] = f"prototypes/prototype-{e['prototype']}.png"
            else:
                mask = np.zeros(len(e["patch_coords"]), dtype=bool)
                mask[e["patch_index"]] = True
                card["viewer"] = viewer_block(
                    f"g-{e['prototype']}",
                    e["patch_coords"],
                    {
                        "activation": Layer(e["patch_heat"], "heatmap", mark=mask, vmin=0.0),
                        "patch": Layer(mask, "mask", labels=("shape", "patch")),
                    },
                    title=f"{e['source']['category']} {e['source']['shape_id']}",
                    max_points=1024,
                    css_class="xp-small",
                )
        yield card
