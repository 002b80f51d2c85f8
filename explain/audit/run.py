"""`audit_model`: every prototype metric in one streaming pass over the audit data.

One pass over the data (batched) computes per batch the supports R_j(x), their ground-truth
composition, the running top-K shapes of every prototype (purity, part purity, energy, effective
support), the consistency indicators, the win counts (dead prototypes), the stability
perturbations (one extra forward each), and the deletion / insertion curves of the first
`faithfulness_shapes` shapes. Memory grows with the data only by (S, P) booleans, the
(S, N, 18) probabilities for the model's metrics and, for the suppression test, the cached
(S, N, P) activations. The definitions are in the modules of `xpoint.explain.audit`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from xpoint.errors import DataError, UsageError
from xpoint.explain.audit import _model, ranks
from xpoint.explain.audit.faithfulness import (
    DELETION_FRACTIONS,
    INSERTION_FRACTIONS,
    Evidence,
    deletion_insertion,
    evidence_scores,
    summarise_curves,
    suppression_drops,
)
from xpoint.explain.audit.purity import activation_energy, effective_support, purity_table
from xpoint.explain.audit.redundancy import (
    DUPLICATE_COSINE,
    DUPLICATE_LOG_SIGMA,
    DUPLICATE_MU,
    anchor_duplicate_pairs,
    dead_prototypes,
    duplicate_clusters,
    own_class_wins,
    source_duplicate_pairs,
    win_counts,
)
from xpoint.explain.audit.specificity import class_specificity
from xpoint.explain.audit.stability import (
    CONSISTENT_THRESHOLD,
    PERTURBATIONS,
    StabilityAccumulator,
    consistency_indicator,
    consistency_scores,
    eligible,
    jaccard,
)
from xpoint.explain.audit.support import (
    TopKShapes,
    class_masks,
    support_fractions,
    support_indices,
    support_mask,
    support_size,
)
from xpoint.records import AuditSummary

SCHEMA = "xpoint.audit"
SCHEMA_VERSION = 2
"""2: `dead` is a win share below 1 % of the class's points (`xpoint.health.DEAD_SHARE`), not
"never wins"; `win_share` and `own_wins` columns added."""
CAP_MU = 0.9
"""Prototypes with mu >= 0.9 are caps (a density peaked at the anchor); below, rings."""
PART_RELATED = 0.5
"""A prototype is part-related (PIP-Net) when its purity exceeds this."""
FEW_POINTS = 0.25
"""A prototype fires on few points when its effective support is below this fraction of k (the
paper's section 5.2 "cut" prototype, which fires on a single point instead of the blade)."""


@dataclass(frozen=True)
class AuditThresholds:
    """Pass/fail gates of an audit; None = not checked.

    min_purity: the mean purity over prototypes must be >= this.
    min_consistency: the share of consistent prototypes (EvalProtoPNet's consistency score,
        among prototypes with eligible shapes) must be >= this.
    max_dead: at most this many dead prototypes.
    max_duplicates: at most this many redundant prototypes (sum over duplicate clusters of
        size - 1).
    """

    min_purity: float | None = None
    min_consistency: float | None = None
    max_dead: int | None = None
    max_duplicates: int | None = None


@dataclass
class AuditResult:
    """What `audit_model` returns.

    table: a row per prototype (columns listed in `TABLE_COLUMNS`).
    summary: JSON-ready dict: options, data, model metrics, means, counts, duplicates,
        faithfulness curves and areas, suppression, thresholds with pass/fail, provenance.
    """

    table: Any
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        """True when every requested threshold passed (or none was requested)."""
        return bool(self.summary.get("passed", True))

    @property
    def record(self) -> AuditSummary:
        """The summary as a typed record (`xpoint.records.AuditSummary`: the schema's one
        description)."""
        return AuditSummary.from_dict(self.summary)

    def write_csv(self, path: str | Path) -> None:
        """Write the table as CSV, atomically."""
        from xpoint.io import atomic_path

        with atomic_path(path) as tmp:
            self.table.to_csv(tmp, index=False)

    def write_json(self, path: str | Path) -> None:
        """Write the summary (NaN as null) with the table's records, atomically."""
        from xpoint.io import write_json

        write_json(path, _jsonable({**self.summary, "prototypes": self.table.to_dict("records")}))


TABLE_COLUMNS: tuple[str, ...] = (
    "prototype",
    "affordance",
    "class",
    "shared",
    "purity",
    "best_affordance",
    "best_purity",
    "label_aligned",
    "part_purity",
    "energy",
    "effective_support",
    "few_points",
    "specificity",
    "weight_argmax_ok",
    "consistency",
    "consistent",
    "consistency_shapes",
    "stability_jitter",
    "stability_resample",
    "stability_rotation",
    "indicator_stability_jitter",
    "indicator_stability_resample",
    "indicator_stability_rotation",
    "mu",
    "sigma",
    "kind",
    "dead",
    "wins",
    "own_wins",
    "win_share",
    "duplicate_of",
    "suppression_drop_mIoU",
    "suppression_drop_mAP",
    "suppression_drop_class_aIoU",
    "suppression_drop_class_AP",
    "top_activation",
    "top_shape",
    "top_shapes",
)


def _jsonable(obj: Any) -> Any:
    """NaN / inf -> None, numpy -> Python, recursively (`xpoint.metrics.to_json`)."""
    from xpoint.metrics import to_json

    return to_json(obj)


def _batches(
    dataset: Any, batch_size: int, limit: int | None, starts: Sequence[int] | None = None
) -> Iterator[dict[str, Any]]:
    """Stacked batches of sample dicts: points (B, N, 3), labels (B, N, 18), part_id (B, N);
    the batches beginning at `starts` (default: all of them, in order)."""
    total = len(dataset) if limit is None else min(len(dataset), int(limit))
    for start in range(0, total, batch_size) if starts is None else starts:
        samples = [dataset[i] for i in range(start, min(start + batch_size, total))]
        for pos, s in enumerate(samples):
            if s.get("labels") is None:
                raise DataError(
                    f"shape {s.get('shape_id', start + pos)}: the audit needs "
                    "ground-truth labels and this data has none"
                )
        counts = {int(s["points"].shape[0]) for s in samples}
        if len(counts) > 1:
            raise DataError(
                f"shapes have different point counts {sorted(counts)}; load the data "
                "with a fixed num_points"
            )
        n = counts.pop()
        yield {
            "points": torch.stack(
                [torch.as_tensor(s["points"], dtype=torch.float32) for s in samples]
            ),
            "labels": torch.stack(
                [torch.as_tensor(s["labels"], dtype=torch.float32) for s in samples]
            ),
            "part_id": torch.stack(
                [
                    torch.as_tensor(s["part_id"], dtype=torch.int64)
                    if s.get("part_id") is not None
                    else torch.full((n,), -1, dtype=torch.int64)
                    for s in samples
                ]
            ),
            "index": [int(s.get("index", start + pos)) for pos, s in enumerate(samples)],
            "shape_id": [str(s.get("shape_id", start + pos)) for pos, s in enumerate(samples)],
        }


def _own(values: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
    """values (B, P, C) -> (B, P): entry [b, j, c(j)]."""
    idx = classes.view(1, -1, 1).expand(values.shape[0], -1, 1)
    return torch.gather(values, -1, idx).squeeze(-1)


def _stability_batch(
    model: Any,
    points: torch.Tensor,
    act: torch.Tensor,
    masks: torch.Tensor,
    indicator: torch.Tensor,
    classes_t: torch.Tensor,
    fraction: float,
    kind: str,
    kind_id: int,
    indices: list[int],
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Jaccard (B, P) and unchanged indicator (B, P) of one perturbation of one batch."""
    perturb = PERTURBATIONS[kind]
    moved, picks = [], []
    cpu_points = points.detach().cpu().numpy()
    for b, index in enumerate(indices):
        rng = np.random.default_rng([seed, index, kind_id])
        new, pick = perturb(cpu_points[b], rng)
        moved.append(torch.as_tensor(np.ascontiguousarray(new), dtype=points.dtype))
        picks.append(torch.as_tensor(pick, dtype=torch.long))
    moved_t = torch.stack(moved).to(points.device)
    pick_t = torch.stack(picks).to(points.device)  # (B, n)
    _, act_new = _model.forward(model, moved_t)
    act_old = torch.gather(act, 1, pick_t.unsqueeze(-1).expand(-1, -1, act.shape[-1]))
    masks_old = torch.gather(masks, 1, pick_t.unsqueeze(-1).expand(-1, -1, masks.shape[-1]))
    k_new = support_size(pick_t.shape[1], fraction)
    jac = jaccard(support_mask(act_old, k_new), support_mask(act_new, k_new))
    frac_new = _own(support_fractions(support_indices(act_new, k_new), masks_old), classes_t)
    unchanged = consistency_indicator(frac_new) == indicator
    return jac.cpu().numpy(), unchanged.cpu().numpy()


def check_thresholds(
    summary: Mapping[str, Any], thresholds: AuditThresholds | None
) -> list[dict[str, Any]]:
    """Evaluate the requested thresholds against an audit summary.

    Returns:
        One record per requested threshold: {"name", "value", "threshold", "passed"}.
    """
    if thresholds is None:
        return []
    means, counts = summary["means"], summary["counts"]
    checks = [
        ("min_purity", thresholds.min_purity, means.get("purity"), lambda v, t: v >= t),
        (
            "min_consistency",
            thresholds.min_consistency,
            summary.get("consistency_score"),
            lambda v, t: v >= t,
        ),
        ("max_dead", thresholds.max_dead, counts.get("dead"), lambda v, t: v <= t),
        ("max_duplicates", thresholds.max_duplicates, counts.get("redundant"), lambda v, t: v <= t),
    ]
    out = []
    for name, limit, value, ok in checks:
        if limit is None:
            continue
        defined = value is not None and not (isinstance(value, float) and math.isnan(value))
        out.append(
            {
                "name": name,
                "value": value if defined else None,
                "threshold": limit,
                "passed": bool(defined and ok(value, limit)),
            }
        )
    return out


@dataclass(frozen=True)
class AuditOptions:
    """The options of one audit: `audit_model`'s keyword arguments (documented there)."""

    top_k: int = 10
    support_fraction: float = 0.05
    batch_size: int = 16
    stability: bool = True
    faithfulness: bool = True
    suppression: bool = True
    limit: int | None = None
    seed: int = 0
    faithfulness_shapes: int | None = 16
    faithfulness_random: int = 1
    faithfulness_min_points: int = 10
    evidence: Evidence = "contribution"
    duplicate_cosine: float = DUPLICATE_COSINE
    duplicate_mu: float = DUPLICATE_MU
    duplicate_log_sigma: float = DUPLICATE_LOG_SIGMA
    duplicates_within_class: bool = False
    cap_mu: float = CAP_MU
    few_points: float = FEW_POINTS


def audit_model(
    model: Any,
    dataset: Any,
    *,
    ckpt: Mapping[str, Any] | None = None,
    top_k: int = 10,
    support_fraction: float = 0.05,
    batch_size: int = 16,
    device: Any = "cpu",
    stability: bool = True,
    faithfulness: bool = True,
    suppression: bool = True,
    limit: int | None = None,
    seed: int = 0,
    thresholds: AuditThresholds | None = None,
    faithfulness_shapes: int | None = 16,
    faithfulness_random: int = 1,
    faithfulness_min_points: int = 10,
    evidence: Evidence = "contribution",
    duplicate_cosine: float = DUPLICATE_COSINE,
    duplicate_mu: float = DUPLICATE_MU,
    duplicate_log_sigma: float = DUPLICATE_LOG_SIGMA,
    duplicates_within_class: bool = False,
    cap_mu: float = CAP_MU,
    few_points: float = FEW_POINTS,
) -> AuditResult:
    """Audit every prototype of `model` on `dataset`.

    Args:
        model: a prototype `XPointNet` (see `xpoint.explain.audit._model` for what is used).
        dataset: a sequence of sample dicts with `points` (N, 3), `labels` (N, 18) and optionally
            `part_id` (N,), `index`, `shape_id` — e.g. `xpoint.data.h5.ShapeDataset`.
        ckpt: the checkpoint dict; its "projection" (if any) gives source duplicates.
        top_k: K, shapes per prototype for purity.
        support_fraction: k = max(1, round(support_fraction * N)) support points.
        batch_size: shapes per forward pass (results do not depend on it).
        device: where to run the model ("cpu", "cuda", a torch.device, or "auto").
        stability, faithfulness, suppression: compute those (each costs extra model time).
        limit: audit only the first `limit` shapes.
        seed: seeds the perturbations and random orders (per shape, so batch-independent).
        thresholds: pass/fail gates recorded in the summary.
        faithfulness_shapes: deletion / insertion on the first this many shapes (None = all).
        faithfulness_random: random orders per (shape, affordance).
        faithfulness_min_points: skip affordances predicted on fewer points of a shape.
        evidence: "contribution" or "activation" (see `xpoint.explain.audit.faithfulness`).
        duplicate_cosine, duplicate_mu, duplicate_log_sigma: anchor-duplicate thresholds.
        duplicates_within_class: only pair prototypes of the same class.
        cap_mu: mu at and above which a prototype is a cap, else a ring.
        few_points: flag prototypes whose effective support is below few_points * k.

    Returns:
        `AuditResult` with `.table` (pandas DataFrame, a row per prototype) and `.summary`.
    """
    import pandas as pd

    from xpoint.runtime import model_device, provenance, resolve_device

    _model.check_prototype_model(model)
    if batch_size < 1:
        raise UsageError(f"batch_size must be >= 1, got {batch_size}")
    if limit is not None and limit < 1:
        raise UsageError(f"limit must be >= 1, got {limit}")
    support_size(1, support_fraction)  # validates the fraction
    opts = AuditOptions(
        top_k=top_k,
        support_fraction=support_fraction,
        batch_size=batch_size,
        stability=stability,
        faithfulness=faithfulness,
        suppression=suppression,
        limit=limit,
        seed=seed,
        faithfulness_shapes=faithfulness_shapes,
        faithfulness_random=faithfulness_random,
        faithfulness_min_points=faithfulness_min_points,
        evidence=evidence,
        duplicate_cosine=duplicate_cosine,
        duplicate_mu=duplicate_mu,
        duplicate_log_sigma=duplicate_log_sigma,
        duplicates_within_class=duplicates_within_class,
        cap_mu=cap_mu,
        few_points=few_points,
    )
    dev = resolve_device(device)
    was_training = bool(getattr(model, "training", False))
    home = model_device(model)  # the caller's model goes back there after
    model.to(dev)
    model.eval()
    try:
        table, summary = _audit(model, dataset, dev, ckpt, opts)
    finally:
        model.to(home)
        model.train(was_training)
    summary["thresholds"] = check_thresholds(summary, thresholds)
    summary["threshold_options"] = asdict(thresholds) if thresholds is not None else {}
    summary["passed"] = all(t["passed"] for t in summary["thresholds"])
    summary["provenance"] = provenance(
        step="audit",
        data=str(getattr(dataset, "path", type(dataset).__name__)),
        checkpoint_created=(ckpt or {}).get("created"),
        checkpoint_provenance=_jsonable((ckpt or {}).get("provenance")),
        device=str(dev),
    )
    return AuditResult(table=pd.DataFrame(table, columns=list(TABLE_COLUMNS)), summary=summary)


@dataclass
class _Context:
    """The model side of an audit: the model, its prototypes and head, the assigned classes."""

    model: Any
    dev: torch.device
    arrays: dict[str, np.ndarray]
    names: tuple[str, ...]
    multiclass: bool
    spec: dict[str, Any]
    classes: np.ndarray  # (P,) c(j)
    classes_t: torch.Tensor
    weight_t: torch.Tensor  # (C, P)

    @property
    def p(self) -> int:
        """P, the number of prototypes."""
        return int(self.classes.shape[0])


def _context(model: Any, dev: torch.device) -> _Context:
    arrays = _model.prototype_arrays(model)
    spec = class_specificity(arrays["weight"], arrays["prototype_class"])
    classes = spec["assigned_class"]
    return _Context(
        model=model,
        dev=dev,
        arrays=arrays,
        names=_model.class_names(model),
        multiclass=_model.is_multiclass(model),
        spec=spec,
        classes=classes,
        classes_t=torch.as_tensor(classes, device=dev),
        weight_t=torch.as_tensor(arrays["weight"], dtype=torch.float32, device=dev),
    )


class _StreamingPass:
    """What the pass over the data keeps between batches, and what it does with each batch.

    Memory grows with the data only by the (S, P) indicators, the (S, N, 18) probabilities and
    labels, and for the suppression test the (S, N, P) activations and (S, N, C) logits.
    """

    def __init__(self, ctx: _Context, opts: AuditOptions) -> None:
        self.ctx, self.opts = ctx, opts
        p = ctx.p
        self.tracker = TopKShapes(p, opts.top_k)
        self.wins = torch.zeros(p, dtype=torch.int64)
        self.own_wins = torch.zeros(p, dtype=torch.int64)
        self.region_points: torch.Tensor | None = None
        self.indicators: list[np.ndarray] = []
        self.eligibles: list[np.ndarray] = []
        self.stab = StabilityAccumulator(p)
        self.kinds = list(PERTURBATIONS) if opts.stability else []
        self.curves: dict[int, list[dict[str, dict[str, np.ndarray]]]] = {}
        self.cached_act: list[torch.Tensor] = []
        self.cached_logits: list[torch.Tensor] = []
        self.cached_labels: list[torch.Tensor] = []
        self.cached_probs: list[torch.Tensor] = []
        self.shape_ids: dict[int, str] = {}
        self.present = np.zeros(len(ctx.names), dtype=bool)  # classes with a point in the data
        self.num_points: int | None = None
        self.has_part = False
        self.seen = 0

    def add(self, batch: dict[str, Any]) -> None:
        """One batch of `_batches`: forward pass, supports, stability, caches, curves."""
        ctx = self.ctx
        points = batch["points"].to(ctx.dev)
        labels = batch["labels"].to(ctx.dev)
        parts = batch["part_id"].to(ctx.dev)
        self.num_points = int(points.shape[1])
        self.has_part = self.has_part or bool((parts >= 0).any())
        logits, act = _model.forward(ctx.model, points)
        if act.shape[-1] != ctx.p:
            raise UsageError(
                f"the model returned {act.shape[-1]} activations for {ctx.p} prototypes"
            )
        masks = class_masks(labels, ctx.multiclass)  # (B, N, C)
        self.present |= masks.any(dim=1).any(dim=0).cpu().numpy()
        indicator, elig = self._supports(act, masks, parts, batch["index"])
        for i, sid in zip(batch["index"], batch["shape_id"]):
            self.shape_ids[i] = sid
        elig_np = elig.cpu().numpy()
        for kind_id, kind in enumerate(self.kinds):
            jac, same = _stability_batch(
                ctx.model,
                points,
                act,
                masks,
                indicator,
                ctx.classes_t,
                self.opts.support_fraction,
                kind,
                kind_id,
                batch["index"],
                self.opts.seed,
            )
            self.stab.add(kind, jac, same, elig_np)
        probs = _model.probabilities(ctx.model, logits)
        self.cached_probs.append(probs.to(torch.float32).cpu())
        self.cached_labels.append(batch["labels"])
        if self.opts.suppression:
            self.cached_act.append(act.to(torch.float32).cpu())
            self.cached_logits.append(logits.to(torch.float32).cpu())
        if self.opts.faithfulness:
            self._faithfulness(points, logits, act, batch["index"])
        self.seen += int(points.shape[0])

    def _supports(
        self, act: torch.Tensor, masks: torch.Tensor, parts: torch.Tensor, index: list[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Supports of the batch: top-K payload, win counts; returns (indicator, eligible)."""
        ctx, p = self.ctx, self.ctx.p
        k = support_size(int(act.shape[1]), self.opts.support_fraction)
        sup = support_indices(act, k)  # (B, P, k)
        fractions = support_fractions(sup, masks)  # (B, P, C)
        own_fraction = _own(fractions, ctx.classes_t)
        region = _own(masks.sum(dim=-2).unsqueeze(1).expand(-1, p, -1), ctx.classes_t)  # (B, P)
        indicator = consistency_indicator(own_fraction)
        elig = eligible(region, k)
        self.indicators.append(indicator.cpu().numpy())
        self.eligibles.append(elig.cpu().numpy())
        energy = _own(activation_energy(act, masks).to(torch.float32), ctx.classes_t)
        sup_parts = torch.gather(parts.unsqueeze(1).expand(-1, p, -1), -1, sup)  # (B, P, k)
        self.tracker.update(
            act.amax(dim=1).cpu().numpy(),
            np.asarray(index),
            {
                "fractions": fractions.cpu().numpy(),
                "parts": sup_parts.to(torch.int32).cpu().numpy(),
                "energy": energy.cpu().numpy(),
                "effective": effective_support(act).to(torch.float32).cpu().numpy(),
            },
        )
        self.wins += win_counts(act)
        own, points = own_class_wins(act, masks, ctx.classes_t)
        self.own_wins += own
        self.region_points = points if self.region_points is None else self.region_points + points
        return indicator, elig

    def _faithfulness(
        self, points: torch.Tensor, logits: torch.Tensor, act: torch.Tensor, index: list[int]
    ) -> None:
        """Deletion / insertion curves of the batch's shapes among the first ones."""
        ctx, opts = self.ctx, self.opts
        predicted = _model.predicted_masks(ctx.model, logits).cpu().numpy()
        for pos in range(points.shape[0]):
            if opts.faithfulness_shapes is not None and self.seen + pos >= opts.faithfulness_shapes:
                break
            for a in range(predicted.shape[-1]):
                covered = predicted[pos, :, a]
                if covered.sum() < opts.faithfulness_min_points:
                    continue
                ev = evidence_scores(act[pos], ctx.weight_t, ctx.classes, a, opts.evidence)
                rng = np.random.default_rng([opts.seed, index[pos], 1000 + a])
                self.curves.setdefault(a, []).append(
                    deletion_insertion(
                        ctx.model,
                        points[pos],
                        covered,
                        ev.cpu().numpy(),
                        a,
                        rng,
                        num_random=opts.faithfulness_random,
                    )
                )


def _audit(
    model: Any,
    dataset: Any,
    dev: torch.device,
    ckpt: Mapping[str, Any] | None,
    opts: AuditOptions,
) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """The streaming pass over the data, then the per-prototype table and the summary."""
    from xpoint.metrics import affordancenet_metrics
    from xpoint.progress import progress

    ctx = _context(model, dev)
    total = len(dataset) if opts.limit is None else min(len(dataset), int(opts.limit))
    if total == 0:
        raise DataError("the audit data holds no shapes")
    if ranks.sharded():  # under torchrun: this rank's batches, the passes merged exactly
        run = _sharded_pass(ctx, opts, dataset, total)
    else:
        run = _StreamingPass(ctx, opts)
        for batch in progress(
            _batches(dataset, opts.batch_size, opts.limit),
            desc="audit",
            total=math.ceil(total / opts.batch_size),
            unit="batch",
        ):
            run.add(batch)
    labels_all = torch.cat(run.cached_labels)
    base_metrics = affordancenet_metrics(torch.cat(run.cached_probs).numpy(), labels_all.numpy())
    supp = None
    if opts.suppression:
        supp = suppression_drops(
            torch.cat(run.cached_act),
            torch.cat(run.cached_logits),
            torch.as_tensor(ctx.arrays["weight"], dtype=torch.float32),
            labels_all,
            ctx.classes,
            lambda lg: _model.probabilities(model, lg.to(dev)),
            workers=torch.get_num_threads(),
        )
    columns = _prototype_columns(ctx, opts, run, ckpt, supp)
    summary = _summary(ctx, opts, run, columns, base_metrics, supp)
    return columns.table, summary


def _sharded_pass(ctx: _Context, opts: AuditOptions, dataset: Any, total: int) -> _StreamingPass:
    """The streaming pass under torchrun: batch b on rank b % W (`xpoint.distributed.shard`),
    each rank's batches measured, every rank's merged in batch order (`ranks.stream`)."""
    from xpoint.distributed import context, shard
    from xpoint.progress import progress

    starts = shard(math.ceil(total / opts.batch_size))  # this rank's batches
    starts = [b * opts.batch_size for b in starts]
    batches: Iterable[tuple[int, dict[str, Any]]]
    batches = zip(starts, _batches(dataset, opts.batch_size, opts.limit, starts))
    if context().is_main:
        batches = progress(batches, desc="audit", total=len(starts), unit="batch")
    return ranks.stream(lambda: _StreamingPass(ctx, opts), batches)


@dataclass
class _Columns:
    """The per-prototype table and what the summary needs from its making."""

    table: dict[str, list[Any]]
    purity: dict[str, np.ndarray]
    consistency: np.ndarray
    consistent: np.ndarray
    effective_mean: np.ndarray
    wins: np.ndarray
    dead: np.ndarray
    kind: np.ndarray
    support_size: int
    source_pairs: list[tuple[int, int]]
    anchor_pairs: list[tuple[int, int]]
    clusters: list[list[int]]


def _prototype_columns(
    ctx: _Context,
    opts: AuditOptions,
    run: _StreamingPass,
    ckpt: Mapping[str, Any] | None,
    supp: dict[str, Any] | None,
) -> _Columns:
    """A column per metric (TABLE_COLUMNS), a row per prototype."""
    p, classes, names, arrays, tracker = ctx.p, ctx.classes, ctx.names, ctx.arrays, run.tracker
    k_final = support_size(run.num_points or 1, opts.support_fraction)
    valid = tracker.valid
    pur = purity_table(
        tracker.payload["fractions"],
        classes,
        valid,
        tracker.payload["parts"] if run.has_part else None,
    )
    pur["purity"][~run.present[classes]] = np.nan  # undefined: the data never shows the class
    energy_mean = _masked_mean(tracker.payload["energy"], valid)
    effective_mean = _masked_mean(tracker.payload["effective"], valid)
    eligibles = np.concatenate(run.eligibles)
    consistency, consistent = consistency_scores(np.concatenate(run.indicators), eligibles)
    source_pairs, anchor_pairs, duplicate_of, clusters = _duplicates(ctx, opts, ckpt)
    wins = run.wins.numpy()
    points = run.region_points.numpy() if run.region_points is not None else np.zeros(1)
    share, dead = dead_prototypes(run.own_wins.numpy(), points, classes)
    kind_col = np.where(arrays["mu"] >= opts.cap_mu, "cap", "ring")
    spec = ctx.spec
    table: dict[str, list[Any]] = {
        "prototype": list(range(p)),
        "affordance": [names[c] for c in classes],
        "class": classes.tolist(),
        "shared": (arrays["prototype_class"] < 0).tolist(),
        "purity": pur["purity"].tolist(),
        "best_affordance": [names[c] if c >= 0 else None for c in pur["best_class"]],
        "best_purity": pur["best_purity"].tolist(),
        "label_aligned": (pur["best_class"] == classes).tolist(),
        "part_purity": pur["part_purity"].tolist(),
        "energy": energy_mean.tolist(),
        "effective_support": effective_mean.tolist(),
        "few_points": (effective_mean < opts.few_points * k_final).tolist(),
        "specificity": spec["specificity"].tolist(),
        "weight_argmax_ok": spec["weight_argmax_ok"].tolist(),
        "consistency": consistency.tolist(),
        "consistent": consistent.tolist(),
        "consistency_shapes": eligibles.sum(axis=0).astype(int).tolist(),
        "mu": arrays["mu"].tolist(),
        "sigma": arrays["sigma"].tolist(),
        "kind": kind_col.tolist(),
        "dead": dead.tolist(),
        "wins": wins.astype(int).tolist(),
        "own_wins": run.own_wins.numpy().astype(int).tolist(),
        "win_share": share.tolist(),
        "duplicate_of": duplicate_of.astype(int).tolist(),
        "top_activation": [
            float(tracker.scores[j, 0]) if valid[j, 0] else math.nan for j in range(p)
        ],
        "top_shape": [
            run.shape_ids.get(int(tracker.indices[j, 0])) if valid[j, 0] else None for j in range(p)
        ],
        "top_shapes": valid.sum(axis=1).astype(int).tolist(),
    }
    table.update(_perturbation_columns(p, run, supp))
    return _Columns(
        table=table,
        purity=pur,
        consistency=consistency,
        consistent=consistent,
        effective_mean=effective_mean,
        wins=wins,
        dead=dead,
        kind=kind_col,
        support_size=k_final,
        source_pairs=source_pairs,
        anchor_pairs=anchor_pairs,
        clusters=clusters,
    )


def _duplicates(
    ctx: _Context, opts: AuditOptions, ckpt: Mapping[str, Any] | None
) -> tuple[list[tuple[int, int]], list[tuple[int, int]], np.ndarray, list[list[int]]]:
    """Source and anchor duplicate pairs, duplicate_of (P,) and the clusters."""
    arrays = ctx.arrays
    source_pairs = source_duplicate_pairs((ckpt or {}).get("projection"))
    anchor_pairs = anchor_duplicate_pairs(
        arrays["anchors"],
        arrays["mu"],
        arrays["sigma"],
        cosine=opts.duplicate_cosine,
        mu_tol=opts.duplicate_mu,
        log_sigma_tol=opts.duplicate_log_sigma,
        prototype_class=arrays["prototype_class"],
        within_class=opts.duplicates_within_class,
    )
    pairs = sorted(set(source_pairs) | set(anchor_pairs))
    duplicate_of, clusters = duplicate_clusters(ctx.p, pairs)
    return source_pairs, anchor_pairs, duplicate_of, clusters


def _perturbation_columns(
    p: int, run: _StreamingPass, supp: dict[str, Any] | None
) -> dict[str, list[Any]]:
    """The stability and suppression columns (NaN where not computed)."""
    nan = np.full(p, np.nan)
    table: dict[str, list[Any]] = {}
    stab_result = run.stab.result()
    for kind in PERTURBATIONS:
        res = stab_result.get(kind)
        table[f"stability_{kind}"] = (res["jaccard"] if res else nan).tolist()
        table[f"indicator_stability_{kind}"] = (res["indicator"] if res else nan).tolist()
    for key in ("drop_mIoU", "drop_mAP", "drop_class_aIoU", "drop_class_AP"):
        table[f"suppression_{key}"] = (supp[key] if supp else nan).tolist()
    return table


_MEAN_COLUMNS: tuple[str, ...] = (
    "purity",
    "best_purity",
    "part_purity",
    "energy",
    "effective_support",
    "specificity",
    "consistency",
    "stability_jitter",
    "stability_resample",
    "stability_rotation",
    "indicator_stability_jitter",
    "indicator_stability_resample",
    "indicator_stability_rotation",
    "mu",
    "sigma",
    "suppression_drop_mIoU",
    "suppression_drop_mAP",
)
"""Columns whose mean over prototypes the summary reports."""


def _counts(ctx: _Context, opts: AuditOptions, cols: _Columns) -> dict[str, int]:
    pur, classes = cols.purity, ctx.classes
    return {
        "prototypes": ctx.p,
        "dead": int(cols.dead.sum()),
        "consistent": int(cols.consistent.sum()),
        "consistency_defined": int(np.isfinite(cols.consistency).sum()),
        "part_related": int(np.nansum(pur["purity"] > PART_RELATED)),
        "label_aligned": int(np.sum(pur["best_class"] == classes)),
        "weight_argmax_ok": int(sum(1 for v in ctx.spec["weight_argmax_ok"] if v is True)),
        "few_points": int(np.sum(cols.effective_mean < opts.few_points * cols.support_size)),
        "caps": int((cols.kind == "cap").sum()),
        "rings": int((cols.kind == "ring").sum()),
        "source_duplicate_pairs": len(cols.source_pairs),
        "anchor_duplicate_pairs": len(cols.anchor_pairs),
        "duplicate_clusters": len(cols.clusters),
        "redundant": int(sum(len(c) - 1 for c in cols.clusters)),
    }


_OPTION_KEYS: tuple[str, ...] = (
    "batch_size",
    "seed",
    "limit",
    "stability",
    "faithfulness",
    "suppression",
    "faithfulness_shapes",
    "faithfulness_random",
    "faithfulness_min_points",
    "evidence",
    "duplicate_cosine",
    "duplicate_mu",
    "duplicate_log_sigma",
    "duplicates_within_class",
    "cap_mu",
)
"""AuditOptions fields in the order of the summary's "options" (after the support keys)."""


def _options_record(opts: AuditOptions, support: int) -> dict[str, Any]:
    """The summary's "options": every option, the support size and the fixed thresholds."""
    return {
        "top_k": opts.top_k,
        "support_fraction": opts.support_fraction,
        "support_size": support,
        "few_points": opts.few_points,
        **{key: getattr(opts, key) for key in _OPTION_KEYS},
        "consistent_threshold": CONSISTENT_THRESHOLD,
        "gt_threshold": 0.5,
    }


def _summary(
    ctx: _Context,
    opts: AuditOptions,
    run: _StreamingPass,
    cols: _Columns,
    base_metrics: dict[str, Any],
    supp: dict[str, Any] | None,
) -> dict[str, Any]:
    """The JSON-ready summary (schema documented in `AuditResult`)."""
    names, classes, pur = ctx.names, ctx.classes, cols.purity
    means = {col: _nanmean(cols.table[col]) for col in _MEAN_COLUMNS}
    counts = _counts(ctx, opts, cols)
    per_affordance = {}
    for c in sorted(set(classes.tolist())):
        rows = classes == c
        per_affordance[names[c]] = {
            "prototypes": int(rows.sum()),
            "purity": _nanmean(pur["purity"][rows]),
            "consistency": _nanmean(cols.consistency[rows]),
            "dead": int(cols.dead[rows].sum()),
        }
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "options": _options_record(opts, cols.support_size),
        "data": {
            "shapes": run.seen,
            "points_per_shape": run.num_points,
            "has_part_id": run.has_part,
            "classes_present": [names[c] for c in np.nonzero(run.present)[0]],
        },
        "model": {
            "task": "multiclass" if ctx.multiclass else "multilabel",
            "num_classes": len(names),
            "num_prototypes": ctx.p,
        },
        "metrics": {
            "mIoU": base_metrics["mIoU"],
            "mAP": base_metrics["mAP"],
            "mAUC": base_metrics.get("mAUC"),
        },
        "means": means,
        "counts": counts,
        "consistency_score": (
            counts["consistent"] / counts["consistency_defined"]
            if counts["consistency_defined"]
            else math.nan
        ),
        "per_affordance": per_affordance,
        "duplicates": {
            "source_pairs": [list(x) for x in cols.source_pairs],
            "anchor_pairs": [list(x) for x in cols.anchor_pairs],
            "clusters": cols.clusters,
        },
        "faithfulness": _faithfulness_summary(run.curves, names) if opts.faithfulness else None,
        "suppression": (
            {
                "base": supp["base"],
                "mean_drop_mIoU": means["suppression_drop_mIoU"],
                "mean_drop_mAP": means["suppression_drop_mAP"],
            }
            if supp
            else None
        ),
    }


def _nanmean(values: Any) -> float:
    values = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(values)) if np.isfinite(values).any() else math.nan


def _masked_mean(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(P, K) values -> (P,) mean over the valid, finite entries (NaN when none)."""
    v = np.where(valid, np.asarray(values, dtype=np.float64), np.nan)
    ok = np.isfinite(v)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(
            ok.any(axis=1), np.nansum(v, axis=1) / np.maximum(ok.sum(axis=1), 1), np.nan
        )


def _faithfulness_summary(
    curves: dict[int, list[dict[str, dict[str, np.ndarray]]]], names: tuple[str, ...]
) -> dict[str, Any]:
    everything = [c for a in sorted(curves) for c in curves[a]]
    return {
        "overall": summarise_curves(everything),
        "per_affordance": {names[a]: summarise_curves(curves[a]) for a in sorted(curves)},
        "deletion_fractions": list(DELETION_FRACTIONS),
        "insertion_fractions": list(INSERTION_FRACTIONS),
    }
