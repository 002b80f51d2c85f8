"""The explanation of shapes: "this mug can grasp like these training objects", where, and how
sure the model can be.

    model, ckpt = load_model("model.pt")
    expl = explain_shape(model, ckpt, "mug.ply", up="auto")
    print(summary_text(expl))
    expls = explain_shapes(model, ckpt, ["a.ply", "b.obj"])   # one forward pass for both

Each batch of shapes runs through the model once, in eval mode under `torch.inference_mode`;
every per-point result is mapped back onto the user's original points (each original point takes
the value of its nearest model input point), so the arrays of an `Explanation` have M rows, one
per point of the file. The records and the JSON schema are defined in `xpoint.explain.types`.

**Orientation.** Models expect +y up (`xpoint.data.orient`). `up="z"` etc. turns that axis of the
file to +y first; `up="auto"` asks the up-axis classifier (`xpoint.orientation`; `up_model`: the
shipped `examples/models/up_axis_synth.pt` by default, or a file) which of the six candidates is
up, and runs only that one through the model. With `up_model="none"` (or no classifier file) it
runs all six candidates in the same forward pass and keeps the one with the most model evidence:
score = familiar share of the points + 0.01 x the mean best log similarity of a non-flat
prototype (`bench/bench_orientation.py` shows that this rarely finds the axis).

**Predicted affordances.** Multi-class: the points whose argmax class is the affordance;
multi-label: the points whose probability of it is >= 0.5. An affordance is explained when it
covers more than `min_fraction` of the original points. Its `score` is the mean probability over
those points.

**Evidence for and against.** The head is linear over activations, `logit_c = sum_j a_j W[c, j]
+ b_c` per point, so over the covered points the mean logit is exactly `bias + sum_j
contribution_j` with `contribution_j = W[c, j] * mean(a_j)` = `bias + evidence_for +
evidence_against`. `prototypes` are the affordance's own prototypes by peak activation
(class-specific models) or all by contribution (shared); `against` the `top_k` most negative
contributions; `other_contribution` the sum over prototypes not in `prototypes`.

**Looks most like.** Each positive contribution is spread evenly over its prototype's training
cases' categories; the shares (per affordance, and over the shape weighted by points) say which
training objects the evidence comes from.

**Familiarity** (`xpoint.explain.familiarity`): three calibrated tests per point and one per shape
(`xpoint.explain.shape_familiarity`: a shape unlike every training shape has all its points
unfamiliar); when more than half of the points are unfamiliar the sentences are hedged.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.affordances import AFFORDANCES, CLASS_NAMES, NO_LABEL_INDEX, NUM_AFFORDANCES
from xpoint.data.orient import CANDIDATE_UPS, choose_up, rotation_to_y_up
from xpoint.errors import UsageError
from xpoint.explain.familiarity import (
    DEFAULT_FAMILIARITY_THRESHOLD,
    FamiliarityCalibration,
    calibration_for,
    compute_scores,
    familiar_points,
    flat_prototypes,
)
from xpoint.explain.options import ExplainOptions
from xpoint.explain.preparation import (
    Prepared,
    PreparedShape,
    model_num_points,
    prepare_one,
    prepare_shapes,
)
from xpoint.explain.shape_familiarity import capture_global
from xpoint.explain.types import (
    AffordanceEvidence,
    CategoryGuess,
    Explanation,
    FamiliarityRecord,
    InputRecord,
    ModelRecord,
    OrientationRecord,
    PrototypeEvidence,
    TrainingCase,
    TrainingExample,
)
from xpoint.tables import percent

SENTENCE_EXAMPLES = 3
"""How many training objects the sentence names."""
MOSTLY_UNFAMILIAR = 0.5
"""Above this unfamiliar share of the points the sentences are hedged."""
LOOKS_LIKE_TOP = 3
"""Categories listed in "looks most like"."""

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


def fmt_score(x: float) -> str:
    """Scores and probabilities: always two decimals."""
    return f"{x:.2f}"


# ------------------------------------------------------------------------------------ inputs


def _model_record(model: Any, ckpt: Mapping[str, Any]) -> ModelRecord:
    from xpoint.runtime import file_sha256

    cfg = ckpt.get("config", {})
    model_cfg = cfg.get("model", {}) if isinstance(cfg, Mapping) else {}
    path = ckpt.get("path")
    protos = model.prototypes
    return ModelRecord(
        path=str(path) if path else None,
        sha256=file_sha256(path) if path and Path(path).is_file() else None,
        backbone=model_cfg.get("backbone"),
        task=model.task,
        projected=ckpt.get("projection") is not None,
        num_prototypes=int(protos.num_prototypes),
        prototypes_per_class=model_cfg.get("prototypes_per_class"),
        shared_prototypes=bool((protos.prototype_class < 0).all()),
        num_points=model_num_points(ckpt),
        class_names=list(model.class_names),
        flat_prototypes=[int(j) for j in np.flatnonzero(flat_prototypes(protos))],
    )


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


# ------------------------------------------------------------------------------- forward pass


@dataclass
class _Head:
    """The head and prototype parameters, float64, shared by all shapes of a batch."""

    weight: np.ndarray  # (C, P)
    bias: np.ndarray  # (C,)
    mu: np.ndarray  # (P,)
    sigma: np.ndarray  # (P,)
    proto_class: np.ndarray  # (P,)
    flat: np.ndarray  # (P,) bool


def _head(model: Any) -> _Head:
    protos = model.prototypes

    def np64(t: Any) -> np.ndarray:
        return t.detach().cpu().double().numpy()

    return _Head(
        weight=np64(model.head.weight),
        bias=np64(model.head.bias),
        mu=np64(protos.mu),
        sigma=np64(protos.sigma),
        proto_class=protos.prototype_class.detach().cpu().numpy(),
        flat=flat_prototypes(protos),
    )


@dataclass
class _Forward:
    """One shape's forward results over its N model points, and its familiarity decision."""

    logits: np.ndarray  # (N, C) float64
    act: np.ndarray  # (N, P) float64
    sim: np.ndarray  # (N, P) normalised similarity
    probs: np.ndarray  # (N, 18) float32
    predicted: np.ndarray  # (N,) int64
    logq: np.ndarray  # (N,) best log similarity of a non-flat prototype
    familiar: np.ndarray  # (N,) bool
    fails: dict[str, np.ndarray]  # test -> (N,) bool
    fam_record: dict[str, Any]
    feature_stat: np.ndarray | None = None  # (N,) the feature test's statistic (calibrated only)
    shape: dict[str, Any] | None = None  # the shape test's record (with a shape calibration)


