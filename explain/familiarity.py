"""Familiarity: where the model has no case for a point, i.e. where it extrapolates.

A point is *familiar* when three tests pass, each calibrated on training shapes so that about
`CALIBRATION_QUANTILE` (0.5 %) of held-out training points fail it:

1. **surface**: the input looks like a sampled surface there. Local surface variation
   lambda_min / (lambda_1 + lambda_2 + lambda_3) of the covariance of the point's 16 nearest
   input points, then the median over its 64 nearest points (so sharp corners of real objects do
   not count, while noise, blobs and clusters, which are volumes, do).
2. **feature**: the backbone's feature of the point lies near training features: the distance to
   its 5th nearest neighbour in a bank of training point features, averaged over its 64 nearest
   input points.
3. **prototype**: some prototype that is *not flat* explains the point: the best normalised
   similarity q_j = exp(log p_j - log p_j,max) over prototypes with sigma below `FLAT_SIGMA`
   (a prototype whose sigma sits near its cap of 1 has a density that is almost constant in the
   cosine, so it "fits" every point and is no evidence of familiarity).

The calibration (`FamiliarityCalibration`: the feature bank and the three thresholds) is computed
by the projection (`xpoint project`, and the record of a model pushed in training) on 64
training shapes spread evenly over the projection set (`calibrate_on_dataset`) and stored as
`ckpt["projection"]["familiarity_calibration"]` (`FamiliarityCalibration.to_record`). For an
older projected checkpoint without one it is computed from the training shapes the checkpoint
records (its prototypes' top-k training cases, `ckpt["projection"]["prototypes"][j]["examples"]`,
the shapes most like the prototypes: thresholds set there are tighter), once per model and
process, and cached.

4. **shape** (`xpoint.explain.shape_familiarity`): the shape *as a whole* is near some training
   shape (its pooled backbone features against a bank of training shapes, many also turned about
   +y). A shape every patch of which looks familiar (a sphere, a bunny) passes the three point
   tests; this one sees it. Failing it makes every point unfamiliar; close below its threshold a
   growing share of the points (the largest feature statistics first).

Calibration record version 2 (`CALIBRATION_VERSION`) adds the shape test's bank and threshold
(`FamiliarityCalibration.shape`, `ShapeCalibration.to_record`, on up to 1024 projection-set
shapes). A stored version-1 calibration has none: the shape test is then calibrated lazily on
the training shapes the checkpoint records (all of its prototypes' distinct cases; once per
model and process, cached on disk like the fallback below). `studies/recalibrate_familiarity.py`
adds it to a checkpoint without changing anything else.

For a model that was never projected the old rule remains: a point is familiar when its best
normalised similarity over non-flat prototypes reaches `DEFAULT_FAMILIARITY_THRESHOLD` (0.05);
the surface and feature tests need training shapes and are skipped.

The projection-set histogram of the best normalised similarity (`add_to_histogram`,
`histogram_record`) is still recorded by `xpoint project`; its 1 % quantile is the prototype
threshold when no calibration can be computed.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import weakref
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from xpoint.errors import UsageError
from xpoint.explain.shape_familiarity import (
    MAX_SHAPE_BANK,
    RAMP_START,
    SHAPE_MEASURE,
    SHAPE_QUANTILE,
    ShapeCalibration,
    calibrate_shapes,
    calibrate_shapes_on_dataset,
    descriptors,
    shape_records,
    unfamiliar_by_share,
)

DEFAULT_FAMILIARITY_THRESHOLD = 0.05
FAMILIARITY_QUANTILE = 0.01
"""The projection-set quantile of the best normalised similarity used as the threshold."""
FLAT_SIGMA = 0.9
"""A prototype with sigma >= this is *flat* (the refits cap sigma at 1): no familiarity evidence."""
CALIBRATION_QUANTILE = 0.005
"""The share of held-out training points each familiarity test is calibrated to fail."""
SURFACE_K = 16
"""Neighbours of the local covariance in the surface test."""
SMOOTH_K = 64
"""Neighbours over which the surface (median) and feature (mean) statistics are pooled."""
FEATURE_K = 5
"""The feature test's distance is to the FEATURE_K-th nearest training feature."""
MAX_CALIBRATION_SHAPES = 64
"""Training shapes used to calibrate (half build the feature bank, half set the thresholds)."""
MAX_BANK = 16384
"""Training point features kept in the bank."""
CALIBRATION_VERSION = 2
"""Version of the familiarity calibration record: 2 adds `shape` (the shape test); 1 (no
`version` key) has the three point tests only."""
_LOGQ_LOW = -60.0
_LOGQ_BINS = 6000


def empty_histogram(device: Any = "cpu") -> Tensor:
    """A zeroed histogram of log q: (6000,) float64 bins of width 0.01 over [-60, 0]."""
    return torch.zeros(_LOGQ_BINS, dtype=torch.float64, device=device)


