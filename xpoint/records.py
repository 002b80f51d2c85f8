"""Typed records of what xpoint writes: the projection record of a checkpoint, the audit summary.

The field docstrings below are the one description of these schemas; README and
docs/ARCHITECTURE.md link here. Each record reads the JSON-like dict it types (`from_dict`) and
writes it back (`to_dict`, the same keys: what files hold does not change); keys a newer xpoint
adds and this one does not know are kept in `extra` and written back.

    ckpt = xpoint.load("projected.pt")
    rec = ckpt.projection                      # ProjectionRecord | None
    rec.prototypes[0].source.shape_id          # the training shape prototype 0 was pushed onto
    xpoint.audit(ckpt, "val.h5").record.counts["dead"]   # AuditSummary
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

R = TypeVar("R", bound="_Record")


class _Record:
    """`from_dict` / `to_dict` for a dataclass whose nested records are listed in `_NESTED`."""

    _NESTED: dict[str, type[_Record]] = {}
    """field name -> record type of its value (or of each item, for list fields)."""

    @classmethod
    def from_dict(cls: type[R], data: Mapping[str, Any]) -> R:
        """The record of `data`; unknown keys go to `extra`, missing ones take the defaults."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}  # type: ignore[arg-type]
        kwargs: dict[str, Any] = {}
        for name in names & set(data):
            value = data[name]
            sub = cls._NESTED.get(name)
            if sub is not None and isinstance(value, Mapping):
                value = sub.from_dict(value)
            elif sub is not None and isinstance(value, list):
                value = [sub.from_dict(v) if isinstance(v, Mapping) else v for v in value]
            kwargs[name] = value
        extra = {key: value for key, value in data.items() if key not in names}
        record = cls(**kwargs, extra=extra)  # type: ignore[call-arg]  # every record has extra
        record._stored_keys = tuple(data)  # type: ignore[attr-defined]
        return record

    def to_dict(self) -> dict[str, Any]:
        """The JSON-like dict (tensors kept as they are). A record read with `from_dict` writes
        the keys it was read with, in their order (plus fields set since, when not None); one
        built in code writes every field."""
        known = [f for f in dataclasses.fields(self) if f.name != "extra"]  # type: ignore[arg-type]
        fields = [f.name for f in known]
        stored = getattr(self, "_stored_keys", None)
        if stored is not None:
            later = [f.name for f in known if f.name not in stored and not _is_default(self, f)]
            fields = [k for k in stored if k in fields] + later
        extra: dict[str, Any] = getattr(self, "extra", {})
        out = {name: _plain(getattr(self, name)) for name in fields}
        out.update(extra)
        if stored is not None:  # the stored order, unknown keys included
            out = {k: out[k] for k in [*stored, *fields] if k in out} | out
        return out


def _is_default(record: Any, f: dataclasses.Field[Any]) -> bool:
    """Whether `record`'s field `f` still holds its default value."""
    if f.default is not dataclasses.MISSING:
        default = f.default
    elif f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    else:
        return False
    value = getattr(record, f.name)
    if isinstance(value, float) and isinstance(default, float) and math.isnan(default):
        return math.isnan(value)
    try:
        return bool(value == default)
    except (TypeError, ValueError, RuntimeError):  # arrays, tensors: not a plain default
        return False


def _plain(value: Any) -> Any:
    if isinstance(value, _Record):
        return value.to_dict()
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


# --- files ----------------------------------------------------------------------------------------


@dataclass
class FileRecord(_Record):
    """A file an xpoint result was made from."""

    path: str | None = None
    """The path as given (not resolved)."""
    sha256: str | None = None
    """Hex SHA-256 of the file's bytes; None when the input was not a file (e.g. in memory)."""
    shapes: int | None = None
    """Shapes in it, for a dataset."""
    points: int | None = None
    """Points per shape the model saw (after resampling), for a dataset."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


# --- projection -----------------------------------------------------------------------------------


@dataclass
class ProjectionSettings(_Record):
    """The arguments of `xpoint.explain.projection.project_prototypes`."""

    top_k: int = 5
    """K, training cases kept per prototype (from distinct shapes)."""
    batch_size: int = 16
    """Shapes per forward pass (the result does not depend on it)."""
    push: bool = True
    """Whether anchors were moved onto training points (False: cases retrieved only)."""
    refit: str = "cap"
    """How (mu, sigma) followed the new anchor: cap, match, owned, class or keep."""
    source_rule: str = "max_cosine"
    """How the source point was chosen: max_cosine (push) or max_activation (no push)."""
    patch_fraction: float = 0.5
    """A patch holds points at least this fraction as active as the case point."""
    patch_size: int | None = None
    """At most this many points per patch (default ceil(5 % of N))."""
    finetune_head_epochs: int = 0
    """Epochs of head-only training after the push."""
    finetune_lr: float = 1e-3
    """Adam learning rate of that training."""
    seed: int = 0
    """Seeds the fine-tuning's shuffling."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


