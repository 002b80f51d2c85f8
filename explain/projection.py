"""Prototype projection ("push"): tie every prototype to real training points, with bounded memory.

    result = project_prototypes(model, ShapeDataset("train.h5"), top_k=5)
    ckpt = apply_projection(load_checkpoint("model.pt"), result)
    write_checkpoint_dict("projected.pt", ckpt)

What happens, in streaming passes over the projection set (batched, `model.eval()`, no gradients;
each pass keeps O(P K) numbers plus O(P K N) for the kept heatmaps). Only the first pass reads
the set and runs the backbone: the backbone does not change, so the later passes run the
prototype layer and head on the features the first one kept (`xpoint.models.kept_features`,
the same numbers), as long as the set's features and labels fit `max_kept_bytes` (1 GiB);
a larger set is read and run through the model in every pass. The first pass also keeps the
shape test's per-shape descriptors (`shape_familiarity.watch_descriptors`, S x (D + G) numbers
whatever the set's size), so its calibration runs the model only on turned copies, and those
run during the first pass too, in the time it waits for its reader (the set is read ahead on a
thread, `xpoint.data.prefetch`; `shape_familiarity.TurnedCopies`, the same numbers). What
needs only the backbone and add-on, which the projection does not change, runs on a thread
beside the refit and the records (`_Beside`): the copies pass 1 left and the familiarity
calibration's bank and feature statistics (`familiarity.CalibrationFeatures`):

1. **Candidates.** For prototype j of class c the candidate points are those whose ground truth
   carries c: multi-class, the point's multi-class target (`multiclass_targets`, No Label included)
   equals c; multi-label with class-specific prototypes, the soft score of affordance c is >= 0.5;
   shared prototypes (class -1), every point.
2. **Pass 1 (before).** Per prototype, the candidate point with the highest *cosine* to the anchor
   (its feature is kept: D numbers per prototype) and the best activation before projection.
3. **Push.** The anchor is moved onto that point's normalised feature. Why the highest cosine and
   not the highest density: a HyperPG prototype is a density over s = cos(z, alpha). When mu < 1 its
   most activating points lie on a *ring* at cos = mu around alpha (reference notes, prototypes
   section 1.6), and snapping alpha onto one of them would rotate the ring away from where the
   class's points are. The max-cosine candidate is the training point nearest to the anchor's
   direction, so the push is the smallest rotation of the anchor that makes it a real training
   case.
4. **Pass 2 (refit).** (mu, sigma) are refitted to the new anchor (`refit`):
   `"cap"` (default): mu = 1 and sigma by least squares against the old activations (below). With
   mu = 1 the density falls monotonically with the angle to the anchor, so the source point is the
   prototype's most activating point and "this looks like that training case" holds literally;
   a ring kept around a pushed anchor would fire most on points *less* like its source than on the
   source itself. `"match"`: mu and sigma both by least squares: the (mu, sigma) whose density at
   every point's *new* cosine best reproduces the prototype's activation *before* the push, over
   all points of the projection set (`fit_activation_match`; the head is linear in the activations,
   so this keeps what the head sees as close to the trained function as a 1-D Gaussian allows);
   it streams as a histogram of the new cosine (`MATCH_BINS` bins) with per bin the count and the
   sum of old activations, O(P * MATCH_BINS) numbers. When the push is a large rotation (trained
   anchors far from every training point) the best match is often a nearly flat or an inverted
   density, which no longer says anything about its source. `"owned"`: truncated-normal maximum
   likelihood on [-1, 1] of the cosines of the candidates on which j is the most activated
   prototype of their class before the push; the truncated normal is an exponential family, so
   count, sum and sum of squares of s make the fit exact in O(P) memory
   (`fit_truncated_normal`). `"class"`: the same on all its class's candidates. `"keep"`:
   (mu, sigma) unchanged. sigma stays in [sigma_min, `SIGMA_MAX` = 1], mu in [-1, 1]; a prototype
   without candidates is left as it is.
5. **Pass 3 (after).** With the projected prototypes: per prototype the top-k candidate points from
   *distinct* shapes by activation (a running (P, K) top-k merged per batch; ties go to the earlier
   shape, so the result does not depend on the batch size), their shapes' whole heatmaps, the
   activation at the source point, and a histogram of every point's best normalised similarity
   (the familiarity reference `xpoint explain` uses).
6. Optionally `finetune_head_epochs` of the head alone (features and prototypes frozen) on the
   task loss (CE + Dice of `xpoint.losses.total_loss`), as ProtoPNet's last-layer phase.

With `push=False` nothing is moved (mu and sigma kept); the top-k cases are still retrieved (the
PIP-Net / CaBRNet-style option for ring prototypes): passes 1, 2 and 3 collapse into one.

**Patches.** The patch of a prototype in a shape (source or top-k example) is the points whose
activation is at least `patch_fraction` (default 0.5) of the activation at the case point, kept to
the `patch_size` points nearest the case point (default 5 % of N, PIP-Net's reason: a fixed-size
patch), so it is a local neighbourhood in which the prototype is at least half as active as at its
peak. The case point itself is always in its patch.

Everything recorded goes into the checkpoint's `"projection"` dict as primitives and tensors, so a
projected model explains itself without the dataset (`ProjectionResult.record`, documented in
`project_prototypes`).
"""

