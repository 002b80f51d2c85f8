"""The typed records of an explanation: the one copy of the `explanation.json` schema.

`explain` builds them, `reports` draws them. `Explanation.to_json()` (also `Explanation.data`)
is the JSON document, schema `"xpoint.explanation"`, `version` `SCHEMA_VERSION`; each field's
docstring below is its JSON key's definition (a record's JSON object has one key per field,
under the field's name unless `json key` says otherwise). Point indices index the user's
*original* points (M of them) unless said otherwise; arrays are per original point, mapped back
from the model's resampled input.

Versions: 1 (first); 2 adds `orientation`, `looks_like`, `points_files`, per affordance
`evidence_for`, `evidence_against`, `against` and `looks_like`, per prototype `flat`, in `input`
`up`, `removed`, `warnings`, in `familiarity` the calibrated tests (`tests`, `failed_points`,
`mostly_unfamiliar`, ...); the meaning of "unfamiliar" changed (three calibrated tests, flat
prototypes excluded), hence the bump. No key of version 1 was removed or renamed.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import numpy as np

SCHEMA = "xpoint.explanation"
SCHEMA_VERSION = 2


def _json(obj: Any) -> Any:
    """Records -> dicts (their `to_json`), containers recursively, NumPy scalars -> Python."""
    if hasattr(obj, "to_json"):
        return obj.to_json()
    if isinstance(obj, dict):
        return {str(k): _json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


R = TypeVar("R", bound="_Record")


class _Record:
    """Mixin: `to_json()` is the fields by name (`_KEYS` renames), `from_json` the inverse."""

    _KEYS: dict[str, str] = {}

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            out[self._KEYS.get(f.name, f.name)] = _json(getattr(self, f.name))
        return out

    _DEFAULTS: ClassVar[dict[str, Any]] = {}
    """Values `from_json` starts from (then the document's, see `_kwargs`)."""

    @classmethod
    def from_json(cls: type[R], d: dict[str, Any]) -> R:
        """The record of a JSON dict (the inverse of `to_json`)."""
        kw = copy.deepcopy(cls._DEFAULTS)
        kw.update(cls._kwargs(d))
        return cls(**kw)

    @classmethod
    def _kwargs(cls, d: dict[str, Any]) -> dict[str, Any]:
        """Constructor arguments from a JSON dict; required fields it lacks become None (an
        older or hand-built document)."""
        from dataclasses import MISSING

        keys = {cls._KEYS.get(f.name, f.name): f.name for f in fields(cls)}  # type: ignore[arg-type]
        kw = {keys[k]: v for k, v in d.items() if k in keys}
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name not in kw and f.default is MISSING and f.default_factory is MISSING:
                kw[f.name] = None
        return kw


@dataclass
class TrainingExample:
    """One training shape a prototype was projected onto (or among its top-k); arrays only.

    coords: (n, 3) float32, the training shape (unit-sphere normalised).
    heatmap: (n,) float32, the prototype's activation over that shape.
    patch: indices into coords, the prototype's support in that shape.
    """

    shape_id: str
    category: str
    activation: float
    point_index: int
    coords: np.ndarray
    heatmap: np.ndarray
    patch: np.ndarray


@dataclass
class TrainingCase(_Record):
    """A prototype's training case in the JSON (one of its top-k from the projection)."""

    shape_id: str
    """The training shape's id."""
    category: str
    """Its category."""
    activation: float
    """The prototype's activation at its best point of that shape."""
    point_index: int
    """That point, an index into the training shape."""
    patch_size: int
    """Points of the prototype's patch in that shape."""

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainingCase:
        return cls(**cls._kwargs(d))


@dataclass
class PrototypeEvidence(_Record):
    """One prototype's evidence for (or against) one affordance."""

    _KEYS = {"class_name": "class"}

    prototype: int
    """Its index."""
    class_name: str
    """JSON key `class`: the class it belongs to, or "shared"."""
    activation: float
    """Its highest activation over the affordance's points."""
    mean_activation: float
    """Its mean activation over the affordance's points."""
    similarity: float
    """Its highest normalised similarity exp(log p - log p_max) there."""
    peak_point: int
    """The original point where its activation peaks."""
    contribution: float
    """W[c, j] * mean activation: its exact share of the mean logit (negative = against)."""
    share: float | None
    """contribution / sum of |contributions| of all prototypes, in [-1, 1]."""
    weight: float
    """The head weight W[c, j]."""
    mu: float
    """The prototype's mean cosine."""
    sigma: float
    """Its spread; `flat` when >= 0.9."""
    projected: bool
    """Whether its anchor was projected onto a training point."""
    source: dict[str, Any] | None
    """`shape_id`, `category`, `point_index` of the training point it was projected onto."""
    training_examples: list[TrainingCase] = field(default_factory=list)
    """Its top-k training cases from the projection (empty when unprojected)."""
    flat: bool = False
    """sigma near its cap: the density hardly depends on the input (no evidence of familiarity)."""

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PrototypeEvidence:
        kw = cls._kwargs(d)
        kw["training_examples"] = [
            TrainingCase.from_json(t) if isinstance(t, dict) else t
            for t in kw.get("training_examples") or []
        ]
        kw.setdefault("source", None)
        return cls(**kw)


@dataclass
class CategoryGuess(_Record):
    """One line of "looks most like": a category and its share of the evidence."""

    category: str
    """A training category."""
    share: float
    """Its share, in [0, 1], of the positive evidence, spread over each contributing prototype's
    training cases (the shares of a list sum to 1)."""


@dataclass
class AffordanceEvidence(_Record):
    """One explained affordance: where, how sure, and which prototypes say so or against."""

    name: str
    """The affordance."""
    class_index: int
    """Its logit column."""
    score: float
    """Mean probability over its points."""
    points: int
    """Original points predicted as it."""
    fraction: float
    """points / M."""
    unfamiliar_fraction: float
    """Share of its points that are unfamiliar."""
    logit: float
    """Mean logit over its points = bias + evidence_for + evidence_against."""
    bias: float
    """The head's bias b_c."""
    other_contribution: float
    """Sum of the contributions of the prototypes not in `prototypes`; bias + sum of
    `prototypes[].contribution` + other_contribution = logit."""
    sentence: str
    """The plain-language sentence."""
    prototypes: list[PrototypeEvidence] = field(default_factory=list)
    """The top-k most activated (class-specific) or contributing (shared) prototypes."""
    evidence_for: float = 0.0
    """Sum of the positive contributions (all prototypes)."""
    evidence_against: float = 0.0
    """Sum of the negative contributions (all prototypes), <= 0."""
    against: list[PrototypeEvidence] = field(default_factory=list)
    """The top-k strongest contributions against it (most negative first)."""
    looks_like: list[CategoryGuess] = field(default_factory=list)
    """The categories behind its positive evidence, largest share first."""
    ground_truth_points: int | None = None
    """With labels: points whose ground truth is >= 0.5."""
    iou: float | None = None
    """With labels: IoU of predicted and ground-truth points."""

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AffordanceEvidence:
        kw = cls._kwargs(d)
        for key in ("prototypes", "against"):
            kw[key] = [PrototypeEvidence.from_json(p) for p in kw.get(key) or []]
        kw["looks_like"] = [CategoryGuess(**g) for g in kw.get("looks_like") or []]
        return cls(**kw)


@dataclass
class InputRecord(_Record):
    """The shape as given and as the model saw it."""

    path: str | None
    """The file (null for an array)."""
    name: str
    """The object's name in the sentences."""
    format: str
    """File extension, or "array"."""
    index: int | None
    """The shape of an .h5 file, else null."""
    shape_id: str | None
    """From an .h5, else null."""
    category: str | None
    """From an .h5, else null."""
    original_points: int
    """M."""
    finite_points: int
    """Points with finite coordinates."""
    model_points: int
    """N, the model's input size."""
    centroid: list[float]
    """(3,) subtracted before scaling (in the oriented frame): original = normalised * scale +
    centroid."""
    scale: float
    """The divisor of the unit-sphere normalisation."""
    has_labels: bool
    """Whether ground truth came with the shape."""
    up: str = "y"
    """The file's axis that was turned to +y before the model (see `orientation`)."""
    removed: dict[str, int] = field(default_factory=dict)
    """Points left out before sampling, per step: `outliers`, `plane`, `clusters`."""
    warnings: list[str] = field(default_factory=list)
    """Warnings about the input (looks like a scene or a partial view, ...)."""

    _DEFAULTS = {
        "path": None,
        "name": "shape",
        "format": "array",
        "index": None,
        "shape_id": None,
        "category": None,
        "original_points": 0,
        "finite_points": 0,
        "model_points": 0,
        "centroid": [0.0, 0.0, 0.0],
        "scale": 1.0,
        "has_labels": False,
    }


@dataclass
class ModelRecord(_Record):
    """The checkpoint that explained the shape."""

    path: str | None
    """The checkpoint file."""
    sha256: str | None
    """Its SHA-256."""
    backbone: str | None
    """Backbone name."""
    task: str
    """"multiclass" or "multilabel"."""
    projected: bool
    """Whether its prototypes were projected."""
    num_prototypes: int
    """P."""
    prototypes_per_class: int | None
    """Per class (class-specific models)."""
    shared_prototypes: bool
    """Whether all prototypes are shared."""
    num_points: int
    """N."""
    class_names: list[str]
    """The logit columns."""
    eval_mode: bool = True
    """Always true: the model runs in eval mode."""
    flat_prototypes: list[int] = field(default_factory=list)
    """Prototypes with sigma >= 0.9 (flat densities)."""

    _DEFAULTS = {
        "path": None,
        "sha256": None,
        "backbone": None,
        "task": "multiclass",
        "projected": False,
        "num_prototypes": 0,
        "prototypes_per_class": None,
        "shared_prototypes": False,
        "num_points": 0,
        "class_names": [],
    }


@dataclass
class FamiliarityRecord(_Record):
    """Where the model has a case for the shape (see `xpoint.explain.familiarity`)."""

    threshold: float
    """The prototype test's threshold on the best normalised similarity of non-flat prototypes."""
    threshold_source: str
    """"calibration", "projection set quantile 0.01", "default" or "argument"."""
    measure: str
    """The rule, in words."""
    unfamiliar_points: int
    """Finite original points that are unfamiliar."""
    unfamiliar_fraction: float
    """unfamiliar_points / finite points."""
    surface_threshold: float | None = None
    """The surface test's threshold (null when uncalibrated)."""
    feature_threshold: float | None = None
    """The feature test's threshold (null when uncalibrated)."""
    flat_sigma: float = 0.9
    """Prototypes with sigma >= this are flat and do not count."""
    calibration: dict[str, Any] | None = None
    """`source`, `shapes`, `points`, `quantile`, `bank_points` of the calibration."""
    failed_points: dict[str, int] = field(default_factory=dict)
    """Original points failing each test (`surface`, `feature`, `prototype`)."""
    mostly_unfamiliar: bool = False
    """More than half of the points are unfamiliar: the sentences are hedged."""
    shape_threshold: float | None = None
    """The shape test's threshold on its statistic (null without a shape calibration)."""
    shape: dict[str, Any] | None = None
    """The shape test for this shape (`xpoint.explain.shape_familiarity`): `statistic`,
    `threshold`, `ramp_start`, `share` (of the points it makes unfamiliar), `failed`
    (statistic >= threshold: every point unfamiliar), `blocks`; null without a shape
    calibration."""

    _DEFAULTS = {
        "threshold": 0.0,
        "threshold_source": "default",
        "measure": "",
        "unfamiliar_points": 0,
        "unfamiliar_fraction": 0.0,
    }


@dataclass
class OrientationRecord(_Record):
    """How the shape was turned to the model's y-up convention."""

    requested: str
    """The `up` asked for: an axis or "auto"."""
    up: str
    """The file axis used as up."""
    scores: dict[str, float] = field(default_factory=dict)
    """With "auto": each candidate's score, higher = chosen: with `method` "classifier" the
    up-axis classifier's probability; with "familiarity" the familiar share of the points plus
    0.01 x the mean best log similarity."""
    margin: float | None = None
    """With "auto": the best score minus the runner-up's."""
    uncertain: bool = False
    """With "auto": the orientation is a guess (classifier: best probability below the model
    file's `uncertain_below`; familiarity: margin below 0.02)."""
    method: str | None = None
    """With "auto": "classifier" (the up-axis model) or "familiarity" (the model's own score)."""
    probabilities: dict[str, float] = field(default_factory=dict)
    """With the classifier: each candidate's probability of being up (sums to 1)."""
    up_model: str | None = None
    """With the classifier: the up-axis model file."""


@dataclass
class Explanation:
    """Everything `explanation.json`, `explanation.png` and `explanation.html` are made from.

    Records (the JSON): `input`, `model`, `affordances`, `familiarity`, `orientation`,
    `looks_like`, `prediction` (class name -> points predicted as it), `provenance` (`created`,
    `versions`, `platform`, `command` (the full command line when run from the CLI),
    `timing_s`), `points_files` (with `--save-points`: `npz`, `ply` file names and the arrays
    they hold), `summary` (the text `xpoint explain` prints).

    Arrays (per original point): points (M, 3); probabilities (M, 18); predicted (M,) int
    (index into CLASS_NAMES, 18 = No Label); familiar (M,) bool; similarity (M,) best normalised
    similarity of a non-flat prototype (NaN where not finite); top_prototype (M,) int, the
    prototype with the highest activation (-1 where not finite); heatmaps (prototype ->
    (M,) activation); examples (prototype -> its `TrainingExample`s); labels (M, 18) or None.

    `data` is the JSON dict (built once from the records; an `Explanation` made from a dict
    with `Explanation(data=..., points=...)` parses the records from it).
    """

    data: dict[str, Any] | None = None
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    probabilities: np.ndarray = field(default_factory=lambda: np.zeros((0, 18)))
    predicted: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    familiar: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    heatmaps: dict[int, np.ndarray] = field(default_factory=dict)
    examples: dict[int, list[TrainingExample]] = field(default_factory=dict)
    labels: np.ndarray | None = None
    similarity: np.ndarray | None = None
    top_prototype: np.ndarray | None = None
    input: InputRecord | None = None
    model: ModelRecord | None = None
    affordances: list[AffordanceEvidence] = field(default_factory=list)
    familiarity: FamiliarityRecord | None = None
    orientation: OrientationRecord | None = None
    looks_like: list[CategoryGuess] = field(default_factory=list)
    prediction: dict[str, int] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    points_files: dict[str, Any] | None = None
    summary: str = ""

    def __post_init__(self) -> None:
        if self.data is not None and self.input is None:
            self._parse(self.data)
        elif self.data is None and self.input is not None:
            self.data = self.to_json()

    def _parse(self, d: dict[str, Any]) -> None:
        self.input = InputRecord.from_json(dict(d.get("input") or {}))
        self.model = ModelRecord.from_json(dict(d.get("model") or {}))
        self.affordances = [AffordanceEvidence.from_json(a) for a in d.get("affordances") or []]
        self.familiarity = FamiliarityRecord.from_json(dict(d.get("familiarity") or {}))
        if d.get("orientation"):
            self.orientation = OrientationRecord(**d["orientation"])
        self.looks_like = [CategoryGuess(**g) for g in d.get("looks_like") or []]
        self.prediction = dict((d.get("prediction") or {}).get("classes") or {})
        self.provenance = dict(d.get("provenance") or {})
        self.points_files = d.get("points_files")
        self.summary = str(d.get("summary") or "")

    def to_json(self) -> dict[str, Any]:
        """The versioned JSON document built from the records."""
        out: dict[str, Any] = {"schema": SCHEMA, "version": SCHEMA_VERSION}
        out["summary"] = self.summary
        out["input"] = _json(self.input)
        out["model"] = _json(self.model)
        out["orientation"] = _json(self.orientation)
        out["prediction"] = {"classes": dict(self.prediction)}
        out["looks_like"] = _json(self.looks_like)
        out["affordances"] = _json(self.affordances)
        out["familiarity"] = _json(self.familiarity)
        out["points_files"] = _json(self.points_files)
        out["provenance"] = _json(self.provenance)
        return out

    def json_dict(self) -> dict[str, Any]:
        """`data`, the JSON dict; a ValueError for an empty `Explanation` (made from neither a
        dict nor records)."""
        if self.data is None:
            raise ValueError("the explanation has no data (neither a JSON dict nor records)")
        return self.data

    def refresh(self) -> dict[str, Any]:
        """Rebuild `data` from the records (after changing one) and return it."""
        self.data = self.to_json()
        return self.data