@dataclass
class ProjectionCase(_Record):
    """One training case of a prototype: its source point or one of its top-k examples."""

    shape_index: int = -1
    """Index of the shape in the projection set."""
    shape_id: str = ""
    """The shape's id in the projection set."""
    category: str = ""
    """The shape's object category."""
    point_index: int = -1
    """The case point, an index into `coords`."""
    coords: Any = None
    """(N, 3) float16 tensor, the shape as the model saw it (unit-sphere normalised)."""
    heatmap: Any = None
    """(N,) float16 tensor, the prototype's activation over the shape (after projection)."""
    patch: Any = None
    """int32 tensor of indices into `coords`: the prototype's patch around the case point."""
    activation: float | None = None
    """The prototype's activation at the case point (examples only)."""
    cosine_before: float | None = None
    """Cosine between the anchor before the push and the point's feature (source only)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


@dataclass
class PrototypeProjection(_Record):
    """What projection did to one prototype."""

    _NESTED = {"source": ProjectionCase, "examples": ProjectionCase}

    prototype: int = -1
    """The prototype's index j."""
    class_index: int = -1
    """The class it belongs to (-1: shared by every class)."""
    class_name: str = ""
    """That class's name."""
    projected: bool = False
    """Whether its anchor was moved (False: no candidate point, or push off)."""
    mu_before: float = float("nan")
    """mu before projection."""
    sigma_before: float = float("nan")
    """sigma before projection."""
    mu_after: float = float("nan")
    """mu after the refit."""
    sigma_after: float = float("nan")
    """sigma after the refit."""
    best_activation_before: float | None = None
    """Its highest activation over all candidate points, before."""
    best_activation_after: float | None = None
    """Its highest activation over all candidate points, after."""
    activation_before: float | None = None
    """Its activation at the source point, before."""
    activation_after: float | None = None
    """Its activation at the source point, after."""
    fit: dict[str, Any] | None = None
    """The refit's statistics: cap/match `points`, `rmse_activation`, `rmse_activation_keep`;
    owned/class `points`, `mean`, `std` of the fitted cosines."""
    source: ProjectionCase | None = None
    """The training point the anchor was pushed onto (None without candidates)."""
    examples: list[ProjectionCase] = field(default_factory=list)
    """Its top-k training cases after projection, from distinct shapes, best first."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


@dataclass
class ProjectionRecord(_Record):
    """A checkpoint's `"projection"` entry: written by `xpoint.project` / `xpoint project`."""

    _NESTED = {
        "settings": ProjectionSettings,
        "projection_set": FileRecord,
        "validation_set": FileRecord,
        "source_checkpoint": FileRecord,
        "prototypes": PrototypeProjection,
    }

    format_version: int = 1
    """Version of this record's layout (`xpoint.explain.projection.PROJECTION_VERSION`)."""
    created: str | None = None
    """When projection ran (UTC, ISO 8601)."""
    settings: ProjectionSettings = field(default_factory=ProjectionSettings)
    """The arguments it ran with."""
    projection_set: FileRecord = field(default_factory=FileRecord)
    """The training shapes the prototypes were projected onto (path, sha256, shapes, points)."""
    validation_set: FileRecord | None = None
    """The split the cost of projection was measured on, when one was given."""
    source_checkpoint: FileRecord | None = None
    """The checkpoint that was projected (path and sha256 of its file)."""
    prototypes: list[PrototypeProjection] = field(default_factory=list)
    """One entry per prototype, in index order."""
    duplicates: list[list[int]] = field(default_factory=list)
    """Groups of prototypes projected onto the same source point."""
    unprojected: list[int] = field(default_factory=list)
    """Prototypes without candidate points (left as they were)."""
    familiarity: dict[str, Any] = field(default_factory=dict)
    """The familiarity reference `explain` uses: `quantiles` of the best normalised similarity
    per point over the projection set, the `quantile` used and its `threshold`, the `rule`."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """Validation metrics `before`, `after` and `finetuned` (when a validation split was given)."""
    head_losses: list[float] = field(default_factory=list)
    """Loss per head fine-tuning epoch."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


