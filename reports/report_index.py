"""The report's front pages: `index.html` (the shapes first, then what went wrong, the metrics
per affordance and the provenance), `prototypes.html` (the prototype gallery) and `report.json`
(the same as data).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from xpoint.affordances import AFFORDANCES, CLASS_NAMES
from xpoint.explain.palette import AFFORDANCE_COLORS
from xpoint.metrics import HEADLINE, nested_metrics, pick
from xpoint.reports.gallery import gallery_cards

REPORT_VERSION = 2
"""report.json version: 2 adds `skipped`, `data.recursive`/`sha256`, shape thumbnails and the
gallery page (every version-1 key is kept)."""


def finite_or_none(v: Any) -> float | None:
    """`v` as a float, or None for None, NaN and infinities."""
    return float(v) if v is not None and math.isfinite(float(v)) else None


def headline(metrics: Any) -> dict[str, Any] | None:
    """The checkpoint's headline metrics (and its val metrics) for the provenance table."""
    if not isinstance(metrics, Mapping):
        return None
    keep = pick(metrics, (*HEADLINE, "epoch"))
    val = nested_metrics(metrics.get("val"))
    if val is not None:
        keep["val"] = pick(val, HEADLINE)
    return keep or None


def data_record(
    data: str | os.PathLike[str], shapes: int, limit: int | None, recursive: bool
) -> dict[str, Any]:
    """Where the shapes came from: path, count, limit, and for an .h5 split its SHA-256 and the
    provenance it records (how it was made)."""
    from xpoint.runtime import file_sha256

    path = Path(data)
    record: dict[str, Any] = {
        "path": str(data),
        "shapes": shapes,
        "limit": limit,
        "recursive": recursive,
        "sha256": None,
        "provenance": None,
    }
    if path.is_file():
        from xpoint.data.h5 import open_checked, read_provenance

        record["sha256"] = file_sha256(path)
        with open_checked(path) as f:
            record["provenance"] = read_provenance(f) or None
    return record


def model_record(model: Any, ckpt: Mapping[str, Any], path: str | None, sha: str) -> dict[str, Any]:
    """The model's part of report.json."""
    protos = getattr(model, "prototypes", None)
    return {
        "path": path,
        "sha256": sha,
        "task": getattr(model, "task", None),
        "num_prototypes": int(protos.num_prototypes) if protos is not None else 0,
        "projected": ckpt.get("projection") is not None,
        "config": ckpt.get("config"),
        "versions": ckpt.get("versions"),
        "created": ckpt.get("created"),
        "metrics": headline(ckpt.get("metrics")),
    }


def _metric_rows(metrics: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    if not metrics:
        return []
    return [
        {
            "name": name,
            "label": name.replace("_", " "),
            "color": AFFORDANCE_COLORS[c],
            **metrics["per_class"][name],
        }
        for c, name in enumerate(AFFORDANCES)
    ]


def _colors() -> dict[str, str]:
    return dict(zip(CLASS_NAMES, AFFORDANCE_COLORS))


def write_pages(
    folder: Any, info: dict[str, Any], gallery: list[dict[str, Any]], png: bool
) -> Path:
    """report.json, index.html and prototypes.html (through the `ReportFolder`); the index."""
    from xpoint.reports.explanation_page import render_page
    from xpoint.reports.viewer import nan_to_none

    folder.write_json("report.json", nan_to_none(info))
    name = Path(info["model"]["path"] or "model").name
    cards = list(gallery_cards(gallery, png))
    common: dict[str, Any] = {"assets_href": "assets", "info": info, "colors": _colors()}
    folder.write_text(
        "prototypes.html",
        render_page(
            "report_prototypes.html.j2", title=f"Prototypes of {name}", gallery=cards, **common
        ),
    )
    metrics = info["metrics"]
    html = render_page(
        "report_index.html.j2",
        title=f"xpoint report: {name}",
        metrics=metrics,
        metric_rows=_metric_rows(metrics),
        gallery_count=sum(1 for g in cards if g["img"] or g["viewer"]),
        config_text=json.dumps(info["model"]["config"], indent=2, default=str),
        data_provenance_text=json.dumps(info["data"]["provenance"], indent=2, default=str)
        if info["data"]["provenance"]
        else None,
        shapes=info["shapes"],
        **common,
    )
    folder.write_text("index.html", html)
    return folder.root / "index.html"