from __future__ import annotations

import copy
import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from xpoint.errors import UsageError, check_at_least, check_in_range
from xpoint.explain.familiarity import (
    CalibrationFeatures,
    add_to_histogram,
    calibrate_on_dataset,
    calibration_shapes,
    empty_histogram,
    histogram_record,
    start_calibration,
)
from xpoint.explain.shape_familiarity import MAX_SHAPE_BANK, TurnedCopies, watch_descriptors
from xpoint.metrics import HEADLINE, pick
from xpoint.models.kept_features import DEFAULT_MAX_BYTES, KeptFeatures
from xpoint.models.push import (
    _batches,
    _loader,
    _num_points,
    _pass_before,
    _push,
    _refit_unless_keep,
    _Sources,
    _start_state,
    _stats_device,
    candidate_mask,
    duplicate_sources,
)
from xpoint.models.refit import REFITS, Refit
from xpoint.models.topk import RunningTopK

log = logging.getLogger("xpoint")

PROJECTION_VERSION = 1


# -- candidates, batches ------------------------------------------------------------------------


@dataclass
class ProjectionResult:
    """What `project_prototypes` found and did.

    Attributes:
        record: the checkpoint's `"projection"` dict (see `project_prototypes`).
        state_dict: the projected (and possibly head-fine-tuned) weights, on the CPU.
        top_shape: (P, K) int64 dataset index of each prototype's top-k shapes (-1: empty slot).
        top_point: (P, K) int64 point index of each top-k case in its shape.
        top_activation: (P, K) float64 activation of each case (after projection).
        state_bytes: the most bytes the streaming accumulators held at once: O(P K N), whatever
            the number of shapes.
    """

    record: dict[str, Any]
    state_dict: dict[str, Tensor]
    top_shape: Tensor
    top_point: Tensor
    top_activation: Tensor
    state_bytes: int = 0
    passes: list[str] = field(default_factory=list)

    @property
    def duplicates(self) -> list[list[int]]:
        """Groups of prototypes projected onto the same source point."""
        return [list(group) for group in self.record["duplicates"]]

    @property
    def metrics(self) -> dict[str, Any]:
        """Validation metrics "before", "after" and "finetuned" (empty without a val set)."""
        return dict(self.record.get("metrics", {}))


def _patch(
    coords: np.ndarray, heat: np.ndarray, centre: int, fraction: float, size: int
) -> np.ndarray:
    """The patch around `centre`: points with heat >= fraction * heat[centre], the `size` nearest.

    Args:
        coords: (N, 3); heat: (N,); centre: the case point.

    Returns:
        int32 indices, nearest first (the centre is always first).
    """
    order = np.argsort(((coords - coords[centre]) ** 2).sum(-1), kind="stable")
    order = np.concatenate([[centre], order[order != centre]])
    strong = heat[order] >= fraction * heat[centre]
    strong[0] = True
    return order[strong][:size].astype(np.int32)


def _metrics(
    model: Any, dataset: Any, batch_size: int, device: Any, progress: bool
) -> dict[str, Any]:
    from xpoint.distributed import evaluate_distributed

    was_training = model.training
    metrics = evaluate_distributed(  # `evaluate_model`, or each rank a shard under torchrun
        model, dataset, batch_size=batch_size, device=device, progress=progress
    )
    model.train(was_training)
    return _plain(metrics)