# --- audit ----------------------------------------------------------------------------------------


@dataclass
class ThresholdCheck(_Record):
    """One pass/fail gate of an audit."""

    name: str = ""
    """min_purity, min_consistency, max_dead or max_duplicates."""
    value: float | int | None = None
    """The audited value (None when undefined, e.g. no eligible prototypes)."""
    threshold: float | int | None = None
    """The gate."""
    passed: bool = False
    """Whether the value passed the gate."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


@dataclass
class AuditSummary(_Record):
    """The summary of a prototype audit: `audit.json` without its `prototypes` rows.

    NaN is written as null in the JSON file; in memory undefined means are NaN.
    """

    _NESTED = {"thresholds": ThresholdCheck}

    schema: str = "xpoint.audit"
    """Always "xpoint.audit"."""
    schema_version: int = 1
    """Version of this layout."""
    options: dict[str, Any] = field(default_factory=dict)
    """The audit's arguments: top_k, support_fraction, support_size, few_points, batch_size,
    seed, limit, stability, faithfulness, suppression, faithfulness_shapes, faithfulness_random,
    faithfulness_min_points, evidence, duplicate thresholds, cap_mu, consistent_threshold,
    gt_threshold."""
    data: dict[str, Any] = field(default_factory=dict)
    """The audited shapes: `shapes`, `points_per_shape`, `has_part_id`, `classes_present`."""
    model: dict[str, Any] = field(default_factory=dict)
    """The model: `task`, `num_classes`, `num_prototypes`."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """The model's mIoU, mAP, mAUC on the audited shapes (fractions)."""
    means: dict[str, float] = field(default_factory=dict)
    """Per-prototype columns averaged over prototypes (purity, consistency, stability_*, ...)."""
    counts: dict[str, int] = field(default_factory=dict)
    """Prototype counts: prototypes, part_related, label_aligned, consistent,
    consistency_defined, dead, caps, rings, duplicate_clusters, redundant, ..."""
    consistency_score: float = float("nan")
    """consistent / consistency_defined (EvalProtoPNet's consistency score)."""
    per_affordance: dict[str, Any] = field(default_factory=dict)
    """Per class: prototypes, mean purity, mean consistency, dead."""
    duplicates: dict[str, Any] = field(default_factory=dict)
    """`source_pairs`, `anchor_pairs` and `clusters` of redundant prototypes."""
    faithfulness: dict[str, Any] | None = None
    """Deletion / insertion curves and areas (None when not computed)."""
    suppression: dict[str, Any] | None = None
    """Metric drops when each prototype is suppressed (None when not computed)."""
    thresholds: list[ThresholdCheck] = field(default_factory=list)
    """The requested gates and whether each passed."""
    threshold_options: dict[str, Any] = field(default_factory=dict)
    """The gates as asked for (None = not checked)."""
    passed: bool = True
    """Whether every requested gate passed."""
    provenance: dict[str, Any] = field(default_factory=dict)
    """Versions, time, platform, device, the checkpoint's own provenance, and the inputs:
    `model` / `model_sha256` (the checkpoint file, when it came from one) and `data` /
    `data_sha256` (the audited split)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Keys this xpoint does not know."""


# --- the checkpoint -------------------------------------------------------------------------------