def _forward_batch(
    model: Any,
    ckpt: Mapping[str, Any],
    xyz: np.ndarray,
    device: Any,
    calibration: FamiliarityCalibration | None,
    familiarity: float | None,
    batch_size: int = 32,
) -> list[_Forward]:
    """Run the model on model inputs xyz (B, N, 3), in chunks of `batch_size`."""
    import torch

    dtype = next(model.parameters()).dtype
    results: list[_Forward] = []
    for start in range(0, len(xyz), batch_size):
        x = torch.as_tensor(xyz[start : start + batch_size], dtype=dtype, device=device)
        with torch.inference_mode():
            with capture_global(model) as captured:
                out = model(x)
            probs = model.affordance_probabilities(out.logits).float().cpu().numpy()
            predicted = model.predict_classes(out.logits).cpu().numpy()
            scores = compute_scores(model, x, out, calibration, captured.get("global"))
            sim = model.prototypes.normalised_similarity(out.log_density).double().cpu().numpy()
        familiar, fails, record = familiar_points(scores, calibration, ckpt, familiarity)
        logits = out.logits.detach().cpu().double().numpy()
        act = out.activations.detach().cpu().double().numpy()
        for b in range(x.shape[0]):
            results.append(
                _Forward(
                    logits=logits[b],
                    act=act[b],
                    sim=sim[b],
                    probs=probs[b],
                    predicted=predicted[b].astype(np.int64),
                    logq=scores.log_similarity[b],
                    familiar=familiar[b],
                    fails={k: v[b] for k, v in fails.items()},
                    fam_record=record,
                    feature_stat=None if scores.feature is None else scores.feature[b],
                    shape=None if scores.shape is None else scores.shape[b],
                )
            )
    return results