def add_to_histogram(hist: Tensor, protos: Any, log_density: Tensor) -> None:
    """Add every point's best log normalised similarity max_j (log p_j - log p_j,max) to `hist`
    (the log of `HyperPGPrototypes.normalised_similarity`, without its float32 underflow).

    Args:
        hist: (6000,) from `empty_histogram`, updated in place.
        protos: the `HyperPGPrototypes` that produced `log_density`.
        log_density: (B, N, P).
    """
    with torch.no_grad():
        peak = protos.log_density(protos.mu.clamp(-1.0, 1.0))  # (P,) log p at the mode
    logq = (log_density.double() - peak.to(log_density.device).double()).amax(-1).clamp(max=0.0)
    width = -_LOGQ_LOW / _LOGQ_BINS
    bins = ((logq - _LOGQ_LOW) / width).floor().long().clamp(0, _LOGQ_BINS - 1)
    hist += torch.bincount(bins.flatten(), minlength=_LOGQ_BINS).to(hist.dtype)


def histogram_record(hist: Tensor) -> dict[str, Any]:
    """Quantiles of the best normalised similarity over the projection set, from `hist`.

    Each quantile is reported as the lower edge of the histogram bin it falls in (bins of 0.01 in
    log similarity), so at most that fraction of the set's points lies below it.
    """
    total = float(hist.sum())
    cdf = torch.cumsum(hist, 0) / max(total, 1.0)
    width = -_LOGQ_LOW / _LOGQ_BINS
    quantiles = {}
    for q in (0.001, 0.01, 0.05, 0.1, 0.25, 0.5):
        b = min(int(torch.searchsorted(cdf, torch.tensor(q, dtype=cdf.dtype))), _LOGQ_BINS - 1)
        quantiles[str(q)] = 0.0 if b == 0 else math.exp(_LOGQ_LOW + b * width)
    return {
        "points": int(total),
        "quantiles": quantiles,
        "quantile": FAMILIARITY_QUANTILE,
        "threshold": quantiles[str(FAMILIARITY_QUANTILE)],
        "rule": "a point is familiar when its best normalised similarity is at least the "
        f"projection set's {FAMILIARITY_QUANTILE:g} quantile",
    }


def familiarity_threshold(
    ckpt: Mapping[str, Any], familiarity: float | None = None
) -> tuple[float, str]:
    """The threshold an explanation uses and where it came from (module docstring).

    Returns:
        (threshold, source): source is "argument", "projection set quantile 0.01" or "default".
    """
    if familiarity is not None:
        if not 0.0 <= familiarity <= 1.0:
            raise UsageError(f"familiarity threshold must be in [0, 1], got {familiarity}")
        return float(familiarity), "argument"
    recorded = (ckpt.get("projection") or {}).get("familiarity") or {}
    if recorded.get("threshold") is not None:
        return float(recorded["threshold"]), (
            f"projection set quantile {recorded.get('quantile', 0.01):g}"
        )
    return DEFAULT_FAMILIARITY_THRESHOLD, "default"


# --------------------------------------------------------------------------- calibrated tests


def flat_prototypes(protos: Any) -> np.ndarray:
    """(P,) bool: prototypes whose sigma is at least `FLAT_SIGMA` (near-constant densities)."""
    return protos.sigma.detach().cpu().double().numpy() >= FLAT_SIGMA


def _knn_indices(xyz: Tensor, k: int, dist: Tensor | None = None) -> Tensor:
    """(B, N, k) indices of each point's k nearest points (itself included), xyz (B, N, 3);
    `dist`: `torch.cdist(xyz, xyz)` when the caller has it already (the same result)."""
    k = min(k, xyz.shape[1])
    return (torch.cdist(xyz, xyz) if dist is None else dist).topk(k, dim=-1, largest=False).indices


def _gather(values: Tensor, idx: Tensor) -> Tensor:
    """values (B, N, ...) gathered at idx (B, N, k) -> (B, N, k, ...)."""
    b = torch.arange(values.shape[0], device=values.device).view(-1, 1, 1)
    return values[b, idx]


@dataclass
class Neighbours:
    """The input-space neighbourhoods both spatial statistics use, computed once per batch.

    xyz: (B, N, 3) float64; surface: (B, N, SURFACE_K) and smooth: (B, N, SMOOTH_K) indices of
    each point's nearest points (itself included), exactly as `_knn_indices` gives them.
    """

    xyz: Tensor
    surface: Tensor
    smooth: Tensor

    @classmethod
    def of(cls, xyz: Tensor) -> Neighbours:
        """The neighbourhoods of points xyz (B, N, 3): one distance matrix, one top-k.

        The surface neighbourhoods are the first `SURFACE_K` of the smooth ones when no two of
        any point's `SURFACE_K + 1` nearest distances are equal: both top-k then hold the same
        smallest distances in the same ascending order. With a tie among them (duplicated
        points, points on a grid) the order of the tied indices is the top-k's own, so the
        surface neighbourhoods take a top-k of their own, as before.
        """
        xyz = xyz.double()
        dist = torch.cdist(xyz, xyz)
        values, smooth = dist.topk(min(SMOOTH_K, xyz.shape[1]), dim=-1, largest=False)
        k = min(SURFACE_K, xyz.shape[1])
        head = values[..., : k + 1]
        if k < values.shape[-1] and bool((head[..., 1:] > head[..., :-1]).all()):
            return cls(xyz, smooth[..., :k], smooth)
        return cls(xyz, _knn_indices(xyz, SURFACE_K, dist), smooth)