class Checkpoint:
    """An xpoint checkpoint in memory: what `xpoint.load(path)` returns and the front door takes.

    It holds the checkpoint dict (`xpoint.checkpoint`'s layout: config, weights, metrics,
    provenance, projection) and the file it came from. `model()` builds a fresh model from it
    each call, so nothing one caller does to a model changes another's.

    Attributes:
        data: the checkpoint dict (without the loader's "path" key).
        path: the file it was read from or last saved to, else None (only in memory).
    """

    def __init__(self, data: Mapping[str, Any], path: str | os.PathLike[str] | None = None):
        self.data: dict[str, Any] = {k: v for k, v in data.items() if k != "path"}
        self.path: Path | None = Path(path) if path is not None else None
        self._sha256: str | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Checkpoint:
        """Read `path` safely (`xpoint.checkpoint.load_checkpoint`: weights_only, on the CPU)."""
        from xpoint.checkpoint import load_checkpoint

        return cls(load_checkpoint(path), path)

    @classmethod
    def of(cls, ckpt: Checkpoint | Mapping[str, Any] | str | os.PathLike[str]) -> Checkpoint:
        """`ckpt` itself, a checkpoint dict wrapped, or the file loaded: what every front-door
        function does with its first argument."""
        if isinstance(ckpt, Checkpoint):
            return ckpt
        if isinstance(ckpt, Mapping):  # a dict from load_checkpoint names its file
            path = ckpt.get("path")
            return cls(ckpt, path if isinstance(path, (str, os.PathLike)) else None)
        return cls.load(ckpt)

    # -- what it says --------------------------------------------------------------------------

    @property
    def config(self) -> Any:
        """The validated `xpoint.config.Config` the model was built from."""
        from xpoint.checkpoint import checkpoint_config

        return checkpoint_config(self.as_dict())

    @property
    def metrics(self) -> dict[str, Any]:
        """Recorded metrics (validation, `self_check`, `before_projection`, ...); may be empty."""
        return dict(self.data.get("metrics") or {})

    @property
    def provenance(self) -> dict[str, Any]:
        """How it was made: data hashes, seed, epochs, command line, ..."""
        return dict(self.data.get("provenance") or {})

    @property
    def projection(self) -> ProjectionRecord | None:
        """The projection record (typed), or None for an unprojected model."""
        record = self.data.get("projection")
        return ProjectionRecord.from_dict(record) if isinstance(record, Mapping) else None

    @property
    def projected(self) -> bool:
        """Whether the prototypes were projected onto training points."""
        return isinstance(self.data.get("projection"), Mapping)

    @property
    def sha256(self) -> str | None:
        """Hex SHA-256 of the file it was read from (None for one only in memory)."""
        if self._sha256 is None and self.path is not None and self.path.is_file():
            from xpoint.runtime import file_sha256

            self._sha256 = file_sha256(self.path)
        return self._sha256

    # -- doing things with it ------------------------------------------------------------------

    def model(self, device: Any = "auto") -> Any:
        """A new `XPointNet` with these weights, in eval mode on `device` (`auto`: CUDA, MPS,
        else the CPU; see `xpoint.runtime.resolve_device`)."""
        from xpoint.checkpoint import load_model
        from xpoint.runtime import resolve_device

        model, _ = load_model(self.as_dict(), device=resolve_device(device))
        return model

    def save(self, path: str | os.PathLike[str]) -> Checkpoint:
        """Write it to `path` atomically (checked to read back safely); returns `self`, now
        bound to `path`."""
        from xpoint.checkpoint import write_checkpoint_dict

        write_checkpoint_dict(path, self.data)
        self.path = Path(path)
        self._sha256 = None
        return self

    def as_dict(self) -> dict[str, Any]:
        """The checkpoint dict as `load_checkpoint` returns it (with "path" when there is one),
        for the functions that take `(model, ckpt)`."""
        out = dict(self.data)
        if self.path is not None:
            out["path"] = str(self.path)
        return out

    def __repr__(self) -> str:
        cfg = self.data.get("config") or {}
        model = cfg.get("model") or {}
        where = str(self.path) if self.path is not None else "in memory"
        return (
            f"Checkpoint({where}: {model.get('backbone')} {model.get('task')}, "
            f"{'projected' if self.projected else 'unprojected'})"
        )


__all__ = [
    "AuditSummary",
    "Checkpoint",
    "FileRecord",
    "ProjectionCase",
    "ProjectionRecord",
    "ProjectionSettings",
    "PrototypeProjection",
    "ThresholdCheck",
]