def orientation_score(fw: _Forward) -> float:
    """How much model evidence a candidate orientation has (higher = more): the familiar share
    of its model points plus 0.01 x the mean best log similarity (clipped at -10)."""
    logq = np.clip(np.nan_to_num(fw.logq, neginf=-10.0), -10.0, 0.0)
    return float(fw.familiar.mean() + 0.01 * logq.mean())


def _oriented(prep: Any, up: str) -> Any:
    """The `Preprocessed` with its model points (and centroid) turned so `up` becomes +y."""
    if up == "y":
        return prep
    rot = rotation_to_y_up(up)
    return dataclasses.replace(
        prep,
        points=(prep.points.astype(np.float64) @ rot.T).astype(np.float32),
        centroid=rot @ np.asarray(prep.centroid, dtype=np.float64),
    )


# ---------------------------------------------------------------------------------- evidence


def _source_json(rec: Mapping[str, Any] | None) -> dict[str, Any] | None:
    src = (rec or {}).get("source")
    if not src:
        return None
    return {
        "shape_id": src["shape_id"],
        "category": src["category"],
        "point_index": int(src["point_index"]),
    }


def _prototype_evidence(
    model: Any,
    head: _Head,
    fw: _Forward,
    j: int,
    c: int,
    covered: np.ndarray,
    rows: np.ndarray,
    contribution: np.ndarray,
    evidence: float,
    record: Mapping[str, Any] | None,
) -> PrototypeEvidence:
    """Prototype j's evidence for the affordance of logit column c."""
    local = fw.act[rows, j]
    cls = int(head.proto_class[j])
    cases = [
        TrainingCase(
            shape_id=str(ex["shape_id"]),
            category=str(ex["category"]),
            activation=float(ex["activation"]),
            point_index=int(ex["point_index"]),
            patch_size=int(np.asarray(ex["patch"]).size),
        )
        for ex in (record or {}).get("examples", [])
    ]
    return PrototypeEvidence(
        prototype=j,
        class_name="shared" if cls < 0 else str(model.class_names[cls]),
        activation=float(local.max()),
        mean_activation=float(local.mean()),
        similarity=float(fw.sim[rows, j].max()),
        peak_point=int(np.flatnonzero(covered)[int(np.argmax(local))]),
        contribution=float(contribution[j]),
        share=float(contribution[j] / evidence) if evidence > 0 else None,
        weight=float(head.weight[c, j]),
        mu=float(head.mu[j]),
        sigma=float(head.sigma[j]),
        projected=bool(record is not None and record.get("projected")),
        source=_source_json(record),
        training_examples=cases,
        flat=bool(head.flat[j]),
    )


def _looks_like(weighted: list[tuple[float, PrototypeEvidence]]) -> list[CategoryGuess]:
    """Categories behind positive evidence: each weight spread evenly over its training cases."""
    totals: dict[str, float] = {}
    for weight, proto in weighted:
        cases = proto.training_examples
        if weight <= 0 or not cases:
            continue
        for case in cases:
            totals[case.category] = totals.get(case.category, 0.0) + weight / len(cases)
    total = sum(totals.values())
    if total <= 0:
        return []
    ranked = sorted(totals.items(), key=lambda kv: (-kv[1], kv[0]))
    return [CategoryGuess(category=k, share=v / total) for k, v in ranked]


