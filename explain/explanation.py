"""The explanation of one shape: "this mug can grasp like these training objects", and where.

    model, ckpt = load_model("model.pt")
    expl = explain_shape(model, ckpt, "mug.ply")
    print(summary_text(expl))

One forward pass in eval mode under `torch.inference_mode`; every per-point result is mapped back
onto the user's original points (`Preprocessed.to_original`: each original point takes the value of
its nearest model input point), so the arrays of the `Explanation` have M rows, one per point of
the file.

**Predicted affordances.** Multi-class: the points whose argmax class is the affordance;
multi-label: the points whose probability of it is >= 0.5. An affordance is explained when it
covers more than `min_fraction` of the original points. Its `score` is the mean probability over
those points.

**Prototypes of an affordance.** Class-specific models: the affordance's own prototypes, ranked by
their highest activation over the covered points. Shared prototypes (multi-label): all prototypes,
ranked by their contribution to the affordance's logit. The `top_k` first are reported.

**Contributions.** The head is linear over activations, `logit_c = sum_j a_j W[c, j] + b_c` per
point, so over the covered points the mean logit is exactly `bias + sum_j contribution_j` with
`contribution_j = W[c, j] * mean(a_j)`. Each reported prototype has its `contribution` and its
`share` of the total evidence, contribution_j / sum_j' |contribution_j'| (in [-1, 1]; negative
for evidence against the affordance); `other_contribution` sums the prototypes not reported, so
`bias + sum(contribution) + other_contribution == logit` (up to the float32 rounding of
the model's logits).

**Familiarity.** Prototypes are densities, so an explanation can say where no prototype is
active, i.e. where the model has no case for its prediction. A point is *unfamiliar* when its best
normalised similarity max_j exp(log p_j - log p_j,max) is below a threshold: by default the
projection set's 1 % quantile of that quantity, recorded by `xpoint project` (so at most 1 % of
the training points would count as unfamiliar); for an unprojected model
`DEFAULT_FAMILIARITY_THRESHOLD` (0.05: no prototype is within 5 % of its peak density); or the
`familiarity` argument. `Explanation.familiar` marks the familiar points; the fractions are
reported overall and per affordance.

**The JSON document** (`Explanation.data`, written as `explanation.json`; schema
`"xpoint.explanation"`, `version` 1; point indices index the file's original points unless said
otherwise):

- `schema`, `version`; `summary`: the plain text `xpoint explain` prints.
- `input`: `path` (null for an array), `name` (the sentence's object), `format` (file
  extension, or "array"), `index` (the shape of an .h5, else null), `shape_id`, `category` (from
  an .h5, else null), `original_points` (M), `finite_points`, `model_points` (N), `centroid`
  (3 numbers) and `scale` (original = normalised * scale + centroid), `has_labels`.
- `model`: `path`, `sha256` of the checkpoint file, `backbone`, `task` (multiclass /
  multilabel), `projected`, `num_prototypes`, `prototypes_per_class`, `shared_prototypes`,
  `num_points`, `class_names`, `eval_mode` (always true: the model is put in eval mode).
- `prediction.classes`: class name -> number of original points predicted as it.
- `affordances`: one object per explained affordance, most points first: `name`, `class_index`
  (logit column), `score` (mean probability over its points), `points`, `fraction` (of M),
  `unfamiliar_fraction` (of its points), `logit` (mean over its points), `bias`,
  `other_contribution`, `sentence`, with labels also `ground_truth_points` and `iou`, and
  `prototypes`: the `top_k` most activated (class-specific) or contributing (shared) ones, each
  `prototype` (index), `class`, `activation` (highest over the affordance's points),
  `mean_activation`, `similarity` (highest normalised similarity), `peak_point`, `contribution`,
  `share`, `weight` (head weight W[c, j]), `mu`, `sigma`, `projected`, `source` (`shape_id`,
  `category`, `point_index` of the training point its anchor sits on, or null) and
  `training_examples`: its top-k training cases from the projection, each `shape_id`,
  `category`, `activation`, `point_index` and `patch_size` (indices into that training shape);
  empty for an unprojected model.
- `familiarity`: `threshold`, `threshold_source` ("projection set quantile 0.01", "default" or
  "argument"), `measure`, `unfamiliar_points`, `unfamiliar_fraction` (of the finite points).
- `provenance`: `created`, `versions`, `platform`, `command`, `timing_s` (seconds per step:
  load_shape, preprocess, forward, explain).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from xpoint.explain.familiarity import DEFAULT_FAMILIARITY_THRESHOLD, familiarity_threshold
from xpoint.explain.types import SCHEMA, SCHEMA_VERSION, Explanation, TrainingExample

from xpoint.affordances import AFFORDANCES, CLASS_NAMES, NO_LABEL_INDEX, NUM_AFFORDANCES
from xpoint.errors import CheckpointError, UsageError, check_at_least

SENTENCE_EXAMPLES = 3
"""How many training objects the sentence names."""

_VERBS = {
    "openable": "open",
    "layable": "lay",
    "sittable": "sit",
    "pourable": "pour",
    "pushable": "push",
    "wrap_grasp": "wrap-grasp",
}


def affordance_verb(name: str) -> str:
    """The verb of an affordance for "This mug can <verb> ..." (`sittable` -> `sit`)."""
    return _VERBS.get(name, name.replace("_", " "))


def _model_info(model: Any, ckpt: Mapping[str, Any]) -> dict[str, Any]:
    from xpoint.runtime import file_sha256

    cfg = ckpt.get("config", {})
    model_cfg = cfg.get("model", {}) if isinstance(cfg, Mapping) else {}
    path = ckpt.get("path")
    sha = file_sha256(path) if path and Path(path).is_file() else None
    protos = model.prototypes
    return {
        "path": str(path) if path else None,
        "sha256": sha,
        "backbone": model_cfg.get("backbone"),
        "task": model.task,
        "projected": ckpt.get("projection") is not None,
        "num_prototypes": int(protos.num_prototypes),
        "prototypes_per_class": model_cfg.get("prototypes_per_class"),
        "shared_prototypes": bool((protos.prototype_class < 0).all()),
        "num_points": _num_points(ckpt),
        "class_names": list(model.class_names),
        "eval_mode": True,
    }


def _num_points(ckpt: Mapping[str, Any]) -> int:
    try:
        return int(ckpt["config"]["data"]["num_points"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(
            f"{ckpt.get('path', 'checkpoint')}: its config has no data.num_points"
        ) from None


def _resolve_shape(shape: Any, index: int | None) -> tuple[Any, str, str | None, int | None]:
    """(LoadedShape, format, path, h5 index) from a LoadedShape, an array or a path."""
    from xpoint.data.shapes import LoadedShape, load_shape, split_h5_index

    if isinstance(shape, LoadedShape):
        return shape, shape.format, str(shape.path), index
    if isinstance(shape, (str, os.PathLike)):
        loaded = load_shape(shape, index=index)
        if loaded.format == "h5" and index is None:
            index = split_h5_index(shape)[1] or 0
        return loaded, loaded.format, str(loaded.path), index
    arr = np.asarray(shape)
    return LoadedShape(points=arr, path=Path("<array>"), format="array"), "array", None, None


def _default_name(loaded: Any, path: str | None) -> str:
    if loaded.format == "h5" and loaded.category:
        return str(loaded.category).lower()
    if path is None:
        return "shape"
    from xpoint.data.shapes import split_h5_index

    return split_h5_index(path)[0].stem


def _training_examples(record: Mapping[str, Any] | None) -> list[TrainingExample]:
    if not record:
        return []
    out = []
    for ex in record.get("examples", []):
        out.append(
            TrainingExample(
                shape_id=str(ex["shape_id"]),
                category=str(ex["category"]),
                activation=float(ex["activation"]),
                point_index=int(ex["point_index"]),
                coords=np.asarray(ex["coords"].float().numpy(), dtype=np.float32),
                heatmap=np.asarray(ex["heatmap"].float().numpy(), dtype=np.float32),
                patch=np.asarray(ex["patch"].numpy(), dtype=np.int64),
            )
        )
    return out


@dataclass
class _Forward:
    """One forward pass, as float64 NumPy arrays over the N model points, and its mapping."""

    prep: Any
    logits: np.ndarray  # (N, C)
    act: np.ndarray  # (N, P) activations
    sim: np.ndarray  # (N, P) normalised similarity
    probs: np.ndarray  # (M, 18) on the original points
    predicted: np.ndarray  # (M,) class index on the original points
    weight: np.ndarray  # (C, P)
    bias: np.ndarray  # (C,)
    mu: np.ndarray  # (P,)
    sigma: np.ndarray  # (P,)
    proto_class: np.ndarray  # (P,)


def _forward(model: Any, prep: Any, device: Any) -> _Forward:
    """Run the model once (inference mode) on the preprocessed points; the model is in eval mode
    on `device` (`explain_shape` places it there for the call)."""
    import torch

    dtype = next(model.parameters()).dtype
    xyz = torch.as_tensor(prep.points, dtype=dtype, device=device).unsqueeze(0)
    with torch.inference_mode():
        out = model(xyz)
        probs = model.affordance_probabilities(out.logits)[0]
        predicted = model.predict_classes(out.logits)[0]
        similarity = model.prototypes.normalised_similarity(out.log_density)[0]
    protos = model.prototypes

    def np64(t: Any) -> np.ndarray:
        return t.detach().cpu().double().numpy()

    return _Forward(
        prep=prep,
        logits=np64(out.logits[0]),
        act=np64(out.activations[0]),
        sim=np64(similarity),
        probs=prep.to_original(probs.float().cpu().numpy()).astype(np.float32),
        predicted=prep.to_original(predicted.cpu().numpy(), fill=NO_LABEL_INDEX).astype(np.int64),
        weight=np64(model.head.weight),
        bias=np64(model.head.bias),
        mu=np64(protos.mu),
        sigma=np64(protos.sigma),
        proto_class=protos.prototype_class.detach().cpu().numpy(),
    )


def _covered(fw: _Forward, a: int, task: str) -> np.ndarray:
    """(M,) bool: the original points on which affordance a is predicted."""
    if task == "multiclass":
        return fw.predicted == a
    covered = np.zeros(fw.prep.num_original, dtype=bool)
    finite = fw.prep.finite
    covered[finite] = fw.probs[finite, a] >= 0.5
    return covered


def _rank_prototypes(
    fw: _Forward, c: int, rows: np.ndarray, contribution: np.ndarray
) -> np.ndarray:
    """Class-specific: c's own prototypes by peak activation over `rows`; shared (or a class
    without prototypes): all prototypes by contribution."""
    own = np.flatnonzero(fw.proto_class == c)
    if own.size == 0:
        return np.argsort(-contribution, kind="stable")
    peak = fw.act[rows][:, own].max(axis=0)
    return own[np.argsort(-peak, kind="stable")]


def _prototype_entry(
    model: Any,
    fw: _Forward,
    j: int,
    c: int,
    covered: np.ndarray,
    contribution: np.ndarray,
    evidence: float,
    record: Mapping[str, Any] | None,
    examples: list[TrainingExample],
) -> dict[str, Any]:
    """The JSON entry of prototype j for the affordance of logit column c."""
    rows = fw.prep.nearest_sample[covered]
    local = fw.act[rows, j]
    cls = int(fw.proto_class[j])
    return {
        "prototype": j,
        "class": "shared" if cls < 0 else str(model.class_names[cls]),
        "activation": float(local.max()),
        "mean_activation": float(local.mean()),
        "similarity": float(fw.sim[rows, j].max()),
        "peak_point": int(np.flatnonzero(covered)[int(np.argmax(local))]),
        "contribution": float(contribution[j]),
        "share": float(contribution[j] / evidence) if evidence > 0 else None,
        "weight": float(fw.weight[c, j]),
        "mu": float(fw.mu[j]),
        "sigma": float(fw.sigma[j]),
        "projected": bool(record is not None and record.get("projected")),
        "source": _source_json(record),
        "training_examples": [
            {
                "shape_id": ex.shape_id,
                "category": ex.category,
                "activation": ex.activation,
                "point_index": ex.point_index,
                "patch_size": int(ex.patch.size),
            }
            for ex in examples
        ],
    }


def _affordance_entry(
    model: Any,
    fw: _Forward,
    a: int,
    covered: np.ndarray,
    top_k: int,
    familiar: np.ndarray,
    records: Mapping[int, Mapping[str, Any]],
    labels: np.ndarray | None,
    heatmaps: dict[int, np.ndarray],
    examples: dict[int, list[TrainingExample]],
) -> dict[str, Any]:
    """The JSON entry of affordance a; fills `heatmaps` and `examples` for its prototypes."""
    c = a  # the logit of affordance a is column a in both tasks
    rows = fw.prep.nearest_sample[covered]  # the model point behind each covered original point
    contribution = fw.weight[c] * fw.act[rows].mean(axis=0)  # (P,)
    evidence = float(np.abs(contribution).sum())
    chosen = [int(j) for j in _rank_prototypes(fw, c, rows, contribution)[:top_k]]
    entries = []
    for j in chosen:
        heatmaps[j] = fw.prep.to_original(fw.act[:, j]).astype(np.float32)
        examples[j] = _training_examples(records.get(j))
        entries.append(
            _prototype_entry(
                model, fw, j, c, covered, contribution, evidence, records.get(j), examples[j]
            )
        )
    entry: dict[str, Any] = {
        "name": AFFORDANCES[a],
        "class_index": c,
        "score": float(np.nanmean(fw.probs[covered, a])),
        "points": int(covered.sum()),
        "fraction": float(covered.sum()) / fw.prep.num_original,
        "unfamiliar_fraction": float((~familiar[covered]).mean()),
        "logit": float(fw.logits[rows, c].mean()),
        "bias": float(fw.bias[c]),
        "other_contribution": float(contribution.sum() - contribution[chosen].sum()),
        "sentence": "",
        "prototypes": entries,
    }
    if labels is not None:
        truth = np.asarray(labels)[:, a] >= 0.5
        union = int((truth | covered).sum())
        entry["ground_truth_points"] = int(truth.sum())
        entry["iou"] = int((truth & covered).sum()) / union if union else None
    return entry


def explain_shape(
    model: Any,
    ckpt: Mapping[str, Any],
    shape: Any,
    *,
    name: str | None = None,
    index: int | None = None,
    top_k: int = 3,
    device: Any = None,
    min_fraction: float = 0.02,
    familiarity: float | None = None,
    remove_outliers: bool = False,
    seed: int = 0,
) -> Explanation:
    """Explain the model's affordance prediction for one shape (see the module docstring).

    Args:
        model: an `XPointNet` with prototypes (run in eval mode; its own mode is kept).
        ckpt: its checkpoint dict (`load_model`'s second value): config (`data.num_points`),
            `path` and, when projected, `projection`.
        shape: a `LoadedShape`, an (M, 3) array, or a path `load_shape` reads.
        name: the object's name in the sentence (default: the file stem; for an `.h5` shape its
            category in lower case; "shape" for an array).
        index: the shape of an `.h5` file.
        top_k: prototypes reported per affordance.
        device: where the model runs for the call (`auto`, `cpu`, `cuda[:i]`, a `torch.device`);
            None: where it is. The model is returned to its device and train/eval mode after.
        min_fraction: an affordance must cover more than this fraction of the points.
        familiarity: the familiarity threshold on the best normalised similarity (default: the
            projection's recorded quantile, else `DEFAULT_FAMILIARITY_THRESHOLD`).
        remove_outliers: drop statistical outliers before resampling (scans).
        seed: seeds the repeats drawn when the shape has fewer points than the model.

    Returns:
        An `Explanation`; `data` is the JSON document (schema `xpoint.explanation`, version 1),
        its arrays are over the M original points.
    """

    from xpoint.data.preprocess import preprocess
    from xpoint.runtime import placed, provenance

    if getattr(model, "prototypes", None) is None:
        raise UsageError("this model has no prototypes (a baseline): it cannot explain itself")
    check_at_least("top_k", top_k, 1)
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded, fmt, path, index = _resolve_shape(shape, index)
    timing["load_shape"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    num_points = _num_points(ckpt)
    prep = preprocess(
        loaded.points, num_points=num_points, remove_outliers=remove_outliers, seed=seed, path=path
    )
    timing["preprocess"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with placed(model, device) as dev:  # the caller's model goes back where it was, as it was
        fw = _forward(model, prep, dev)
    timing["forward"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    m, finite, near = prep.num_original, prep.finite, prep.nearest_sample
    threshold, threshold_source = familiarity_threshold(ckpt, familiarity)
    familiar = np.zeros(m, dtype=bool)
    familiar[finite] = fw.sim.max(axis=1)[near[finite]] >= threshold
    n_finite = int(finite.sum())
    projection = ckpt.get("projection") or None
    records = {int(r["prototype"]): r for r in (projection or {}).get("prototypes", [])}
    heatmaps: dict[int, np.ndarray] = {}
    examples: dict[int, list[TrainingExample]] = {}
    affordances = []
    for a in range(NUM_AFFORDANCES):
        covered = _covered(fw, a, model.task)
        if covered.sum() == 0 or covered.sum() / m <= min_fraction:
            continue
        affordances.append(
            _affordance_entry(
                model, fw, a, covered, top_k, familiar, records, loaded.labels, heatmaps, examples
            )
        )
    affordances.sort(key=lambda e: (-e["points"], e["class_index"]))
    obj_name = name or _default_name(loaded, path)
    for entry in affordances:
        entry["sentence"] = _sentence(obj_name, entry, projection is not None)

    counts = np.bincount(fw.predicted[finite], minlength=len(CLASS_NAMES))
    unfamiliar = int(n_finite - familiar.sum())
    data: dict[str, Any] = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "input": {
            "path": path,
            "name": obj_name,
            "format": fmt,
            "index": index if fmt == "h5" else None,
            "shape_id": loaded.shape_id,
            "category": loaded.category,
            "original_points": m,
            "finite_points": n_finite,
            "model_points": num_points,
            "centroid": [float(v) for v in prep.centroid],
            "scale": float(prep.scale),
            "has_labels": loaded.labels is not None,
        },
        "model": _model_info(model, ckpt),
        "prediction": {
            "classes": {CLASS_NAMES[i]: int(counts[i]) for i in range(len(counts)) if counts[i]}
        },
        "affordances": affordances,
        "familiarity": {
            "threshold": threshold,
            "threshold_source": threshold_source,
            "measure": "max over prototypes of exp(log p - log p_max)",
            "unfamiliar_points": unfamiliar,
            "unfamiliar_fraction": unfamiliar / n_finite if n_finite else 0.0,
        },
        "provenance": provenance(command="explain"),
    }
    timing["explain"] = time.perf_counter() - t0
    data["provenance"]["timing_s"] = {k: round(v, 6) for k, v in timing.items()}
    labels = np.asarray(loaded.labels, dtype=np.float32) if loaded.labels is not None else None
    expl = Explanation(
        data=data,
        points=np.asarray(loaded.points),
        probabilities=fw.probs,
        predicted=fw.predicted,
        familiar=familiar,
        heatmaps=heatmaps,
        examples=examples,
        labels=labels,
    )
    data["summary"] = summary_text(expl)
    return expl


def _source_json(rec: Mapping[str, Any] | None) -> dict[str, Any] | None:
    src = (rec or {}).get("source")
    if not src:
        return None
    return {
        "shape_id": src["shape_id"],
        "category": src["category"],
        "point_index": int(src["point_index"]),
    }


def _sentence(obj_name: str, entry: Mapping[str, Any], projected: bool) -> str:
    verb = affordance_verb(str(entry["name"]))
    head = f"This {obj_name} can {verb}"
    if not projected:
        return (
            f"{head} (score {entry['score']:.2f}, {100 * entry['fraction']:.0f}% of its "
            f"points); the model is not projected, so it has no training objects to show."
        )
    protos = entry["prototypes"]
    examples = protos[0]["training_examples"] if protos else []
    if not examples:
        return (
            f"{head} (score {entry['score']:.2f}); its most active prototype has no "
            f"training objects (it had no candidate points in the projection set)."
        )
    listed = ", ".join(
        f"{ex['category']} {ex['shape_id']} (activation {ex['activation']:.3g})"
        for ex in examples[:SENTENCE_EXAMPLES]
    )
    return f"{head} like these training objects: {listed}."


def summary_text(expl: Explanation) -> str:
    """The plain-text summary `xpoint explain` prints: sentences, prototypes, familiarity."""
    d = expl.data
    inp, mod, fam = d["input"], d["model"], d["familiarity"]
    state = "projected" if mod["projected"] else "not projected"
    lines = [
        f"{inp['path'] or inp['name']}: {inp['original_points']} points -> "
        f"{inp['model_points']} model points ({mod['backbone']}, {mod['task']}, "
        f"{mod['num_prototypes']} prototypes, {state})"
    ]
    if not d["affordances"]:
        lines.append(
            f"No affordance covers more than the minimum fraction of the points; "
            f"the model predicts {_top_class(d)} for most of them."
        )
    for entry in d["affordances"]:
        lines.append(entry["sentence"])
        lines.append(
            f"  {entry['name']}: {entry['points']} points "
            f"({100 * entry['fraction']:.1f}%), score {entry['score']:.2f}, "
            f"mean logit {entry['logit']:.3g} = bias {entry['bias']:.3g} + prototypes, "
            f"unfamiliar {100 * entry['unfamiliar_fraction']:.1f}%"
        )
        for proto in entry["prototypes"]:
            share = (
                "" if proto["share"] is None else f" ({100 * proto['share']:+.0f}% of the evidence)"
            )
            lines.append(
                f"    prototype {proto['prototype']} ({proto['class']}): activation "
                f"{proto['activation']:.3g}, contribution {proto['contribution']:+.3g}"
                f"{share}, weight {proto['weight']:+.2f}, mu {proto['mu']:.2f}, "
                f"sigma {proto['sigma']:.2f}"
            )
    lines.append(
        f"Familiarity: {100 * fam['unfamiliar_fraction']:.1f}% of the points are "
        f"unfamiliar (no prototype's normalised similarity reaches "
        f"{fam['threshold']:.3g}, {fam['threshold_source']})."
    )
    return "\n".join(lines)


def _top_class(d: Mapping[str, Any]) -> str:
    classes = d.get("prediction", {}).get("classes") or {}
    if not classes:
        return "nothing"
    return max(classes.items(), key=lambda kv: kv[1])[0]


__all__ = ["DEFAULT_FAMILIARITY_THRESHOLD", "affordance_verb", "explain_shape", "summary_text"]