def surface_statistic(xyz: Tensor, neighbours: Neighbours | None = None) -> Tensor:
    """(B, N) the surface test's statistic for points xyz (B, N, 3): the median over the
    `SMOOTH_K` nearest points of the local surface variation over `SURFACE_K` neighbours.
    `neighbours`: `Neighbours.of(xyz)` when the caller has it (the same result)."""
    nbrs = Neighbours.of(xyz) if neighbours is None else neighbours
    nb = _gather(nbrs.xyz, nbrs.surface)  # (B, N, k, 3)
    nb = nb - nb.mean(dim=2, keepdim=True)
    cov = nb.transpose(-1, -2) @ nb / nb.shape[2]
    ev = torch.linalg.eigvalsh(cov)  # ascending
    variation = ev[..., 0] / ev.sum(-1).clamp_min(1e-18)
    return _gather(variation, nbrs.smooth).median(dim=-1).values


_ROWS = 128
"""Feature rows per distance block in `kth_bank_distance` (the size matters little: blocks of
16-256 rows took 0.27-0.31 s per 8,192 rows against the shipped model's 16,384-row bank)."""
_MIN_ROWS = 16
"""A last block of fewer rows joins the block before it: products with so few rows take other
BLAS kernels (one row: a gemv), whose rounding differs from the gemm `torch.cdist` uses for the
whole matrix (on this project's machine: last blocks of 2 and 11 rows differed)."""
_GROUP = 128
"""Bank columns per group of the exact two-stage selection in `kth_bank_distance`."""


def kth_bank_distance(features: Tensor, bank: Tensor, k: int, threads: int | None = None) -> Tensor:
    """(R,) each feature row's (R, D) Euclidean distance to its k-th nearest bank row (K, D):
    exactly `torch.cdist(features, bank).topk(k, largest=False).values[:, -1]`, faster.

    The distances are the same numbers `torch.cdist` computes (its matrix-product form
    `[-2x, |x|^2, 1] @ [y, 1, |y|^2]^T`, then clamp at 0 and square root, both monotone, so
    they are taken after the selection), in blocks of `_ROWS` rows. The k-th smallest of a row
    lies in one of the k column groups of `_GROUP` with the smallest minima: every element
    outside them is at least the k-th smallest of those minima. A last block of fewer than
    `_MIN_ROWS` rows joins the block before it (BLAS computes such thin products with other
    kernels, whose rounding differs from the gemm `torch.cdist` uses for the whole matrix).
    Falls back to `torch.cdist` where that form is not the one it uses (both sides at most 25
    rows) or for NaN inputs.

    The blocks are independent: with `threads` > 1 (None: `xpoint.tuning.side_threads`, two
    threads on a 2-core machine where torch runs one) they are handed out to that many threads
    one at a time, each block computed exactly as on one thread, so the result is the same.
    """
    if (features.shape[0] <= 25 and bank.shape[0] <= 25) or not (
        bool(torch.isfinite(features).all()) and bool(torch.isfinite(bank).all())
    ):
        return torch.cdist(features, bank).topk(k, largest=False).values[:, -1]
    norm = bank.pow(2).sum(-1, keepdim=True)
    right = torch.cat([bank, torch.ones_like(norm), norm], -1).mT
    n = bank.shape[0]
    groups = n // _GROUP if n % _GROUP == 0 and n >= 2 * k * _GROUP else 0
    row_blocks = list(features.split(_ROWS))
    if len(row_blocks) > 1 and row_blocks[-1].shape[0] < _MIN_ROWS:  # thin products round
        row_blocks[-2:] = [features[-row_blocks[-1].shape[0] - row_blocks[-2].shape[0] :]]

    def kth(rows: Tensor) -> Tensor:  # (r, D) -> (r,) squared, before the clamp
        rn = rows.pow(2).sum(-1, keepdim=True)
        d = torch.cat([rows.mul(-2), rn, torch.ones_like(rn)], -1).matmul(right)  # (r, K)
        if groups:
            blocks = d.view(d.shape[0], groups, _GROUP)
            pick = blocks.amin(-1).topk(k, largest=False).indices  # (r, k) groups
            d = blocks.gather(1, pick.unsqueeze(-1).expand(-1, -1, _GROUP)).flatten(1)
        return d.topk(k, largest=False).values[:, -1]

    if threads is None:
        from xpoint.tuning import side_threads

        threads = side_threads()
    if threads > 1 and len(row_blocks) > 1 and features.device.type == "cpu":
        out = list(_search_pool(threads).map(kth, row_blocks))
    else:
        out = [kth(rows) for rows in row_blocks]
    return torch.cat(out).clamp_min_(0.0).sqrt_()