def _affordance(
    model: Any,
    head: _Head,
    fw: _Forward,
    prep: Any,
    a: int,
    covered: np.ndarray,
    familiar: np.ndarray,
    top_k: int,
    records: Mapping[int, Mapping[str, Any]],
    labels: np.ndarray | None,
    probs: np.ndarray,
) -> tuple[AffordanceEvidence, list[tuple[float, PrototypeEvidence]]]:
    """Affordance a's evidence, and (weight, prototype) pairs of all positive evidence."""
    c = a  # the logit of affordance a is column a in both tasks
    rows = prep.nearest_sample[covered]
    contribution = head.weight[c] * fw.act[rows].mean(axis=0)  # (P,)
    evidence = float(np.abs(contribution).sum())
    own = np.flatnonzero(head.proto_class == c)
    if own.size:
        order = own[np.argsort(-fw.act[rows][:, own].max(axis=0), kind="stable")]
    else:
        order = np.argsort(-contribution, kind="stable")
    chosen = [int(j) for j in order[:top_k]]
    neg = [int(j) for j in np.argsort(contribution, kind="stable")[:top_k] if contribution[j] < 0]
    positive = [int(j) for j in np.flatnonzero(contribution > 0)]

    def ev(j: int) -> PrototypeEvidence:
        return _prototype_evidence(
            model, head, fw, j, c, covered, rows, contribution, evidence, records.get(j)
        )

    weighted = [(float(contribution[j]), ev(j)) for j in positive]
    entry = AffordanceEvidence(
        name=AFFORDANCES[a],
        class_index=c,
        score=float(np.nanmean(probs[covered, a])),
        points=int(covered.sum()),
        fraction=float(covered.sum()) / prep.num_original,
        unfamiliar_fraction=float((~familiar[covered]).mean()),
        logit=float(fw.logits[rows, c].mean()),
        bias=float(head.bias[c]),
        other_contribution=float(contribution.sum() - contribution[chosen].sum()),
        sentence="",
        prototypes=[ev(j) for j in chosen],
        evidence_for=float(contribution[contribution > 0].sum()),
        evidence_against=float(contribution[contribution < 0].sum()),
        against=[ev(j) for j in neg],
        looks_like=_looks_like(weighted)[:LOOKS_LIKE_TOP],
    )
    if labels is not None:
        truth = np.asarray(labels)[:, a] >= 0.5
        union = int((truth | covered).sum())
        entry.ground_truth_points = int(truth.sum())
        entry.iou = int((truth & covered).sum()) / union if union else None
    return entry, [(w * entry.points, p) for w, p in weighted]


# --------------------------------------------------------------------------------- sentences


def _cases_text(entry: AffordanceEvidence) -> str:
    protos = entry.prototypes
    examples = protos[0].training_examples if protos else []
    return ", ".join(
        f"{ex.category} {ex.shape_id} (activation {ex.activation:.2f})"
        for ex in examples[:SENTENCE_EXAMPLES]
    )


def _sentence(obj: str, entry: AffordanceEvidence, projected: bool, unfamiliar: float) -> str:
    """The plain-language sentence; hedged when most of the shape is unfamiliar."""
    verb = affordance_verb(entry.name)
    listed = _cases_text(entry) if projected else ""
    if unfamiliar > MOSTLY_UNFAMILIAR:
        head = (
            f"xpoint has no training case for most of this {obj} ({percent(unfamiliar)} of "
            f"its points are unfamiliar), so '{verb}' (score {fmt_score(entry.score)}) is a guess"
        )
        return f"{head}; the closest cases are {listed}." if listed else f"{head}."
    head = f"This {obj} can {verb}"
    if not projected:
        return (
            f"{head} (score {fmt_score(entry.score)}, {percent(entry.fraction)} of its "
            f"points); the model is not projected, so it has no training objects to show."
        )
    if not listed:
        return (
            f"{head} (score {fmt_score(entry.score)}); its most active prototype has no "
            f"training objects (it had no candidate points in the projection set)."
        )
    return f"{head} like these training objects: {listed}."


# ---------------------------------------------------------------------------------- assembly