def _plain(obj: Any) -> Any:
    """A JSON-like copy (numpy scalars to Python), so weights_only loading accepts it."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Tensor):
        return obj.tolist()
    return obj


def headline(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The four headline numbers of a metrics dict (mIoU, mAP, mAUC, MSE_mean) that it has."""
    return {key: float(v) for key, v in pick(metrics, HEADLINE).items() if v is not None}


def _finetune_head(
    model: Any,
    dataset: Any,
    epochs: int,
    batch_size: int,
    device: Any,
    lr: float,
    seed: int,
    progress: bool,
) -> list[float]:
    """Train `model.head` alone on CE + Dice for `epochs` (under torchrun, then rank 0's head on
    every rank); returns the mean loss per epoch."""
    from xpoint.config import LossConfig
    from xpoint.losses import total_loss
    from xpoint.models.xpointnet import ModelOutput
    from xpoint.progress import progress as progress_bar

    dtype = next(model.parameters()).dtype
    weights = LossConfig(ce=1.0, dice=1.0, cluster=0.0, separation=0.0)
    params = list(model.head.parameters())
    optimiser = torch.optim.Adam(params, lr=lr)
    losses = []
    model.eval()  # batch-norm statistics of the frozen backbone stay as they are
    for epoch in range(epochs):
        loader = _loader(dataset, batch_size, shuffle=True, seed=seed + epoch)
        iterable = (
            progress_bar(loader, desc=f"head epoch {epoch + 1}", total=len(loader), unit="batch")
            if progress
            else loader
        )
        total, count = 0.0, 0
        for batch in iterable:
            xyz = batch["points"].to(device=device, dtype=dtype)
            labels = batch["labels"].to(device=device, dtype=dtype)
            with torch.no_grad():
                frozen = model(xyz)
            features, activations = frozen.features, frozen.activations
            cosine, log_density = frozen.cosine, frozen.log_density
            model.head.train()
            logits = model.head(activations)
            out = ModelOutput(logits, features, activations, cosine, log_density)
            loss = total_loss(out, labels, model, weights)["loss"]
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * xyz.shape[0]
            count += xyz.shape[0]
        losses.append(total / max(count, 1))
        log.info("head fine-tuning epoch %d/%d: loss %.4f", epoch + 1, epochs, losses[-1])
    model.eval()
    from xpoint.distributed import broadcast_module

    broadcast_module(model)  # under torchrun every rank trained the same head: rank 0's
    return losses


def _class_name(model: Any, c: int) -> str:
    return "shared" if c < 0 else str(model.class_names[c])


@dataclass
class _After:
    """Pass 3's findings: the top-k cases, the source heatmaps and activations, familiarity."""

    top: RunningTopK
    source_heat: Tensor
    source_activation: Tensor
    familiarity: Tensor

    def nbytes(self) -> int:
        extra = [self.source_heat, self.source_activation, self.familiarity]
        return self.top.nbytes() + sum(t.numel() * t.element_size() for t in extra)


def _pass_after(
    model: Any,
    dataset: Any,
    k: int,
    sources: _Sources,
    batch_size: int,
    device: Any,
    progress: bool,
) -> _After:
    """Pass 3: with the projected prototypes, the top-k cases with their heatmaps, the heatmap and
    activation at each source, and the familiarity histogram."""
    protos = model.prototypes
    p, n = protos.num_prototypes, _num_points(dataset)
    here = _stats_device(device)
    after = _After(
        RunningTopK(p, k, map_points=n, device=here),
        torch.zeros((p, n), dtype=torch.float32, device=here),
        torch.full((p,), math.nan, dtype=torch.float64, device=here),
        empty_histogram(here),
    )
    source_shape = sources.shape.to(here)
    seen = torch.zeros(p, dtype=torch.bool)  # the sources whose shape this process streamed
    for index, labels, out in _batches(
        model, dataset, batch_size, device, "projection: after", progress, outputs="prototypes"
    ):
        mask = candidate_mask(labels, protos.prototype_class, model.task)
        after.top.update(out.log_density.masked_fill(~mask, -math.inf), index, maps=out.activations)
        add_to_histogram(after.familiarity, protos, out.log_density)
        hit = source_shape.view(1, p) == index.view(-1, 1)  # (B, P)
        for b, j in torch.nonzero(hit).tolist():
            after.source_heat[j] = out.activations[b, :, j].float()
            after.source_activation[j] = float(out.activations[b, sources.point[j], j])
            seen[j] = True
    _merge_after(after, seen)
    return after