_POOL: tuple[int, ThreadPoolExecutor] | None = None
"""(threads, pool) of `_search_pool`."""
_POOL_LOCK = threading.Lock()


def _forget_pool_in_child() -> None:
    """After a fork: the child's copies of the pool (no threads) and of the lock (perhaps held by
    a thread that does not exist there) are dropped, so the child makes its own."""
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):  # not on Windows, which has no fork
    os.register_at_fork(after_in_child=_forget_pool_in_child)


def _search_pool(threads: int) -> ThreadPoolExecutor:
    """The bank search's thread pool of `threads` threads, made on first use (and again after a
    fork, `_forget_pool_in_child`, or for another thread count)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL[0] != threads:
            if _POOL is not None:
                _POOL[1].shutdown(wait=False)
            _POOL = (threads, ThreadPoolExecutor(threads, "xpoint-bank"))
        return _POOL[1]


def feature_statistic(
    xyz: Tensor, features: Tensor, bank: Tensor, neighbours: Neighbours | None = None
) -> Tensor:
    """(B, N) the feature test's statistic: distance of each point feature (B, N, D) to its
    `FEATURE_K`-th nearest bank feature (K, D), averaged over the `SMOOTH_K` nearest points.
    `neighbours`: `Neighbours.of(xyz)` when the caller has it (the same result)."""
    flat = features.reshape(-1, features.shape[-1]).float()
    bank = bank.to(flat.device, torch.float32)
    k = min(FEATURE_K, bank.shape[0])
    dist = kth_bank_distance(flat, bank, k).view(features.shape[:-1])
    nbrs = Neighbours.of(xyz) if neighbours is None else neighbours
    return _gather(dist.double(), nbrs.smooth).mean(dim=-1)


def best_log_similarity(protos: Any, log_density: Tensor, flat: np.ndarray) -> Tensor:
    """(B, N) max over non-flat prototypes of log q_j = log p_j - log p_j,max (<= 0); -inf
    where every prototype is flat."""
    with torch.no_grad():
        peak = protos.log_density(protos.mu.clamp(-1.0, 1.0))
    logq = (log_density.double() - peak.to(log_density.device).double()).clamp(max=0.0)
    keep = torch.as_tensor(~flat, device=logq.device)
    if not bool(keep.any()):
        return torch.full(logq.shape[:-1], -math.inf, dtype=torch.float64, device=logq.device)
    return logq[..., keep].amax(-1)


@dataclass
class FamiliarityScores:
    """The three point statistics for B shapes of N model points (float64 NumPy arrays (B, N))
    and, with a shape calibration, the shape test's statistic and share (B,) and its per-shape
    JSON records."""

    surface: np.ndarray | None
    feature: np.ndarray | None
    log_similarity: np.ndarray
    shape_statistic: np.ndarray | None = None
    shape_share: np.ndarray | None = None
    shape: list[dict[str, Any]] | None = None


@dataclass
class FamiliarityCalibration:
    """The feature bank and the thresholds of the three familiarity tests (module docstring).

    bank: (K, D) float32 training point features.
    surface_threshold, feature_threshold: a point fails a test above its threshold.
    similarity_threshold: a point fails the prototype test below it (normalised similarity).
    shapes, points: training shapes and points the thresholds were set on.
    source: where the training shapes came from.
    """

    bank: Tensor
    surface_threshold: float
    feature_threshold: float
    similarity_threshold: float
    shapes: int
    points: int
    source: str
    quantile: float = CALIBRATION_QUANTILE
    shape: ShapeCalibration | None = None
    """The shape test's bank and threshold (None: no shape test)."""

    def to_record(self) -> dict[str, Any]:
        """A checkpoint-friendly dict (banks as float16), `version` `CALIBRATION_VERSION`."""
        rec: dict[str, Any] = {
            "version": CALIBRATION_VERSION,
            "bank": self.bank.half(),
            "surface_threshold": self.surface_threshold,
            "feature_threshold": self.feature_threshold,
            "similarity_threshold": self.similarity_threshold,
            "shapes": self.shapes,
            "points": self.points,
            "source": self.source,
            "quantile": self.quantile,
        }
        if self.shape is not None:
            rec["shape"] = self.shape.to_record()
        return rec

    @classmethod
    def from_record(cls, rec: Mapping[str, Any]) -> FamiliarityCalibration:
        """The inverse of `to_record` (a version-1 record has no shape test)."""
        shape = rec.get("shape")
        return cls(
            bank=torch.as_tensor(rec["bank"]).float(),
            surface_threshold=float(rec["surface_threshold"]),
            feature_threshold=float(rec["feature_threshold"]),
            similarity_threshold=float(rec["similarity_threshold"]),
            shapes=int(rec["shapes"]),
            points=int(rec["points"]),
            source=str(rec["source"]),
            quantile=float(rec.get("quantile", CALIBRATION_QUANTILE)),
            shape=ShapeCalibration.from_record(shape) if shape else None,
        )