def _orientation_for(
    requested: str, candidates: Sequence[str], fws: Sequence[_Forward], choice: Any = None
) -> tuple[int, OrientationRecord]:
    """The chosen candidate's position and the orientation record (`choice`: the up-axis
    classifier's `UpChoice`, whose up is the only candidate)."""
    if requested != "auto":
        return 0, OrientationRecord(requested=requested, up=requested)
    if choice is not None:
        return 0, OrientationRecord(
            requested="auto",
            up=choice.up,
            scores=dict(choice.probabilities),
            margin=choice.margin,
            uncertain=choice.uncertain,
            method="classifier",
            probabilities=dict(choice.probabilities),
            up_model=str(choice.model),
        )
    scores = {u: round(orientation_score(fw), 6) for u, fw in zip(candidates, fws)}
    best, margin, uncertain = choose_up(scores)
    rec = OrientationRecord(
        requested="auto",
        up=best,
        scores=scores,
        margin=round(margin, 6),
        uncertain=uncertain,
        method="familiarity",
    )
    return list(candidates).index(best), rec


def _up_choices(opt: ExplainOptions, prepared: Sequence[Any]) -> list[Any]:
    """Per shape, the up-axis classifier's `UpChoice` (`up="auto"` with a classifier) or None."""
    if opt.up != "auto":
        return [None] * len(prepared)
    from xpoint.orientation.classify import resolve_up_classifier

    clf = resolve_up_classifier(opt.up_model)
    if clf is None:
        return [None] * len(prepared)
    return [clf.choose(p.prep.points, seed=opt.seed) for p in prepared]


def _assemble(
    model: Any,
    ckpt: Mapping[str, Any],
    head: _Head,
    p: Prepared,
    prep: Any,
    fw: _Forward,
    orientation: OrientationRecord,
    opt: ExplainOptions,
    model_rec: ModelRecord,
) -> Explanation:
    """The `Explanation` of one prepared shape from its chosen forward pass."""
    from xpoint.runtime import provenance

    t0 = time.perf_counter()
    m, finite, near = prep.num_original, prep.finite, prep.nearest_sample
    probs = prep.to_original(fw.probs).astype(np.float32)
    predicted = prep.to_original(fw.predicted, fill=NO_LABEL_INDEX).astype(np.int64)
    familiar = np.zeros(m, dtype=bool)
    familiar[finite] = fw.familiar[near[finite]]
    n_finite = int(finite.sum())
    unfamiliar = int(n_finite - familiar.sum())
    unf_frac = unfamiliar / n_finite if n_finite else 0.0
    projection = ckpt.get("projection") or None
    records = {int(r["prototype"]): r for r in (projection or {}).get("prototypes", [])}
    labels = np.asarray(p.loaded.labels, dtype=np.float32) if p.loaded.labels is not None else None
    affordances, weighted = [], []
    for a in range(NUM_AFFORDANCES):
        if model.task == "multiclass":
            covered = predicted == a
        else:
            covered = np.zeros(m, dtype=bool)
            covered[finite] = probs[finite, a] >= 0.5
        if covered.sum() == 0 or covered.sum() / m <= opt.min_fraction:
            continue
        entry, w = _affordance(
            model, head, fw, prep, a, covered, familiar, opt.top_k, records, labels, probs
        )
        affordances.append(entry)
        weighted += w
    affordances.sort(key=lambda e: (-e.points, e.class_index))
    for entry in affordances:
        entry.sentence = _sentence(p.name, entry, projection is not None, unf_frac)
    heatmaps, examples = _heatmaps(affordances, prep, fw, records)
    fam = FamiliarityRecord(
        unfamiliar_points=unfamiliar,
        unfamiliar_fraction=unf_frac,
        failed_points={
            k: int(v[near[finite]].sum()) if n_finite else 0 for k, v in fw.fails.items()
        },
        mostly_unfamiliar=unf_frac > MOSTLY_UNFAMILIAR,
        shape=fw.shape,
        **fw.fam_record,
    )
    counts = np.bincount(predicted[finite], minlength=len(CLASS_NAMES))
    rot = rotation_to_y_up(orientation.up)
    inp = _input_record(p, prep, orientation.up, labels is not None)
    sim = np.full(m, np.nan)
    sim[finite] = np.exp(fw.logq[near[finite]])
    top = np.full(m, -1, dtype=np.int64)
    top[finite] = fw.act.argmax(axis=1)[near[finite]]
    prov = provenance(command=opt.command or "explain")
    timing = dict(p.timing)
    timing["explain"] = time.perf_counter() - t0
    prov["timing_s"] = {k: round(v, 6) for k, v in timing.items()}
    expl = Explanation(
        points=(np.asarray(p.points, dtype=np.float64) @ rot.T).astype(np.asarray(p.points).dtype)
        if orientation.up != "y"
        else np.asarray(p.points),
        probabilities=probs,
        predicted=predicted,
        familiar=familiar,
        heatmaps=heatmaps,
        examples=examples,
        labels=labels,
        similarity=sim,
        top_prototype=top,
        input=inp,
        model=model_rec,
        affordances=affordances,
        familiarity=fam,
        orientation=orientation,
        looks_like=_looks_like(weighted)[:LOOKS_LIKE_TOP],
        prediction={CLASS_NAMES[i]: int(counts[i]) for i in range(len(counts)) if counts[i]},
        provenance=prov,
    )
    expl.summary = summary_text(expl)
    expl.refresh()
    return expl