def _merge_after(after: _After, seen: Tensor) -> None:
    """Under torchrun: pass 3's findings over every rank's shard, on every rank (exact: the
    top-k merged as one pass keeps it, the histogram counts summed, each source's heatmap and
    activation from the rank that streamed its shape). A no-op in one process."""
    from xpoint.distributed import pick_owned_rows, sum_over_ranks_

    after.top.all_gather_merge()
    sum_over_ranks_(after.familiarity)
    pick_owned_rows(after.source_heat, seen)
    pick_owned_rows(after.source_activation, seen)


def _pass_familiarity(
    model: Any, dataset: Any, batch_size: int, device: Any, progress: bool
) -> Tensor:
    """The familiarity histogram alone (for `push=False`, where nothing else changes)."""
    hist = empty_histogram(_stats_device(device))
    for _, _, out in _batches(
        model, dataset, batch_size, device, "projection: familiarity", progress
    ):
        add_to_histogram(hist, model.prototypes, out.log_density)
    from xpoint.distributed import sum_over_ranks_

    sum_over_ranks_(hist)  # under torchrun: the counts of every rank's shard
    return hist


class _ShapeCache:
    """Reads back the few shapes the record names (coordinates, id, category)."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset
        self._shapes: dict[int, dict[str, Any]] = {}

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i not in self._shapes:
            sample = self.dataset[i]
            self._shapes[i] = {
                "coords": np.asarray(sample["points"], dtype=np.float32),
                "shape_id": str(sample["shape_id"]),
                "category": str(sample["category"]),
            }
        return self._shapes[i]


def _case(
    shapes: _ShapeCache, si: int, pi: int, heat: np.ndarray, fraction: float, size: int
) -> dict[str, Any]:
    """One training case: its shape (float16 coordinates), heatmap and patch."""
    shape = shapes[si]
    return {
        "shape_index": si,
        "shape_id": shape["shape_id"],
        "category": shape["category"],
        "point_index": pi,
        "coords": torch.from_numpy(shape["coords"]).to(torch.float16),
        "heatmap": torch.from_numpy(heat).to(torch.float16),
        "patch": torch.from_numpy(_patch(shape["coords"], heat, pi, fraction, size)),
    }


def _prototype_records(
    model: Any,
    dataset: Any,
    before: RunningTopK,
    sources: _Sources,
    after: _After | None,
    start: tuple[Tensor, Tensor],
    fits: dict[int, dict[str, Any]],
    pushed: bool,
    patch_fraction: float,
    patch_size: int,
) -> list[dict[str, Any]]:
    """One record per prototype (see `project_prototypes`)."""
    protos = model.prototypes
    top = after.top if after is not None else before
    source_heat = (after.source_heat if after is not None else before.kept_maps()[:, 0]).cpu()
    source_act = (after.source_activation if after is not None else sources.activation_before).cpu()
    value, shape, point = top.value.cpu(), top.shape.cpu(), top.point.cpu()
    maps = top.kept_maps().cpu()
    mu, sigma = protos.mu.detach().cpu().double(), protos.sigma.detach().cpu().double()
    shapes = _ShapeCache(dataset)
    records = []
    for j in range(protos.num_prototypes):
        c = int(protos.prototype_class[j])
        rec: dict[str, Any] = {
            "prototype": j,
            "class_index": c,
            "class_name": _class_name(model, c),
            "projected": bool(pushed and sources.has_candidates[j]),
            "mu_before": float(start[0][j]),
            "sigma_before": float(start[1][j]),
            "mu_after": float(mu[j]),
            "sigma_after": float(sigma[j]),
            "best_activation_before": _exp(before.value[j, 0]),
            "best_activation_after": _exp(value[j, 0]),
            "activation_before": _finite(sources.activation_before[j]),
            "activation_after": _finite(source_act[j]),
            "fit": fits.get(j),
            "source": None,
            "examples": [],
        }
        if bool(sources.has_candidates[j]):
            pi = int(sources.point[j])
            rec["source"] = _case(
                shapes,
                int(sources.shape[j]),
                pi,
                source_heat[j].numpy(),
                patch_fraction,
                patch_size,
            )
            rec["source"]["cosine_before"] = _finite(sources.cosine_before[j])
        for r in range(top.k):
            if int(shape[j, r]) < 0:
                break
            case = _case(
                shapes,
                int(shape[j, r]),
                int(point[j, r]),
                maps[j, r].numpy(),
                patch_fraction,
                patch_size,
            )
            case["activation"] = _exp(value[j, r])
            rec["examples"].append(case)
        records.append(rec)
    return records


def _validate(
    model: Any, dataset: Any, top_k: int, batch_size: int, refit: str, patch_fraction: float
) -> None:
    if getattr(model, "prototypes", None) is None:
        raise UsageError("this model has no prototypes (a baseline): there is nothing to project")
    check_at_least("top_k", top_k, 1)
    check_at_least("batch_size", batch_size, 1)
    if refit not in REFITS:
        raise UsageError(
            f"refit must be one of {', '.join(REFITS)}, got {refit!r}", parameter="refit"
        )
    check_in_range("patch_fraction", patch_fraction, 0.0, 1.0, low_open=True)
    if len(dataset) == 0:
        raise UsageError("the projection set is empty")


def project_prototypes(
    model: Any,
    dataset: Any,
    *,
    top_k: int = 5,
    batch_size: int = 16,
    device: Any = "cpu",
    push: bool = True,
    refit: Refit = "cap",
    patch_fraction: float = 0.5,
    patch_size: int | None = None,
    finetune_head_epochs: int = 0,
    finetune_lr: float = 1e-3,
    val_dataset: Any = None,
    seed: int = 0,
    progress: bool = True,
    max_kept_bytes: int = DEFAULT_MAX_BYTES,
) -> ProjectionResult:
    """Project every prototype onto training points (see the module docstring for the method).

    The model is changed in place (anchors, mu, sigma and, with fine-tuning, the head) and left in
    eval mode.

    Args:
        model: an `XPointNet` with prototypes.
        dataset: the projection set: a map-style dataset of sample dicts (`points` (N, 3),
            `labels` (N, 18), `shape_id`, `category`), e.g. `ShapeDataset` of the training split,
            read in order.
        top_k: K, training cases kept per prototype (from distinct shapes).
        batch_size: shapes per forward pass (the result does not depend on it).
        device: where the model runs.
        push: move anchors and refit (mu, sigma); False only retrieves the cases.
        refit: how (mu, sigma) are refitted: "cap", "match", "owned", "class" or "keep"
            (module docstring).
        patch_fraction, patch_size: the patch rule (module docstring); patch_size defaults to
            ceil(5 % of N).
        finetune_head_epochs: epochs of head-only training after the push (0: none).
        finetune_lr: Adam learning rate of that training.
        val_dataset: when given, validation metrics before, after the push and after fine-tuning
            are computed and recorded (the cost of projection).
        seed: seeds the fine-tuning's shuffling.
        progress: show progress bars (on a terminal).
        max_kept_bytes: the projection set's features and labels are kept while they fit, so
            the passes after the first replay the prototype layer on them instead of reading
            the set and running the backbone again (`xpoint.models.kept_features`; the same
            results); 0 runs the model in every pass.

    Returns:
        A `ProjectionResult`. Its `record` (the checkpoint's `"projection"`) holds:
        `format_version`, `created`, `settings` (the arguments), `projection_set` (`shapes`,
        `points`, `path`), `prototypes` — one dict per prototype: `prototype`, `class_index`,
        `class_name`, `projected`, `source` (`shape_index`, `shape_id`, `category`,
        `point_index`, `cosine_before`, `coords` float16 (N, 3), `heatmap` float16 (N,) after
        projection, `patch` int32), `activation_before` / `activation_after` (at the source
        point), `best_activation_before` / `best_activation_after` (over all candidates),
        `mu_before`, `sigma_before`, `mu_after`, `sigma_after`, `fit` (cap/match: `points`,
        `rmse_activation`, `rmse_activation_keep`; owned/class: `points`, `mean`, `std` of the
        cosines fitted), `examples` — the top-k after projection, each `shape_index`, `shape_id`,
        `category`, `point_index`, `activation`, `coords` float16 (N, 3), `heatmap` float16 (N,),
        `patch` int32; then `duplicates` (groups of prototypes sharing a source point),
        `unprojected` (prototypes without candidates), `familiarity_calibration` (the familiarity
        tests' bank and thresholds, `calibrate_on_dataset`), `familiarity` (`quantiles` of the best
        normalised similarity per point over the set, `threshold`, `quantile`), `metrics`
        (`before`, `after`, `finetuned` when computed) and `head_losses`.
    """
    from xpoint.runtime import resolve_device

    _validate(model, dataset, top_k, batch_size, refit, patch_fraction)
    protos = model.prototypes
    device = resolve_device(device)
    model.to(device)
    model.eval()
    patch_size = int(patch_size or math.ceil(0.05 * _num_points(dataset)))
    start, old_anchors = _start_state(protos)
    val = _Validation(model, val_dataset, batch_size, device, progress)
    val.measure("before", "validation before projection: %s")

    passes: list[str] = []
    data = _projection_set(dataset, max_kept_bytes, batch_size)  # one pass: module docs
    near, before = _pass_before(model, data, top_k, not push, batch_size, device, progress)
    passes.append("before")
    beside = _Beside(model, data, batch_size, fits=push and refit != "keep")
    state_bytes = near.nbytes() + before.nbytes()
    sources = _push(protos, near, before, push)
    fits: dict[int, dict[str, Any]] = {}
    after: _After | None = None
    if push:
        fits, after, held = _refit_and_retrieve(
            model,
            data,
            refit,
            top_k,
            old_anchors,
            start,
            sources,
            passes,
            batch_size,
            device,
            progress,
        )
        state_bytes = max(state_bytes, held)
        familiarity = after.familiarity
        val.measure("after", "validation after projection:  %s")
    else:  # nothing moved: pass 1 already holds the cases
        familiarity = _pass_familiarity(model, data, batch_size, device, progress)
        passes.append("familiarity")

    head_losses: list[float] = []
    if finetune_head_epochs > 0:
        head_losses = _finetune_head(
            model,
            dataset,
            int(finetune_head_epochs),
            batch_size,
            device,
            finetune_lr,
            seed,
            progress,
        )
        val.measure("finetuned", "validation after head fine-tuning: %s")

    records = _prototype_records(
        model, dataset, before, sources, after, start, fits, push, patch_fraction, patch_size
    )
    settings = _settings(
        top_k,
        batch_size,
        push,
        refit,
        patch_fraction,
        patch_size,
        finetune_head_epochs,
        finetune_lr,
        seed,
    )
    record = _record(model, dataset, settings, records, sources, familiarity, val.metrics)
    record["head_losses"] = head_losses
    calibration = calibrate_on_dataset(model, data, batch_size=batch_size, started=beside.join())
    if calibration is not None:
        record["familiarity_calibration"] = calibration.to_record()
    top = after.top if after is not None else before
    return _result(model, record, top, state_bytes, passes)


class _Beside:
    """The work a projection runs on a thread beside its refit and records (module docstring):
    the shape test's turned copies that pass 1 left (`TurnedCopies`), then the features part
    of the familiarity calibration (`CalibrationFeatures`: its bank and the held-out shapes'
    surface and feature statistics). Both need only the backbone and add-on, which a projection
    does not change, and the features pass 1 kept; the calibration's shapes are read here,
    before the thread starts (the set's HDF5 reader is not for two threads at once). Mostly
    torch operations, which release the GIL, beside a refit that is mostly Python."""

    def __init__(self, model: Any, data: KeptFeatures, batch_size: int, fits: bool) -> None:
        """`fits`: the refit will fit (mu, sigma): its SciPy (0.5 s of imports) is imported on
        another thread meanwhile (`xpoint.lazy.preload`)."""
        if fits:
            from xpoint.lazy import preload

            preload("scipy.special", "scipy.optimize")
        self.picked = calibration_shapes(data)
        self.started: CalibrationFeatures | None = None
        self._error: BaseException | None = None
        side = data.side if isinstance(data.side, TurnedCopies) else None

        def run() -> None:
            try:
                if side is not None:
                    side.copies(model)
                if self.picked is not None:
                    self.started = start_calibration(model, data, *self.picked, batch_size)
            except BaseException as exc:  # raised again in the caller, by `join`
                self._error = exc

        self._thread = threading.Thread(target=run, name="xpoint-beside-refit", daemon=True)
        self._thread.start()

    def join(self) -> CalibrationFeatures | None:
        """Wait for the thread; its calibration part (None with fewer than 2 shapes). An error
        on the thread is raised here."""
        self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        return self.started


def _projection_set(dataset: Any, max_kept_bytes: int, batch_size: int) -> KeptFeatures:
    """The projection set, its first pass keeping features and the shape test's descriptors
    (module docstring) and running the shape test's turned copies while it waits for its
    reader (`_side`)."""
    return KeptFeatures(
        dataset, max_kept_bytes, watch=watch_descriptors, side=_side(dataset, batch_size)
    )


def _side(dataset: Any, batch_size: int) -> TurnedCopies | None:
    """The shape test's turned copies, run during the first pass while it waits for its reader
    (module docstring), in one process; None under torchrun (each rank reads a shard)."""
    from xpoint.distributed import context

    if MAX_SHAPE_BANK <= 0 or len(dataset) < 2 or context().world_size > 1:
        return None
    return TurnedCopies(len(dataset), batch_size)


class _Validation:
    """Validation metrics at the stages of a projection (nothing without a validation set)."""

    def __init__(
        self, model: Any, val_dataset: Any, batch_size: int, device: Any, progress: bool
    ) -> None:
        self.model, self.val_dataset = model, val_dataset
        self.batch_size, self.device, self.progress = batch_size, device, progress
        self.metrics: dict[str, Any] = {}

    def measure(self, stage: str, message: str) -> None:
        """Record `metrics[stage]` and log its headline with `message` (one `%s`)."""
        if self.val_dataset is None:
            return
        self.metrics[stage] = _metrics(
            self.model, self.val_dataset, self.batch_size, self.device, self.progress
        )
        log.info(message, _fmt(headline(self.metrics[stage])))


def _settings(
    top_k: int,
    batch_size: int,
    push: bool,
    refit: str,
    patch_fraction: float,
    patch_size: int,
    finetune_head_epochs: int,
    finetune_lr: float,
    seed: int,
) -> dict[str, Any]:
    """The record's "settings": the arguments, with the rules they imply."""
    return {
        "top_k": int(top_k),
        "batch_size": int(batch_size),
        "push": bool(push),
        "refit": refit if push else "keep",
        "source_rule": "max_cosine" if push else "max_activation",
        "patch_fraction": float(patch_fraction),
        "patch_size": patch_size,
        "finetune_head_epochs": int(finetune_head_epochs),
        "finetune_lr": float(finetune_lr),
        "seed": int(seed),
    }


def _result(
    model: Any, record: dict[str, Any], top: RunningTopK, state_bytes: int, passes: list[str]
) -> ProjectionResult:
    """The `ProjectionResult`: the record, the model's weights (CPU) and the final top-k."""
    model.eval()
    state = {name: t.detach().cpu().clone() for name, t in model.state_dict().items()}
    return ProjectionResult(
        record=record,
        state_dict=state,
        top_shape=top.shape.cpu(),
        top_point=top.point.cpu(),
        top_activation=top.value.cpu().exp(),
        state_bytes=int(state_bytes),
        passes=passes,
    )


def _record(
    model: Any,
    dataset: Any,
    settings: dict[str, Any],
    records: list[dict[str, Any]],
    sources: _Sources,
    familiarity: Tensor,
    metrics: dict[str, Any],
) -> dict[str, Any]:
    """The checkpoint's "projection" dict (documented in `project_prototypes`)."""
    from xpoint.runtime import now_iso

    has = sources.has_candidates.cpu()
    return {
        "format_version": PROJECTION_VERSION,
        "created": now_iso(),
        "settings": settings,
        "projection_set": {
            "shapes": len(dataset),
            "points": _num_points(dataset),
            "path": str(getattr(dataset, "path", "")) or None,
        },
        "prototypes": records,
        "duplicates": duplicate_sources(sources.shape.cpu(), sources.point.cpu(), has),
        "unprojected": [j for j in range(len(has)) if not bool(has[j])],
        "familiarity": histogram_record(familiarity.cpu()),
        "metrics": metrics,
    }


def _refit_and_retrieve(
    model: Any,
    dataset: Any,
    refit: str,
    top_k: int,
    old_anchors: Tensor,
    start: tuple[Tensor, Tensor],
    sources: _Sources,
    passes: list[str],
    batch_size: int,
    device: Any,
    progress: bool,
) -> tuple[dict[int, dict[str, Any]], _After, int]:
    """Passes 2 and 3 after a push: the refit (unless "keep") and the cases after projection.

    Returns:
        (fit records, pass 3's findings, the most bytes the statistics held); appends the pass
        names to `passes`.
    """
    fits: dict[int, dict[str, Any]] = {}
    held = 0
    refitted = _refit_unless_keep(
        model, dataset, refit, old_anchors, start, sources, batch_size, device, progress
    )
    if refitted is not None:
        fits, held = refitted
        passes.append("refit")
    after = _pass_after(model, dataset, top_k, sources, batch_size, device, progress)
    passes.append("after")
    return fits, after, max(held, after.nbytes())


def _exp(log_value: Tensor | float) -> float | None:
    v = float(log_value)
    return math.exp(v) if math.isfinite(v) else None


def _finite(value: Tensor | float) -> float | None:
    v = float(value)
    return v if math.isfinite(v) else None


def _fmt(metrics: Mapping[str, float]) -> str:
    return " ".join(f"{k} {v:.4f}" for k, v in metrics.items()) or "(no metrics)"


def apply_projection(ckpt: Mapping[str, Any], result: ProjectionResult) -> dict[str, Any]:
    """A copy of `ckpt` with the projected weights and `ckpt["projection"] = result.record`.

    Save it with `xpoint.checkpoint.write_checkpoint_dict`; resume-only entries are dropped.
    """
    from xpoint.checkpoint import with_projection

    out = with_projection(ckpt, copy.copy(result.record), result.state_dict)
    metrics = dict(out.get("metrics") or {})
    if result.record.get("metrics"):
        metrics["projection"] = {
            stage: headline(m) for stage, m in result.record["metrics"].items()
        }
    out["metrics"] = metrics
    return out


def summary_lines(record: Mapping[str, Any]) -> list[str]:
    """Human-readable lines for `xpoint project`: per prototype, duplicates, metrics."""
    lines = [
        f"{'proto':>5}  {'class':<12} {'source':<28} {'point':>5}  {'act before':>10} "
        f"{'act after':>10}  {'mu':>13}  {'sigma':>13}"
    ]
    for rec in record["prototypes"]:
        src = rec["source"]
        where = f"{src['category']} {src['shape_id']}" if src else "(no candidates)"
        point = str(src["point_index"]) if src else "-"
        lines.append(
            f"{rec['prototype']:>5}  {rec['class_name']:<12} {where[:28]:<28} {point:>5}  "
            f"{_num(rec['activation_before']):>10} {_num(rec['activation_after']):>10}  "
            f"{rec['mu_before']:6.3f}>{rec['mu_after']:6.3f}  "
            f"{rec['sigma_before']:6.3f}>{rec['sigma_after']:6.3f}"
        )
    dups = record.get("duplicates") or []
    lines.append(
        "duplicates: "
        + (
            "; ".join(", ".join(map(str, g)) for g in dups)
            if dups
            else "none (every prototype has its own source point)"
        )
    )
    if record.get("unprojected"):
        lines.append(
            "not projected (no candidate points in the set): "
            + ", ".join(map(str, record["unprojected"]))
        )
    for stage, metrics in (record.get("metrics") or {}).items():
        lines.append(f"validation {stage:<9} {_fmt(headline(metrics))}")
    return lines


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


__all__ = [
    "PROJECTION_VERSION",
    "ProjectionResult",
    "apply_projection",
    "candidate_mask",
    "headline",
    "project_prototypes",
    "summary_lines",
]