def compute_scores(
    model: Any,
    xyz: Tensor,
    out: Any,
    calibration: FamiliarityCalibration | None,
    global_features: Tensor | None = None,
) -> FamiliarityScores:
    """The statistics of B shapes from the model input xyz (B, N, 3) and its `ModelOutput`;
    `global_features` (B, G): the backbone's global feature of that forward pass
    (`shape_familiarity.capture_global`), for the shape test's `global` block."""
    flat = flat_prototypes(model.prototypes)
    logq = best_log_similarity(model.prototypes, out.log_density, flat).cpu().numpy()
    if calibration is None:
        return FamiliarityScores(None, None, logq)
    neighbours = Neighbours.of(xyz.cpu())
    surface = surface_statistic(xyz.cpu(), neighbours).numpy()
    feature = feature_statistic(xyz.cpu(), out.features.cpu(), calibration.bank, neighbours).numpy()
    scores = FamiliarityScores(surface, feature, logq)
    shape = calibration.shape
    if shape is not None:
        desc = descriptors(out.features, global_features)
        blocks = shape.usable(desc)
        if blocks:
            scores.shape_statistic = shape.statistic(desc)
            scores.shape_share = shape.share(scores.shape_statistic)
            scores.shape = shape_records(shape, scores.shape_statistic, scores.shape_share, blocks)
    return scores