def _heatmaps(
    affordances: list[AffordanceEvidence],
    prep: Any,
    fw: _Forward,
    records: Mapping[int, Mapping[str, Any]],
) -> tuple[dict[int, np.ndarray], dict[int, list[TrainingExample]]]:
    """Heatmaps (on the original points) and training examples of every reported prototype."""
    heatmaps: dict[int, np.ndarray] = {}
    examples: dict[int, list[TrainingExample]] = {}
    for entry in affordances:
        for proto in entry.prototypes + entry.against:
            j = proto.prototype
            if j not in heatmaps:
                heatmaps[j] = prep.to_original(fw.act[:, j]).astype(np.float32)
                examples[j] = _training_examples(records.get(j))
    return heatmaps, examples


def _input_record(p: Prepared, prep: Any, up: str, has_labels: bool) -> InputRecord:
    """The `input` record of a prepared shape."""
    return InputRecord(
        path=p.path,
        name=p.name,
        format=p.fmt,
        index=p.index if p.fmt == "h5" else None,
        shape_id=p.loaded.shape_id,
        category=p.loaded.category,
        original_points=prep.num_original,
        finite_points=int(prep.finite.sum()),
        model_points=int(prep.points.shape[0]),
        centroid=[float(v) for v in prep.centroid],
        scale=float(prep.scale),
        has_labels=has_labels,
        up=up,
        removed=dict(p.removed),
        warnings=list(p.warnings),
    )


