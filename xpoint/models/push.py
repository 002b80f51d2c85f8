"""The push of prototype training: move every anchor onto a real training point, refit (mu, sigma).

    sources = push_prototypes(model, dataset, refit="cap")   # in place; returns the sources

Shared by training (the push epochs of the prototype schedule, `xpoint.train`) and by
`xpoint project` (`xpoint.explain.projection`, which adds the top-k cases, patches and
familiarity on top). Method (details in `xpoint.explain.projection`):

1. Candidates of prototype j of class c: the points whose ground truth carries c
   (`candidate_mask`).
2. Pass 1: per prototype the candidate with the highest cosine to the anchor (its feature kept).
3. Push: the anchor is set to that feature (normalised).
4. Pass 2: (mu, sigma) refitted (`xpoint.models.refit`; `cap`: mu = 1, sigma by least squares
   against the activations before the push).

Memory is O(P D) plus the refit statistics (O(P * MATCH_BINS)), whatever the number of shapes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from xpoint.models.alive_anchors import revive_dead
from xpoint.models.class_kmeans import ClassBank, FeatureBank, distinct_anchors
from xpoint.models.pure_anchors import PuritySample, pure_anchors
from xpoint.models.refit import RefitStatistics
from xpoint.models.topk import RunningTopK


def candidate_mask(labels: Tensor, prototype_class: Tensor, task: str) -> Tensor:
    """Which points are candidates of which prototype.

    Args:
        labels: (B, N, 18) soft ground-truth scores.
        prototype_class: (P,) class of each prototype (-1 = shared: every point is a candidate).
        task: "multiclass" (class = the multi-class target, No Label included) or "multilabel"
            (class c = affordance c with score >= 0.5).

    Returns:
        (B, N, P) bool.
    """
    from xpoint.data.transforms import multiclass_targets

    cls = prototype_class.to(labels.device)
    shared = (cls < 0).view(1, 1, -1)
    if task == "multiclass":
        target = multiclass_targets(labels)  # (B, N)
        own = target.unsqueeze(-1) == cls.view(1, 1, -1)
    else:
        positive = labels >= 0.5  # (B, N, 18)
        own = positive[..., cls.clamp(min=0)]
    return own | shared


def _loader(dataset: Any, batch_size: int, shuffle: bool = False, seed: int = 0) -> Any:
    from torch.utils.data import DataLoader

    generator = torch.Generator().manual_seed(seed) if shuffle else None
    return DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle, num_workers=0, generator=generator
    )


def _batches(
    model: Any,
    dataset: Any,
    batch_size: int,
    device: Any,
    desc: str,
    progress: bool,
    outputs: str = "model",
) -> Iterable[tuple[Tensor, Tensor, Any]]:
    """Yield (shape_index (B,), labels (B, N, 18), ModelOutput) over `dataset`, in order.

    Under torchrun only this rank's shard (`xpoint.distributed.shard`); the callers merge what
    they kept over the ranks. A `dataset` with `feature_batches`
    (`xpoint.models.kept_features.KeptFeatures`) yields the same batches itself: the model's
    once, then the prototype layer on the features it kept; a replay gives only the
    `outputs` a pass asks for (`KeptFeatures.feature_batches`; the others are None), the model
    always all of them."""
    replay = getattr(dataset, "feature_batches", None)
    if replay is not None:
        yield from replay(
            model, batch_size, device, desc, progress, forward=_model_batches, outputs=outputs
        )
        return
    yield from _model_batches(model, dataset, batch_size, device, desc, progress)


class SideWork(Protocol):
    """Work that a first pass over a dataset does with the model in the time it waits for the
    reader (a projection's familiarity calibration: `xpoint.explain.shape_familiarity.
    TurnedCopies`)."""

    def offer(self, index: Tensor, points: Tensor) -> None:
        """The dataset indices (B,) and model inputs (B, N, 3) of a batch the pass read."""

    def step(self, model: Any) -> bool:
        """Run one unit of the work that is ready; False when none is."""


def _model_batches(
    model: Any,
    dataset: Any,
    batch_size: int,
    device: Any,
    desc: str,
    progress: bool,
    keep: Callable[[Tensor, Tensor, Tensor], None] | None = None,
    side: SideWork | None = None,
) -> Iterable[tuple[Tensor, Tensor, Any]]:
    """`_batches` through the model (this rank's shard); `keep(index, labels, features)` sees
    every batch first. The batches are read ahead on a thread (`xpoint.data.prefetch`); `side`
    sees every batch's model inputs and does its work with the model while the reader is
    behind (`SideWork`)."""
    from torch.utils.data import Subset

    from xpoint.data.prefetch import prefetch
    from xpoint.distributed import context, shard
    from xpoint.progress import progress as progress_bar

    dtype = next(model.parameters()).dtype
    mine = torch.tensor(shard(len(dataset), batch_size), dtype=torch.long)
    loader = _loader(Subset(dataset, mine.tolist()), batch_size)
    progress = progress and context().is_main
    idle = (lambda: side.step(model)) if side is not None else None
    ahead = prefetch(loader, idle=idle)  # the next batches read while the model runs
    iterable = (
        progress_bar(ahead, desc=desc, total=len(loader), unit="batch") if progress else ahead
    )
    start = 0
    for batch in iterable:
        xyz = batch["points"].to(device=device, dtype=dtype)
        labels = batch["labels"].to(device=device, dtype=dtype)
        rows = mine[start : start + xyz.shape[0]]
        index = rows.to(device)
        start += xyz.shape[0]
        if side is not None:
            side.offer(rows, batch["points"])
        with torch.inference_mode():
            out = model(xyz)
        if keep is not None:
            keep(index, labels, out.features)
        yield stats_side(index, labels, out, xyz.device)


def stats_side(index: Tensor, labels: Tensor, out: Any, device: Any) -> tuple[Tensor, Tensor, Any]:
    """(index, labels, out) on the device of the float64 bookkeeping (`_stats_device`)."""
    here = _stats_device(device)
    if here != torch.device(device):  # float64 bookkeeping needs a device that has it
        out = type(out)(*(t.to(here) if t is not None else None for t in out))
        index, labels = index.to(here), labels.to(here)
    return index, labels, out


def _stats_device(device: Any) -> torch.device:
    """Where the float64 streaming state lives: the model's device, except Apple's MPS (no
    float64), whose outputs are moved to the CPU."""
    device = torch.device(device)
    return torch.device("cpu") if device.type == "mps" else device


# -- the result ---------------------------------------------------------------------------------


@dataclass
class _Sources:
    """Per prototype, the training point its anchor sits on after the push (P,) each."""

    shape: Tensor
    point: Tensor
    cosine_before: Tensor
    activation_before: Tensor
    has_candidates: Tensor


def _pass_before(
    model: Any,
    dataset: Any,
    k: int,
    keep_maps: bool,
    batch_size: int,
    device: Any,
    progress: bool,
    bank: FeatureBank | None = None,
    sample: PuritySample | None = None,
) -> tuple[RunningTopK, RunningTopK]:
    """Pass 1: per prototype the max-cosine candidate (with its feature and activation) and the
    top-k candidates by activation, with the model as it is; with `bank`, each class's candidate
    features are also added to it (the distinct and pure pushes), with `sample` whole shapes
    (the pure push)."""
    protos = model.prototypes
    p, n = protos.num_prototypes, _num_points(dataset)
    here = _stats_device(device)
    near = RunningTopK(p, 1, vector_dim=protos.dim, extras=("activation",), device=here)
    best = RunningTopK(p, k, map_points=n if keep_maps else 0, device=here)
    for index, labels, out in _batches(
        model, dataset, batch_size, device, "projection: before", progress
    ):
        mask = candidate_mask(labels, protos.prototype_class, model.task)
        near.update(
            out.cosine.masked_fill(~mask, -math.inf),
            index,
            vectors=out.features,
            extras={"activation": out.activations},
        )
        best.update(
            out.log_density.masked_fill(~mask, -math.inf),
            index,
            maps=out.activations if keep_maps else None,
        )
        if bank is not None:
            _add_to_bank(bank, model, index, out, mask)
        if sample is not None:
            sample.add(index, out.features, labels, model.task)
    kept: list[Any] = [p for p in (near, best, bank, sample) if p is not None]
    for part in kept:  # under torchrun: every rank's shard, merged exactly
        part.all_gather_merge()
    return near, best


def _add_to_bank(bank: FeatureBank, model: Any, index: Tensor, out: Any, mask: Tensor) -> None:
    """One batch's candidate features of each class, with the model's probability of the class
    at each point (multi-class: the 19-way softmax; multi-label: the sigmoids)."""
    cls = model.prototypes.prototype_class
    first = [int((cls == c).nonzero()[0]) for c in bank.classes]
    probs = out.logits.softmax(-1) if model.task == "multiclass" else torch.sigmoid(out.logits)
    classes = torch.tensor(bank.classes, device=probs.device)
    confidence = probs[..., classes.clamp(min=0)] * (classes >= 0)  # shared: no class
    bank.add(index, out.features, mask[..., first], confidence)


def _push(protos: Any, near: RunningTopK, best: RunningTopK, push: bool) -> _Sources:
    """Move each anchor with candidates onto its max-cosine candidate's feature (or, without
    push, only name the best case as the source)."""
    has = best.shape[:, 0] >= 0
    if not push:
        return _Sources(
            best.shape[:, 0].clone(),
            best.point[:, 0].clone(),
            torch.full_like(best.value[:, 0], math.nan),
            best.value[:, 0].exp(),
            has,
        )
    for j in torch.nonzero(has).flatten().tolist():
        protos.set_anchor(j, near.kept_vectors()[j, 0].to(protos.anchor_param.dtype))
    return _Sources(
        near.shape[:, 0].clone(),
        near.point[:, 0].clone(),
        near.value[:, 0].clone(),
        near.extras["activation"][:, 0].clone(),
        has,
    )


def _move(protos: Any, sources: _Sources, old: Tensor, j: int, bank: ClassBank, r: int) -> None:
    """Set prototype j's anchor on row r of a class bank and name that point its source."""
    vector = bank.features[r]
    protos.set_anchor(j, vector.to(protos.anchor_param.dtype))
    sources.shape[j] = int(bank.shape[r])
    sources.point[j] = int(bank.point[r])
    sources.cosine_before[j] = float(vector.to(old) @ old[j])


def _moved_activations(protos: Any, sources: _Sources, moved: Tensor) -> None:
    """The old prototype's activation at each moved prototype's new source point."""
    if bool(moved.any()):
        with torch.no_grad():
            cos = sources.cosine_before.to(protos.mu.device, protos.mu.dtype)
            act = protos.log_density(cos.nan_to_num(1.0).clamp(-1.0, 1.0)).exp()
        sources.activation_before[moved] = act.to(sources.activation_before)[moved]


def _push_distinct(model: Any, near: RunningTopK, best: RunningTopK, bank: FeatureBank) -> _Sources:
    """The nearest-point push, then a class's duplicates moved onto distinct training points
    (`xpoint.models.class_kmeans.distinct_anchors`)."""
    protos = model.prototypes
    old = protos.anchors.detach().float().clone()
    sources = _push(protos, near, best, True)
    pushed = protos.anchors.detach().float()
    moved_any = torch.zeros(protos.num_prototypes, dtype=torch.bool)
    for c in bank.classes:
        members = (protos.prototype_class == c).nonzero().flatten().cpu()
        class_bank = bank.of_class(c)
        if class_bank is None:
            continue
        moved, rows = distinct_anchors(class_bank, pushed[members.to(pushed.device)])
        for k in torch.nonzero(moved).flatten().tolist():
            _move(protos, sources, old, int(members[k]), class_bank, int(rows[k]))
            moved_any[int(members[k])] = True
    _moved_activations(protos, sources, moved_any)
    return sources


def _push_pure(
    model: Any,
    near: RunningTopK,
    best: RunningTopK,
    bank: FeatureBank,
    sample: PuritySample,
    revive: bool = False,
) -> _Sources:
    """The nearest-point push, then every class's anchors moved onto its purest distinct
    training points (`xpoint.models.pure_anchors`), class by class, each distinct from the
    anchors placed before it; shared prototypes and classes without bank points or sample points
    keep their nearest point. With `revive`, the prototypes that are then dead on the sample
    are moved onto points they win (`xpoint.models.alive_anchors`)."""
    protos = model.prototypes
    old = protos.anchors.detach().float().clone()
    sources = _push(protos, near, best, True)
    kept = sample.tensors()
    moved_any = torch.zeros(protos.num_prototypes, dtype=torch.bool)
    if kept is None:
        return sources
    features, regions, shape = kept
    cls = protos.prototype_class.cpu()
    banks = {c: bank.of_class(c) for c in bank.classes if c >= 0 and bool(regions[..., c].any())}
    moving = {c: b for c, b in banks.items() if b is not None}
    fixed = ~torch.isin(cls, torch.tensor(list(moving), dtype=cls.dtype))
    held = protos.anchors.detach().float()[fixed.to(protos.anchors.device)]
    for c, class_bank in moving.items():
        members = (cls == c).nonzero().flatten()
        rows, _ = pure_anchors(
            class_bank, features, regions[..., c], shape, len(members), taken=held
        )
        for k, r in enumerate(rows.tolist()):
            _move(protos, sources, old, int(members[k]), class_bank, r)
            moved_any[int(members[k])] = True
        held = torch.cat([held, class_bank.features[rows].to(held)])
    if revive:
        for j, r in revive_dead(protos, moving, features, regions, shape).items():
            _move(protos, sources, old, j, moving[int(cls[j])], r)
            moved_any[j] = True
    _moved_activations(protos, sources, moved_any)
    return sources


def _pass_refit(
    model: Any,
    dataset: Any,
    refit: str,
    old_anchors: Tensor,
    start: tuple[Tensor, Tensor],
    has_candidates: Tensor,
    batch_size: int,
    device: Any,
    progress: bool,
) -> tuple[dict[int, dict[str, Any]], int]:
    """Pass 2: refit (mu, sigma) of every pushed prototype; returns the fit records and the
    bytes the statistics held."""
    protos = model.prototypes
    here = _stats_device(device)
    stats = RefitStatistics(refit, protos.num_prototypes, device=here)
    anchors = old_anchors.to(here).double()
    mu, sigma = start[0].to(here), start[1].to(here)
    for _, labels, out in _batches(
        model, dataset, batch_size, device, "projection: refit", progress, outputs="cosine"
    ):
        mask = candidate_mask(labels, protos.prototype_class, model.task)
        # the model already has the new anchors: the old prototypes' view of these points is
        # recomputed from the features with the old anchors and (mu, sigma)
        unit = torch.nn.functional.normalize(out.features.double(), dim=-1)
        with torch.no_grad():
            old_log = old_log_density(unit, anchors, mu, sigma, protos.truncated)
        stats.update(mask, old_log, out.cosine)
    stats.all_reduce()  # under torchrun: the statistics of every rank's shard
    fits = {}
    for j in torch.nonzero(has_candidates).flatten().tolist():
        mu_j, sigma_j, fits[j] = stats.fit(
            j,
            (float(start[0][j]), float(start[1][j])),
            sigma_min=float(protos.sigma_min),
            truncated=protos.truncated,
        )
        protos.set_mu_sigma(j, mu_j, sigma_j)
    return fits, stats.nbytes()


def old_log_density(
    unit: Tensor, anchors: Tensor, mu: Tensor, sigma: Tensor, truncated: bool = True
) -> Tensor:
    """(B, N, P) float64 log activations of prototypes (anchors (P, D), mu, sigma (P,)) at unit
    features (B, N, D): `truncated_normal_log_pdf((unit @ anchors.T).clamp(-1, 1), mu, sigma)`
    (or the untruncated kernel), the same bits with fewer temporaries: the cosines are clamped
    into the support, so that function's -inf outside it changes nothing (NaN cosines, which
    it maps to -inf, go through it)."""
    from xpoint.models.prototypes import (
        _HALF_LOG_2PI,
        truncated_normal_log_normaliser,
        truncated_normal_log_pdf,
        untruncated_log_kernel,
    )

    s = unit @ anchors.T
    s.clamp_(-1.0, 1.0)
    if not truncated:
        return untruncated_log_kernel(s, mu, sigma)
    if bool(torch.isnan(s).any()):
        return truncated_normal_log_pdf(s, mu, sigma)
    z = s.sub_(mu).div_(sigma)  # (s - mu) / sigma
    out = z * -0.5
    out.mul_(z)
    out.sub_(torch.log(sigma))
    out.sub_(_HALF_LOG_2PI)
    return out.sub_(truncated_normal_log_normaliser(mu, sigma))


def _start_state(protos: Any) -> tuple[tuple[Tensor, Tensor], Tensor]:
    """((mu, sigma) float64 (P,) on the CPU, anchors (P, D)): copies from before the push."""
    start = (
        protos.mu.detach().cpu().double().clone(),
        protos.sigma.detach().cpu().double().clone(),
    )
    return start, protos.anchors.detach().clone()


def _refit_unless_keep(
    model: Any,
    dataset: Any,
    refit: str,
    old_anchors: Tensor,
    start: tuple[Tensor, Tensor],
    sources: _Sources,
    batch_size: int,
    device: Any,
    progress: bool,
) -> tuple[dict[int, dict[str, Any]], int] | None:
    """Pass 2 (`_pass_refit`) for the pushed prototypes, or None with refit "keep"."""
    if refit == "keep":
        return None
    return _pass_refit(
        model,
        dataset,
        refit,
        old_anchors,
        start,
        sources.has_candidates,
        batch_size,
        device,
        progress,
    )


def _num_points(dataset: Any) -> int:
    return int(dataset[0]["points"].shape[0])


def duplicate_sources(shape: Tensor, point: Tensor, valid: Tensor) -> list[list[int]]:
    """Groups (>= 2) of prototypes whose source is the same (shape, point)."""
    groups: dict[tuple[int, int], list[int]] = {}
    for j in range(shape.shape[0]):
        if bool(valid[j]):
            groups.setdefault((int(shape[j]), int(point[j])), []).append(j)
    return [g for g in groups.values() if len(g) > 1]


def push_prototypes(
    model: Any,
    dataset: Any,
    *,
    refit: str = "cap",
    select: str = "nearest",
    batch_size: int = 16,
    device: Any = "cpu",
    progress: bool = False,
) -> dict[str, Any]:
    """Push every prototype with candidates onto a training point and refit (mu, sigma).

    The model is changed in place and left in eval mode.

    Args:
        model: an `XPointNet` with prototypes.
        dataset: the projection set (map-style, sample dicts with `points` (N, 3) and `labels`
            (N, 18)), read in order.
        refit: "cap", "match", "owned", "class" or "keep" (`xpoint.models.refit.REFITS`).
        select: "nearest" (each anchor onto its max-cosine candidate) or "distinct" (the same,
            then a class's duplicates moved onto distinct points that cover the class's
            features, `xpoint.models.class_kmeans`) or "pure" (every class's anchors onto its
            training points whose neighbourhoods are most its own, `xpoint.models.pure_anchors`)
            or "alive" (the pure push, then the prototypes dead on its sample moved onto points
            they win, `xpoint.models.alive_anchors`).

    Returns:
        `{"shape": (P,) int64, "point": (P,) int64, "has_candidates": (P,) bool,
        "duplicates": groups of prototypes sharing a source point}` on the CPU.
    """
    protos = model.prototypes
    device = torch.device(device) if not isinstance(device, torch.device) else device
    model.eval()
    start, old_anchors = _start_state(protos)
    if select == "distinct":
        bank = FeatureBank.for_prototypes(protos.prototype_class.cpu(), shapes=len(dataset))
        near, best = _pass_before(model, dataset, 1, False, batch_size, device, progress, bank)
        sources = _push_distinct(model, near, best, bank)
    elif select in ("pure", "alive"):
        bank = FeatureBank.for_prototypes(protos.prototype_class.cpu(), shapes=len(dataset))
        sample = PuritySample.for_dataset(len(dataset), _num_points(dataset))
        near, best = _pass_before(
            model, dataset, 1, False, batch_size, device, progress, bank, sample
        )
        sources = _push_pure(model, near, best, bank, sample, revive=select == "alive")
    elif select == "nearest":
        near, best = _pass_before(model, dataset, 1, False, batch_size, device, progress)
        sources = _push(protos, near, best, True)
    else:
        raise ValueError(
            "push_prototypes: select must be 'nearest', 'distinct', 'pure' or 'alive', "
            f"not {select!r}"
        )
    _refit_unless_keep(
        model, dataset, refit, old_anchors, start, sources, batch_size, device, progress
    )
    has = sources.has_candidates.cpu()
    return {
        "shape": sources.shape.cpu(),
        "point": sources.point.cpu(),
        "has_candidates": has,
        "duplicates": duplicate_sources(sources.shape.cpu(), sources.point.cpu(), has),
    }


__all__ = ["candidate_mask", "duplicate_sources", "old_log_density", "push_prototypes"]
