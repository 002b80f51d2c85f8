"""Hand-built `Explanation` objects for tests of what draws them (no model, no dataset needed).

A procedural mug (body, handle) with a grasp heatmap on its handle, a wrap_grasp heatmap on its
body, and training examples that are mugs of other sizes; and checks of written pages
(offline, embedded data).

    from xpoint.testing.explanations import make_explanation, parse_html
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from html.parser import HTMLParser
from typing import Any

import numpy as np

from xpoint.affordances import AFFORDANCES, NO_LABEL_INDEX
from xpoint.explain.types import SCHEMA, SCHEMA_VERSION, Explanation, TrainingExample

GRASP, WRAP = AFFORDANCES.index("grasp"), AFFORDANCES.index("wrap_grasp")


def mug(
    m: int, rng: np.random.Generator, radius: float = 0.45, height: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """A mug as points: (m, 3) float32 coordinates (y up) and (m,) bool handle mask."""
    n_handle = m // 5
    n_body = m - n_handle
    theta = rng.uniform(0, 2 * np.pi, n_body)
    y = rng.uniform(-height / 2, height / 2, n_body)
    body = np.stack([radius * np.cos(theta), y, radius * np.sin(theta)], axis=1)
    bottom = rng.random(n_body) < 0.12
    r = radius * np.sqrt(rng.random(bottom.sum()))
    t = rng.uniform(0, 2 * np.pi, bottom.sum())
    body[bottom] = np.stack([r * np.cos(t), np.full(bottom.sum(), -height / 2), r * np.sin(t)], 1)
    u = rng.uniform(-np.pi / 2, np.pi / 2, n_handle)
    v = rng.uniform(0, 2 * np.pi, n_handle)
    big, small = height * 0.28, 0.05
    handle = np.stack(
        [
            radius + (big + small * np.cos(v)) * np.cos(u) - 0.05,
            (big + small * np.cos(v)) * np.sin(u),
            small * np.sin(v),
        ],
        axis=1,
    )
    pts = np.concatenate([body, handle]).astype(np.float32)
    is_handle = np.zeros(m, dtype=bool)
    is_handle[n_body:] = True
    return pts, is_handle


def write_mugs(path: Any, n: int, m: int, seed: int, shape_ids: list[str] | None = None) -> Any:
    """An xpoint .h5 split of `n` labelled mugs of `m` points (grasp handle, wrap_grasp body)."""
    from xpoint.data.h5 import write_dataset

    rng = np.random.default_rng(seed)
    coords, labels = [], []
    for _ in range(n):
        pts, handle = mug(m, rng, radius=0.3 + 0.2 * rng.random())
        lab = np.zeros((m, len(AFFORDANCES)), np.float32)
        lab[handle, GRASP] = 1.0
        lab[~handle, WRAP] = 1.0
        coords.append(pts)
        labels.append(lab)
    ids = shape_ids or [f"mug{seed}{i:02d}" for i in range(n)]
    return write_dataset(path, np.stack(coords), np.stack(labels), ids, ["Mug"] * n, overwrite=True)


def _heat(points: np.ndarray, centre: np.ndarray, width: float) -> np.ndarray:
    d2 = ((points - centre) ** 2).sum(axis=1)
    return np.exp(-d2 / (2 * width**2)).astype(np.float32)


def make_example(
    seed: int, m: int = 512, shape_id: str = "s1", category: str = "Mug"
) -> TrainingExample:
    """A training mug with a handle heatmap and the patch of its most activated points."""
    rng = np.random.default_rng(seed)
    pts, handle = mug(m, rng, radius=0.35 + 0.05 * (seed % 4))
    heat = _heat(pts, pts[handle].mean(axis=0), 0.2)
    patch = np.argsort(-heat)[:16]
    return TrainingExample(
        shape_id=shape_id,
        category=category,
        activation=float(heat.max()),
        point_index=int(patch[0]),
        coords=pts,
        heatmap=heat,
        patch=patch.astype(np.int64),
    )


@dataclass
class _Mug:
    """The arrays of a synthetic explained mug (M points)."""

    points: np.ndarray  # (M, 3)
    handle: np.ndarray  # (M,) bool
    probabilities: np.ndarray  # (M, 18)
    predicted: np.ndarray  # (M,) int64
    familiar: np.ndarray  # (M,) bool
    heatmaps: dict[int, np.ndarray]


def _mug_arrays(m: int, rng: np.random.Generator) -> _Mug:
    """Grasp on the handle (prototypes 0, 1), wrap_grasp on the body (2), nothing on the rim,
    5 % of the points unfamiliar."""
    pts, handle = mug(m, rng)
    probs = np.full((m, len(AFFORDANCES)), 0.02, dtype=np.float32)
    probs[handle, GRASP] = 0.9
    probs[~handle, WRAP] = 0.8
    predicted = np.where(handle, GRASP, WRAP).astype(np.int64)
    predicted[pts[:, 1] > 0.45] = NO_LABEL_INDEX  # the rim: nothing predicted
    familiar = np.ones(m, dtype=bool)
    familiar[rng.choice(m, size=m // 20, replace=False)] = False
    heatmaps = {
        0: _heat(pts, pts[handle].mean(axis=0), 0.15),
        1: _heat(pts, pts[handle][0], 0.1),
        2: _heat(pts, np.array([-0.45, 0.0, 0.0], np.float32), 0.35),
    }
    return _Mug(pts, handle, probs, predicted, familiar, heatmaps)


def _prototype_entry(
    j: int, act: float, weight: float, examples: dict[int, list[TrainingExample]]
) -> dict[str, Any]:
    cases = [
        {
            "shape_id": e.shape_id,
            "category": e.category,
            "activation": e.activation,
            "point_index": e.point_index,
        }
        for e in examples.get(j, [])
    ]
    return {
        "prototype": j,
        "activation": act,
        "contribution": act * weight,
        "weight": weight,
        "mu": 0.8,
        "sigma": 0.1,
        "training_examples": cases,
    }


def _sentence(name: str, aff: str, cases: list[TrainingExample] | None) -> str:
    if cases is None:
        return f"This {name} can {aff} (the model is unprojected: no training examples)."
    shown = ", ".join(f"{e.category} {e.shape_id} (activation {e.activation:.2f})" for e in cases)
    return f"This {name} can {aff} like these training objects: {shown}."


def _affordance_entries(
    name: str, predicted: np.ndarray, examples: dict[int, list[TrainingExample]], projected: bool
) -> list[dict[str, Any]]:
    """The JSON entries of grasp (prototypes 0, 1) and wrap_grasp (prototype 2)."""
    entries = []
    for aff, index, score, unfamiliar, protos in (
        ("grasp", GRASP, 0.9, 0.05, [(0, 0.95, 2.0), (1, 0.6, 1.5)]),
        ("wrap_grasp", WRAP, 0.8, float("nan"), [(2, 0.7, 1.1)]),
    ):
        cases = examples[protos[0][0]] if projected else None
        entries.append(
            {
                "name": aff,
                "score": score,
                "points": int((predicted == index).sum()),
                "fraction": float((predicted == index).mean()),
                "unfamiliar_fraction": unfamiliar,
                "sentence": _sentence(name, aff.replace("_", " "), cases),
                "prototypes": [_prototype_entry(j, a, w, examples) for j, a, w in protos],
            }
        )
    return entries


def make_explanation(
    m: int = 2048,
    seed: int = 0,
    name: str = "my mug",
    projected: bool = True,
    labelled: bool = True,
    n_examples: int = 3,
    shape_id_prefix: str = "train",
) -> Explanation:
    """A consistent synthetic explanation of a mug.

    Predicted: grasp on the handle, wrap_grasp on the body; prototype 0 is the grasp prototype,
    1 a second grasp prototype, 2 the wrap_grasp prototype. 5% of the points are unfamiliar.
    """
    arrays = _mug_arrays(m, np.random.default_rng(seed))
    examples: dict[int, list[TrainingExample]] = {}
    if projected:
        for j in arrays.heatmaps:
            examples[j] = [
                make_example(10 * j + k, shape_id=f"{shape_id_prefix}{j}{k}")
                for k in range(n_examples)
            ]
    labels = None
    if labelled:
        labels = np.zeros((m, len(AFFORDANCES)), dtype=np.float32)
        labels[arrays.handle, GRASP] = 1.0
        labels[~arrays.handle, WRAP] = 1.0
    affordances = _affordance_entries(name, arrays.predicted, examples, projected)
    data = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "input": {
            "path": f"/data/{name}.npy",
            "name": name,
            "format": "npy",
            "original_points": m,
            "model_points": 2048,
            "centroid": [0.0, 0.0, 0.0],
            "scale": 1.0,
        },
        "model": {
            "path": "/models/model.pt",
            "sha256": "ab" * 32,
            "backbone": "pointnet2_ssg",
            "task": "multiclass",
            "projected": projected,
        },
        "affordances": affordances,
        "familiarity": {
            "threshold": 0.05,
            "unfamiliar_fraction": float((~arrays.familiar).mean()),
        },
        "provenance": {"created": "2024-01-01T00:00:00+00:00", "versions": {"xpoint": "0.1.0"}},
        "summary": " ".join(str(a["sentence"]) for a in affordances),
    }
    return Explanation(
        data=data,
        points=arrays.points,
        probabilities=arrays.probabilities,
        predicted=arrays.predicted,
        familiar=arrays.familiar,
        heatmaps=arrays.heatmaps,
        examples=examples,
        labels=labels,
    )


# ---------------------------------------------------------------------------- page checks


class Page(HTMLParser):
    """Collects tags with their attributes, script blocks and visible text."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.scripts: list[tuple[dict[str, str | None], str]] = []
        self.text: list[str] = []
        self._script: dict[str, str | None] | None = None

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "script":
            self._script = dict(attrs)
            self.scripts.append((self._script, ""))

    def handle_endtag(self, tag):
        if tag == "script":
            self._script = None

    def handle_data(self, data):
        if self._script is not None:
            attrs, body = self.scripts[-1]
            self.scripts[-1] = (attrs, body + data)
        else:
            self.text.append(data)