def explain_shapes(
    model: Any,
    ckpt: Mapping[str, Any],
    shapes: Sequence[Any],
    *,
    names: Sequence[str | None] | None = None,
    indices: Sequence[int | None] | None = None,
    device: Any = None,
    batch_size: int = 32,
    **options: Any,
) -> list[Explanation]:
    """Explain B shapes with one forward pass per `batch_size` model inputs (6 per shape with
    `up="auto"`).

    Args:
        model: an `XPointNet` with prototypes (put in eval mode here; not moved).
        ckpt: its checkpoint dict (`load_model`'s second value): config (`data.num_points`),
            `path` and, when projected, `projection`.
        shapes: each a path (`load_shape` reads it; `.h5` as `file.h5#I`), an (M, 3) array,
            a `LoadedShape` or a `PreparedShape` (`prepare_shapes`, same options).
        names: the object's name per shape in the sentences (default: the file stem; an `.h5`
            shape's category in lower case; "shape" for an array).
        indices: the shape of an `.h5` file, per shape.
        device: where the model runs for the call (`auto`, `cpu`, `cuda[:i]`, a `torch.device`;
            None: where it is); the model is given back on its device and in its train/eval
            mode (`xpoint.runtime.placed`).
        batch_size: model inputs per forward pass.
        **options: `ExplainOptions` fields: `up` ("y", "-y", "z", "-z", "x", "-x" or "auto";
            default "y"), `top_k` (3), `min_fraction` (0.02), `familiarity` (override of the
            prototype test's threshold, in [0, 1]), `remove_outliers`, `remove_plane`,
            `largest_cluster` (False), `sample_points` (points sampled from a mesh, 10000),
            `seed` (0), `command` (recorded in provenance), `up_model` (with `up="auto"`: an
            up-axis model file or `UpClassifier`; None: the shipped one; "none": the model's
            own familiarity score instead).

    Returns:
        One `Explanation` per shape, in order.

    Raises:
        UsageError (a ValueError): bad options; DataError: unreadable or unusable shapes.
    """
    from xpoint.runtime import placed

    opt = ExplainOptions(**options)
    opt.check()
    if getattr(model, "prototypes", None) is None:
        raise UsageError("this model has no prototypes (a baseline): it cannot explain itself")
    n = model_num_points(ckpt)
    names = list(names) if names is not None else [None] * len(shapes)
    indices = list(indices) if indices is not None else [None] * len(shapes)
    prepared = [prepare_one(s, nm, ix, opt, n) for s, nm, ix in zip(shapes, names, indices)]
    choices = _up_choices(opt, prepared)
    cands = [
        [c.up] if c is not None else list(CANDIDATE_UPS) if opt.up == "auto" else [opt.up]
        for c in choices
    ]
    preps = [[_oriented(p.prep, u) for u in cs] for p, cs in zip(prepared, cands)]
    xyz = np.stack([q.points for row in preps for q in row]) if preps else np.zeros((0, n, 3))
    t0 = time.perf_counter()
    with placed(model, device) as dev:  # eval mode on dev; given back where and as it was
        calibration = calibration_for(model, ckpt)
        fws = _forward_batch(model, ckpt, xyz, dev, calibration, opt.familiarity, batch_size)
    forward_s = (time.perf_counter() - t0) / max(1, len(prepared))
    head, model_rec = _head(model), _model_record(model, ckpt)
    out, lo = [], 0
    for i, p in enumerate(prepared):
        k = len(cands[i])
        pos, orientation = _orientation_for(opt.up, cands[i], fws[lo : lo + k], choices[i])
        p.timing["forward"] = forward_s
        out.append(
            _assemble(
                model, ckpt, head, p, preps[i][pos], fws[lo + pos], orientation, opt, model_rec
            )
        )
        lo += k
    return out


def explain_shape(
    model: Any,
    ckpt: Mapping[str, Any],
    shape: Any,
    *,
    name: str | None = None,
    index: int | None = None,
    device: Any = None,
    **options: Any,
) -> Explanation:
    """Explain one shape: `explain_shapes([shape], ...)[0]` (see there for the options)."""
    return explain_shapes(
        model, ckpt, [shape], names=[name], indices=[index], device=device, **options
    )[0]


# ----------------------------------------------------------------------------------- summary


def _looks_like_text(guesses: Sequence[CategoryGuess]) -> str:
    return ", ".join(f"{g.category} {100 * g.share:.0f}%" for g in guesses)


def _orientation_line(o: OrientationRecord | None) -> str | None:
    if o is None:
        return None
    if o.requested != "auto":
        note = " (the model's convention)" if o.up == "y" else ""
        return f"Orientation: the file's {o.up} axis is up{note}."
    ranked = sorted(o.scores.items(), key=lambda kv: -kv[1])
    alts = ", ".join(f"{u} {s:.2f}" for u, s in ranked[:3])
    verdict = "uncertain: check it, or pass --up" if o.uncertain else "clear"
    if o.method == "classifier":
        return (
            f"Orientation: chose {o.up} as up (--up auto, up-axis classifier; probabilities "
            f"{alts}; {verdict})."
        )
    return (
        f"Orientation: chose {o.up} as up (--up auto; scores {alts}; margin "
        f"{o.margin:.3f}, {verdict})."
    )