@dataclass
class CalibrationFeatures:
    """What `calibrate` computes from the model's point features alone (its backbone and add-on,
    which a projection does not change): the feature bank (K, D), and for the held-out half its
    chunks' features (b, N, D) and its points' surface and feature statistics. `finish` adds
    the prototype test with the model's current prototypes, so a projection computes this part
    on a thread beside its refit (`xpoint.explain.projection`)."""

    bank: Tensor
    held_features: list[Tensor]
    surface: np.ndarray
    feature: np.ndarray
    held_out: int

    @classmethod
    def compute(
        cls,
        model: Any,
        shapes: np.ndarray,
        batch_size: int = 16,
        features: Callable[[Sequence[int]], Tensor | None] | None = None,
        indices: Sequence[int] | None = None,
    ) -> CalibrationFeatures:
        """The bank from the first half of `shapes` (S, N, 3), the statistics of the second
        (`calibrate` has the arguments)."""
        if shapes.ndim != 3 or shapes.shape[0] < 2:
            raise ValueError(f"calibrate needs at least 2 shapes (S, N, 3), got {shapes.shape}")
        dtype = next(model.parameters()).dtype
        device = next(model.parameters()).device
        model.eval()
        where = np.arange(len(shapes)) if indices is None else np.asarray(indices)
        point_features = getattr(model, "point_features", None)

        def forward(group: slice):
            chunks = max(1, -(-len(shapes[group]) // batch_size))
            for chunk, ids in zip(
                np.array_split(shapes[group], chunks), np.array_split(where[group], chunks)
            ):
                xyz = torch.as_tensor(chunk, dtype=dtype, device=device)
                kept = None
                if features is not None and indices is not None:
                    kept = features(ids.tolist())
                if kept is None:
                    with torch.inference_mode():
                        kept = (
                            point_features(xyz)
                            if point_features is not None
                            else model(xyz).features
                        )
                yield xyz.cpu(), kept

        split = len(shapes) // 2
        bank = torch.cat([f.cpu().float() for _, f in forward(slice(0, split))])
        bank = bank.reshape(-1, bank.shape[-1])
        if bank.shape[0] > MAX_BANK:
            bank = bank[torch.linspace(0, bank.shape[0] - 1, MAX_BANK).long()]
        held, surface, feature = [], [], []
        for xyz, f in forward(slice(split, None)):
            neighbours = Neighbours.of(xyz)
            surface.append(surface_statistic(xyz, neighbours).numpy())
            feature.append(feature_statistic(xyz, f.cpu(), bank, neighbours).numpy())
            held.append(f)
        return cls(
            bank,
            held,
            np.concatenate(surface).ravel(),
            np.concatenate(feature).ravel(),
            len(shapes) - split,
        )

    def finish(self, model: Any, source: str) -> FamiliarityCalibration:
        """The calibration: the prototype test's statistics with `model`'s prototypes as they
        are now, and the three thresholds."""
        flat = flat_prototypes(model.prototypes)
        logqs = []
        for f in self.held_features:
            with torch.inference_mode():
                out = model.from_features(f)
            logqs.append(best_log_similarity(model.prototypes, out.log_density, flat).cpu().numpy())
        logq = np.concatenate(logqs).ravel()
        q = CALIBRATION_QUANTILE
        cal = FamiliarityCalibration(self.bank, math.inf, math.inf, 0.0, self.held_out, 0, source)
        cal.surface_threshold = float(np.quantile(self.surface, 1.0 - q))
        cal.feature_threshold = float(np.quantile(self.feature, 1.0 - q))
        cal.similarity_threshold = (
            float(np.exp(np.quantile(logq, q))) if np.isfinite(logq).any() else 0.0
        )
        cal.points = int(self.surface.size)
        return cal


def calibrate(
    model: Any,
    shapes: np.ndarray,
    source: str,
    batch_size: int = 16,
    features: Callable[[Sequence[int]], Tensor | None] | None = None,
    indices: Sequence[int] | None = None,
) -> FamiliarityCalibration:
    """Calibrate the three tests on training shapes (S, N, 3), unit-sphere normalised model
    inputs: the first half builds the feature bank, the second half sets the thresholds at the
    `CALIBRATION_QUANTILE` of its points. Needs S >= 2.

    `features(chunk_indices)`, with the shapes' dataset `indices`: the backbone features of a
    chunk of them as a forward pass of that chunk gives them, or None (then the chunk runs
    through the model); `KeptFeatures.features_of` when a projection's first pass kept them.
    It is `CalibrationFeatures.compute(...).finish(model, source)`.
    """
    return CalibrationFeatures.compute(model, shapes, batch_size, features, indices).finish(
        model, source
    )


def calibration_shapes(
    dataset: Any, shapes: int = MAX_CALIBRATION_SHAPES
) -> tuple[np.ndarray, list[int]] | None:
    """The model inputs (S, N, 3) and dataset indices of the `shapes` training shapes spread
    evenly over `dataset` that `calibrate_on_dataset` uses, alternately to the bank and to the
    held-out half; None with fewer than 2 shapes."""
    n = len(dataset)
    if n < 2:
        return None
    pick = np.unique(np.linspace(0, n - 1, min(shapes, n)).round().astype(int))
    order = [int(i) for i in list(pick[0::2]) + list(pick[1::2])]
    coords = np.stack([np.asarray(dataset[i]["points"], dtype=np.float32) for i in order])
    return coords, order


def calibrate_on_dataset(
    model: Any,
    dataset: Any,
    shapes: int = MAX_CALIBRATION_SHAPES,
    batch_size: int = 16,
    shape_bank: int = MAX_SHAPE_BANK,
    started: CalibrationFeatures | None = None,
) -> FamiliarityCalibration | None:
    """`calibrate` on `shapes` training shapes spread evenly over `dataset` (the projection set:
    sample dicts whose `points` are model inputs; `calibration_shapes`), alternately to the
    bank and to the held-out half; None with fewer than 2 shapes. A `dataset` with
    `features_of` (a projection's `KeptFeatures`) gives the features of the chunks it kept as a
    forward pass would (the same calibration, without running the backbone on those shapes
    again). `started`: the features part already computed on those shapes with these settings
    (`CalibrationFeatures.compute`; a projection runs it beside its refit).

    The prototypes' own top-k training cases (`recorded_training_shapes`, the fallback) are the
    shapes most like the prototypes, so thresholds set on them are too tight for the rest of the
    training distribution; an even spread over the projection set is not chosen by the model.

    The shape test (`shape_familiarity.calibrate_shapes_on_dataset`) is calibrated on up to
    `shape_bank` shapes spread over `dataset` (0: no shape test); it runs the backbone on the
    turned copies of some of them (`TURNED_SHAPES`) and, unless the dataset kept their
    descriptors (`KeptFeatures.descriptors_of`, a projection's first pass), on the shapes too.
    """
    picked = calibration_shapes(dataset, shapes)
    if picked is None:
        return None
    coords, order = picked
    if started is None:
        started = start_calibration(model, dataset, coords, order, batch_size)
    cal = started.finish(model, f"{len(order)} shapes spread over the projection set")
    if shape_bank > 0:
        cal.shape = calibrate_shapes_on_dataset(model, dataset, batch_size, shape_bank)
    return cal


def start_calibration(
    model: Any, dataset: Any, coords: np.ndarray, order: Sequence[int], batch_size: int = 16
) -> CalibrationFeatures:
    """`CalibrationFeatures.compute` on `calibration_shapes(dataset)` (coords, order), with the
    features `dataset` kept (`features_of`) when it has them."""
    return CalibrationFeatures.compute(
        model,
        coords,
        batch_size,
        features=getattr(dataset, "features_of", None),
        indices=[int(i) for i in order],
    )


def recorded_training_shapes(
    ckpt: Mapping[str, Any], limit: int = MAX_CALIBRATION_SHAPES
) -> tuple[np.ndarray, list[str]]:
    """The distinct training shapes a projected checkpoint records (its prototypes' sources and
    top-k cases), at most `limit`, evenly spread over the sorted shape ids.

    Returns:
        coords (S, N, 3) float32 (S may be 0) and their shape ids.
    """
    found: dict[str, np.ndarray] = {}
    for rec in (ckpt.get("projection") or {}).get("prototypes", []) or []:
        for ex in [rec.get("source") or {}] + list(rec.get("examples") or []):
            sid, coords = ex.get("shape_id"), ex.get("coords")
            if sid is None or coords is None or sid in found:
                continue
            arr = coords.float().numpy() if hasattr(coords, "float") else np.asarray(coords)
            found[str(sid)] = np.asarray(arr, dtype=np.float32)
    ids = sorted(found)
    sizes = {found[i].shape for i in ids}
    if len(sizes) > 1:  # keep the most common point count
        common = max(sizes, key=lambda s: sum(found[i].shape == s for i in ids))
        ids = [i for i in ids if found[i].shape == common]
    if len(ids) > limit:
        pick = np.linspace(0, len(ids) - 1, limit).round().astype(int)
        ids = [ids[i] for i in pick]
    if not ids:
        return np.zeros((0, 0, 3), dtype=np.float32), []
    # interleave so that both halves of `calibrate` see every part of the id range
    ids = ids[0::2] + ids[1::2]
    return np.stack([found[i] for i in ids]), ids


MEASURE = (
    "a point is familiar when (1) the input is a surface there (median over 64 neighbours of "
    "the local surface variation over 16 neighbours <= surface threshold), (2) its backbone "
    "feature is near training features (distance to the 5th nearest of a bank of training "
    "point features, mean over 64 neighbours <= feature threshold) and (3) a non-flat "
    "prototype explains it (best normalised similarity exp(log p - log p_max) over prototypes "
    "with sigma < 0.9 >= similarity threshold); thresholds: the 0.5 % tail of held-out "
    "training points"
)
MEASURE_SHAPE = (
    MEASURE
    + "; and (4) the "
    + SHAPE_MEASURE.format(q=SHAPE_QUANTILE, r=RAMP_START)
    + " (see `shape`)"
)
MEASURE_UNCALIBRATED = (
    "a point is familiar when a non-flat prototype explains it: best normalised similarity "
    "exp(log p - log p_max) over prototypes with sigma < 0.9 >= threshold"
)


def familiar_points(
    scores: FamiliarityScores,
    calibration: FamiliarityCalibration | None,
    ckpt: Mapping[str, Any],
    familiarity: float | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    """Decide familiarity per point from the statistics.

    Args:
        familiarity: overrides the prototype test's similarity threshold.

    Returns:
        familiar (B, N) bool; the failures per test name ("surface", "feature", "prototype",
        and "shape" with a shape calibration: the points the shape test makes unfamiliar),
        (B, N) bool each; and the record: thresholds, their source, the measure (the per-shape
        `shape` records are `scores.shape`).
    """
    if familiarity is not None or calibration is None:
        threshold, source = familiarity_threshold(ckpt, familiarity)
    else:
        threshold, source = calibration.similarity_threshold, "calibration"
    log_t = math.log(threshold) if threshold > 0 else -math.inf
    fails = {"prototype": scores.log_similarity < log_t}
    record: dict[str, Any] = {
        "threshold": float(threshold),
        "threshold_source": source,
        "measure": MEASURE if calibration is not None else MEASURE_UNCALIBRATED,
        "flat_sigma": FLAT_SIGMA,
    }
    if calibration is not None and scores.surface is not None and scores.feature is not None:
        fails["surface"] = scores.surface > calibration.surface_threshold
        fails["feature"] = scores.feature > calibration.feature_threshold
        record["surface_threshold"] = calibration.surface_threshold
        record["feature_threshold"] = calibration.feature_threshold
        record["calibration"] = {
            "source": calibration.source,
            "shapes": calibration.shapes,
            "points": calibration.points,
            "quantile": calibration.quantile,
            "bank_points": int(calibration.bank.shape[0]),
        }
        shape = calibration.shape
        if shape is not None and scores.shape_share is not None:
            fails["shape"] = unfamiliar_by_share(scores.shape_share, scores.feature)
            record["measure"] = MEASURE_SHAPE
            record["shape_threshold"] = shape.threshold
            record["calibration"]["shape"] = {
                "source": shape.source,
                "shapes": shape.shapes,
                "bank_shapes": int(shape.groups.numel()),
                "quantile": shape.quantile,
                "ramp_start": shape.ramp_start,
                "blocks": shape.blocks,
            }
    familiar = ~np.logical_or.reduce(list(fails.values()))
    return familiar, fails, record


_CACHE: weakref.WeakKeyDictionary[Any, FamiliarityCalibration | None] = weakref.WeakKeyDictionary()


def calibration_for(model: Any, ckpt: Mapping[str, Any]) -> FamiliarityCalibration | None:
    """The model's familiarity calibration: stored in the checkpoint, else computed from its
    recorded training shapes (once per model object and process), else None (unprojected).
    A stored version-1 calibration (no shape test) gets its shape test from the recorded
    training shapes the same way (`lazy_shape_calibration`)."""
    projection = ckpt.get("projection") or {}
    stored = projection.get("familiarity_calibration")
    if stored:
        recorded = FamiliarityCalibration.from_record(stored)
        if recorded.shape is None:
            recorded.shape = lazy_shape_calibration(model, ckpt)
        return recorded
    if model in _CACHE:
        return _CACHE[model]
    cache = _disk_cache_path(ckpt)
    cal = _read_disk_cache(cache)
    if cal is None:
        shapes, _ = recorded_training_shapes(ckpt)
        if shapes.shape[0] >= 2:
            logging.getLogger("xpoint").info(
                "calibrating familiarity on %d training shapes (once per model; cached in %s)",
                shapes.shape[0],
                cache.parent if cache is not None else "memory",
            )
            cal = calibrate(model, shapes, "training shapes recorded by the projection")
            cal.shape = lazy_shape_calibration(model, ckpt)
            _write_disk_cache(cache, cal)
    _CACHE[model] = cal
    return cal


_SHAPE_CACHE: weakref.WeakKeyDictionary[Any, ShapeCalibration | None] = weakref.WeakKeyDictionary()


def lazy_shape_calibration(model: Any, ckpt: Mapping[str, Any]) -> ShapeCalibration | None:
    """The shape test calibrated on every distinct training shape the checkpoint records (up to
    `MAX_SHAPE_BANK`), once per model object and process and cached on disk
    (`<cache>/familiarity-shape-v1-<sha256>.pt`); None with fewer than 2 such shapes."""
    if model in _SHAPE_CACHE:
        return _SHAPE_CACHE[model]
    path = _disk_cache_path(ckpt, "familiarity-shape-v1")
    shape: ShapeCalibration | None = None
    if path is not None and path.is_file():
        try:
            shape = ShapeCalibration.from_record(torch.load(path, weights_only=True))
        except Exception:  # a stale or broken cache is recomputed
            shape = None
    if shape is None:
        shapes, _ = recorded_training_shapes(ckpt, MAX_SHAPE_BANK)
        if shapes.shape[0] >= 2:
            logging.getLogger("xpoint").info(
                "calibrating the shape test on %d recorded training shapes (once per model)",
                shapes.shape[0],
            )
            shape = calibrate_shapes(model, shapes, "training shapes recorded by the projection")
            _save(path, shape.to_record(exact=True))
    _SHAPE_CACHE[model] = shape
    return shape


_CACHE_VERSION = 3
"""2: the bank is stored as float32, so a cached calibration gives exactly the results of a
fresh one (version 1 stored `to_record`'s float16 bank: runs after the first differed).
3: with the shape test."""


def _disk_cache_path(ckpt: Mapping[str, Any], stem: str | None = None) -> Any:
    """`<cache>/<stem>-<sha256 of the checkpoint>.pt` (stem `familiarity-v3` by default), or
    None without a file."""
    from pathlib import Path

    from xpoint.runtime import file_sha256

    path = ckpt.get("path")
    if not path or not Path(path).is_file():
        return None
    root = os.environ.get("XPOINT_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "xpoint"
    )
    stem = stem or f"familiarity-v{_CACHE_VERSION}"
    return Path(root) / f"{stem}-{file_sha256(path)}.pt"


def _read_disk_cache(path: Any) -> FamiliarityCalibration | None:
    if path is None or not path.is_file():
        return None
    try:
        return FamiliarityCalibration.from_record(torch.load(path, weights_only=True))
    except Exception:  # a stale or broken cache is recomputed
        return None


def _write_disk_cache(path: Any, cal: FamiliarityCalibration) -> None:
    rec = {**cal.to_record(), "bank": cal.bank.float()}
    if cal.shape is not None:
        rec["shape"] = cal.shape.to_record(exact=True)
    _save(path, rec)


def _save(path: Any, rec: Mapping[str, Any]) -> None:
    """Write a cache file atomically (nothing without a path or on a read-only home)."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        torch.save(dict(rec), tmp)
        os.replace(tmp, path)
    except OSError:  # read-only home: compute again next time
        return


__all__ = [
    "CALIBRATION_QUANTILE",
    "CALIBRATION_VERSION",
    "CalibrationFeatures",
    "lazy_shape_calibration",
    "DEFAULT_FAMILIARITY_THRESHOLD",
    "FLAT_SIGMA",
    "FamiliarityCalibration",
    "FamiliarityScores",
    "Neighbours",
    "best_log_similarity",
    "calibrate",
    "calibrate_on_dataset",
    "calibration_for",
    "calibration_shapes",
    "compute_scores",
    "feature_statistic",
    "kth_bank_distance",
    "familiar_points",
    "flat_prototypes",
    "recorded_training_shapes",
    "start_calibration",
    "surface_statistic",
    "FAMILIARITY_QUANTILE",
    "add_to_histogram",
    "empty_histogram",
    "familiarity_threshold",
    "histogram_record",
]