def parse_html(html: str) -> Page:
    """The tags, script blocks and text of a page."""
    page = Page()
    page.feed(html)
    return page


def page_viewers(page: Page) -> dict[str, dict]:
    """viewer id -> its JSON payload, in document order (ids from the enclosing figure)."""
    ids = [
        str(a["id"])
        for tag, a in page.tags
        if tag == "figure" and "xp-viewer" in (a["class"] or "")
    ]
    blocks = [json.loads(body) for attrs, body in page.scripts if attrs.get("class") == "xp-data"]
    assert len(ids) == len(blocks)
    return dict(zip(ids, blocks, strict=True))


def assert_offline(html: str) -> None:
    """No network resource: no http(s) or protocol-relative URL in src/href/url(), no
    external script."""
    page = parse_html(html)
    for tag, attrs in page.tags:
        for key in ("src", "href", "srcset", "data", "action", "poster"):
            value = (attrs.get(key) or "").strip().lower()
            assert not value.startswith(("http:", "https:", "//", "ftp:")), (tag, key, value)
        if tag == "script":
            assert "src" not in attrs or not re.match(r"\w+:|//", attrs["src"] or ""), attrs
    for url in re.findall(r"url\(\s*['\"]?([^'\")]*)", html):
        assert not url.lower().startswith(("http:", "https:", "//")), url
    assert "@import" not in html