def _proto_line(proto: PrototypeEvidence) -> str:
    share = "" if proto.share is None else f" ({100 * proto.share:+.0f}% of the evidence)"
    flat = ", flat" if proto.flat else ""
    return (
        f"prototype {proto.prototype} ({proto.class_name}): activation {proto.activation:.3f}, "
        f"contribution {proto.contribution:+.3f}{share}, weight {proto.weight:+.2f}, "
        f"mu {proto.mu:.2f}, sigma {proto.sigma:.2f}{flat}"
    )


def _familiarity_line(fam: FamiliarityRecord) -> str:
    failed = fam.failed_points or {}
    why = {
        "surface": "not a surface (noise or a volume)",
        "feature": "unlike any training point",
        "prototype": "no non-flat prototype fits",
        "shape": "made unfamiliar by the shape test",
    }
    parts = [f"{why.get(k, k)} {v}" for k, v in failed.items() if v]
    detail = f" ({'; '.join(parts)} points)" if parts else ""
    lead = (
        "xpoint has no training case for most of this shape: treat the predictions as guesses. "
        if fam.mostly_unfamiliar
        else ""
    )
    shape = fam.shape or {}
    whole = (
        f" The shape as a whole is unlike every training shape (shape statistic "
        f"{shape['statistic']:.2f} >= threshold {shape['threshold']:.2f})."
        if shape.get("failed")
        else ""
    )
    return (
        f"Familiarity: {lead}{percent(fam.unfamiliar_fraction)} of the points are unfamiliar, "
        f"i.e. the model has seen nothing like them in training{detail}.{whole}"
    )


def summary_text(expl: Explanation) -> str:
    """The plain-text summary `xpoint explain` prints: orientation, sentences, evidence for and
    against each affordance (logit = bias + for + against), "looks most like", familiarity."""
    inp, mod, fam = expl.input, expl.model, expl.familiarity
    assert inp is not None and mod is not None and fam is not None
    state = "projected" if mod.projected else "not projected"
    lines = [
        f"{inp.path or inp.name}: {inp.original_points} points -> {inp.model_points} model "
        f"points ({mod.backbone}, {mod.task}, {mod.num_prototypes} prototypes, {state})"
    ]
    line = _orientation_line(expl.orientation)
    if line:
        lines.append(line)
    for key, count in (inp.removed or {}).items():
        lines.append(f"Removed before sampling: {count} points ({key}).")
    for warning in inp.warnings:
        lines.append(f"Warning: {warning}.")
    if expl.looks_like:
        lines.append(f"Looks most like (training objects behind the evidence): "
                     f"{_looks_like_text(expl.looks_like)}.")  # fmt: skip
    if not expl.affordances:
        top = max(expl.prediction.items(), key=lambda kv: kv[1])[0] if expl.prediction else "-"
        lines.append(
            f"No affordance covers more than the minimum fraction of the points; "
            f"the model predicts {top} for most of them."
        )
    for e in expl.affordances:
        lines.append(e.sentence)
        lines.append(
            f"  {e.name}: {e.points} points ({percent(e.fraction)}), score {fmt_score(e.score)}, "
            f"unfamiliar {percent(e.unfamiliar_fraction)}; mean logit {e.logit:+.3f} = bias "
            f"{e.bias:+.3f} + for {e.evidence_for:+.3f} + against {e.evidence_against:+.3f}"
        )
        if e.looks_like:
            lines.append(f"  evidence from: {_looks_like_text(e.looks_like)}")
        for proto in e.prototypes:
            lines.append(f"    for: {_proto_line(proto)}")
        for proto in e.against:
            lines.append(f"    against: {_proto_line(proto)}")
    lines.append(_familiarity_line(fam))
    return "\n".join(lines)


__all__ = [
    "DEFAULT_FAMILIARITY_THRESHOLD",
    "ExplainOptions",
    "PreparedShape",
    "affordance_verb",
    "explain_shape",
    "explain_shapes",
    "model_num_points",
    "orientation_score",
    "prepare_shapes",
    "summary_text",
]
