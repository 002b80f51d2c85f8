"""`xpoint audit` under `torchrun --nproc_per_node=N`: each rank measures a shard of the shapes.

The audit's streaming pass (`xpoint.explain.audit.run._StreamingPass`) is cut at its batches:
the shapes are read in batches of `batch_size` as one process reads them and batch b goes to
rank b % W (`xpoint.distributed.shard`), so every model forward (the pass, the stability
perturbations, the deletion / insertion curves) sees the batch one process gives it. Each batch
is measured into a pass of its own; the passes of every rank are gathered on every rank and
folded in batch order into one (`fold`): the top-K shapes merged by (score desc, index asc) as
one pass keeps them, the per-batch sums added in the order one process adds them, the cached
rows and curves concatenated in shape order. The pass that comes out is the one a single
process builds, float for float, so the table and the summary after it (computed on every rank;
rank 0 writes them) are identical to a single-process audit's.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np


def _world() -> tuple[int, int]:
    from xpoint.distributed import context

    ctx = context()
    return (ctx.rank, ctx.world_size) if ctx.enabled else (0, 1)


def sharded() -> bool:
    """True inside a process group of more than one rank."""
    return _world()[1] > 1


def _state(run: Any, start: int) -> dict[str, Any]:
    """What one batch's pass holds (everything but the model), picklable."""
    return {
        "start": start,
        "tracker": (run.tracker.scores, run.tracker.indices, run.tracker.payload),
        "wins": run.wins,
        "own_wins": run.own_wins,
        "region_points": run.region_points,
        "indicators": run.indicators,
        "eligibles": run.eligibles,
        "stab": (run.stab._jaccard, run.stab._same, run.stab._count),
        "curves": run.curves,
        "cached": [run.cached_act, run.cached_logits, run.cached_labels, run.cached_probs],
        "shape_ids": run.shape_ids,
        "present": run.present,
        "num_points": run.num_points,
        "has_part": run.has_part,
        "seen": run.seen - start,
    }


def merge_top_k(tracker: Any, scores: Any, indices: Any, payload: dict[str, Any]) -> None:
    """Merge another top-K (scores / indices (P, K'), payload name -> (P, K', ...)) over other
    shapes into `tracker` (`TopKShapes`), in place, by its order: score desc, index asc."""
    all_scores = np.concatenate([tracker.scores, scores], axis=1)
    all_index = np.concatenate([tracker.indices, indices], axis=1)
    key_index = np.where(all_index < 0, np.iinfo(np.int64).max, all_index)
    key_scores = np.where(np.isnan(all_scores), -np.inf, all_scores)
    order = np.lexsort((key_index, -key_scores), axis=-1)[:, : tracker.k]
    tracker.scores = np.take_along_axis(all_scores, order, axis=1)
    tracker.indices = np.take_along_axis(all_index, order, axis=1)
    for name, values in payload.items():
        old = tracker.payload.get(name)
        if old is None:
            old = np.zeros((values.shape[0], 0, *values.shape[2:]), dtype=values.dtype)
        joined = np.concatenate([old, values], axis=1)
        pick = order.reshape(*order.shape, *([1] * (joined.ndim - 2)))
        tracker.payload[name] = np.take_along_axis(joined, pick, axis=1)


def _add_sums(store: dict[str, np.ndarray], part: dict[str, np.ndarray], p: int) -> None:
    for kind, values in part.items():
        store.setdefault(kind, np.zeros(p))
        store[kind] += values  # the batch's sum, added where one process adds it


def fold(run: Any, part: dict[str, Any]) -> None:
    """Add one batch's pass (`_state`) to `run`, as `_StreamingPass.add` of that batch would."""
    merge_top_k(run.tracker, *part["tracker"])
    run.wins += part["wins"]
    run.own_wins += part["own_wins"]
    if part["region_points"] is not None:
        points = part["region_points"]
        run.region_points = points if run.region_points is None else run.region_points + points
    run.indicators += part["indicators"]
    run.eligibles += part["eligibles"]
    for store, values in zip((run.stab._jaccard, run.stab._same, run.stab._count), part["stab"]):
        _add_sums(store, values, run.ctx.p)
    for a, curves in part["curves"].items():
        run.curves.setdefault(a, []).extend(curves)
    mine = [run.cached_act, run.cached_logits, run.cached_labels, run.cached_probs]
    for cache, values in zip(mine, part["cached"]):
        cache.extend(values)
    run.shape_ids.update(part["shape_ids"])
    run.present |= part["present"]
    run.num_points = part["num_points"]
    run.has_part = run.has_part or part["has_part"]
    run.seen += part["seen"]


def stream(
    new_pass: Callable[[], Any],
    batches: Iterable[tuple[int, dict[str, Any]]],
) -> Any:
    """The audit's streaming pass over this rank's batches, merged over every rank.

    Args:
        new_pass: makes an empty `_StreamingPass`.
        batches: this rank's (position of its first shape, batch) pairs.

    Returns:
        The pass one process would have built over all the batches (on every rank).
    """
    from xpoint.distributed import all_gather_objects

    parts = []
    for start, batch in batches:
        one = new_pass()
        one.seen = start  # the faithfulness curves go to the first shapes of the whole set
        one.add(batch)
        parts.append(_state(one, start))
    every: Sequence[dict[str, Any]] = [p for rank in all_gather_objects(parts) for p in rank]
    run = new_pass()
    for part in sorted(every, key=lambda p: p["start"]):
        fold(run, part)
    return run


__all__ = ["fold", "merge_top_k", "sharded", "stream"]
