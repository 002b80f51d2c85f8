"""Shape-level familiarity: is the shape *as a whole* like some training shape?

The per-point tests of `xpoint.explain.familiarity` cannot see a shape whose every patch looks
like a patch of some training object (a sphere, a bunny, a human): each point passes. This test
compares the whole shape with the training shapes:

* **descriptor** (`descriptors`): blocks pooled over the shape's model points, each
  standardised by the bank's per-dimension mean and standard deviation:
  `feature max` = the max over points of the backbone point features (B, D), and, for a
  PointNet++ backbone, `global` = the output of its global abstraction `backbone.sa3` (B, G),
  captured during the forward pass (`capture_global`).
* **statistic** (`shape_statistic`): per block, the Euclidean distance of the standardised
  block to its `SHAPE_K`-th nearest bank shape divided by the block's `scale` (the 99 % quantile
  of that distance over held-out bank shapes), then the mean over blocks.
* **bank and threshold** (`calibrate_shapes`): the bank is up to `MAX_SHAPE_BANK` training
  shapes of the projection set, each as it is, and `TURNED_SHAPES` of them (spread over the
  bank) also turned by `YAW_COPIES` random yaws about +y (training augments by yaw, and real
  objects come at any yaw). Each bank shape is held out in turn (with its own copies) to give
  the held-out statistics; `threshold` is their 1 - `SHAPE_QUANTILE` quantile. In a projection
  the shapes as they are cost nothing: their descriptors come from its first pass
  (`watch_descriptors`, `KeptFeatures.descriptors_of`); only the turned copies run the model.
* **decision** (`shape_share`): at or above the threshold the shape fails and every point counts
  unfamiliar; from `RAMP_START` x threshold up to it, a linearly growing share of the points
  does (those whose per-point feature statistic is largest: the least familiar first), so the
  unfamiliar fraction grows with the distance from the training shapes instead of jumping.

`SHAPE_QUANTILE`, `RAMP_START`, the blocks, `SHAPE_K` and `TURNED_SHAPES` were chosen on the
development set of `studies/ood_devset.py` (held-out training shapes, perturbed copies, fresh
synthetic shapes against procedural non-objects); nothing was tuned on real objects.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

SHAPE_QUANTILE = 0.005
"""The share of held-out training shapes the shape test is calibrated to fail."""
RAMP_START = 0.8
"""From this multiple of the threshold up to it, a growing share of the points is unfamiliar."""
SHAPE_K = 1
"""The statistic's distance is to the SHAPE_K-th nearest bank shape."""
MAX_SHAPE_BANK = 1024
"""Training shapes in the bank (each with `YAW_COPIES` turned copies)."""
YAW_COPIES = 1
"""Copies of every turned bank shape turned by a random yaw about +y."""
TURNED_SHAPES: int | None = 512
"""Bank shapes (spread over the bank) that get the `YAW_COPIES` turned copies (None: all).
On the development set (713 projection-set shapes, two yaw seeds) 512 and 384 kept the AUROC
and the ID mean within 0.005 of turning all, 256 and fewer raised the ID mean by 0.01 and more;
512 is half of a full 1024-shape bank, near the 54 % (384 of 713) that still held."""
BLOCK_SCALE_QUANTILE = 0.99
"""A block's distances are divided by this quantile of its held-out distances."""
GLOBAL_MODULE = "sa3"
"""The backbone child whose output is the `global` block (PointNet++'s global abstraction)."""
SHAPE_MEASURE = (
    "shape test: the mean over descriptor blocks (max over points of the backbone features; the "
    "backbone's global feature where it has one), each standardised, of the distance to the "
    "nearest training shape (as it is or turned about +y) divided by the block's held-out 99 % "
    "distance; at or above the threshold (the {q:g} tail of held-out training shapes) every "
    "point is unfamiliar, from {r:g} x the threshold a growing share is (least familiar first)"
)


@contextlib.contextmanager
def capture_global(model: Any) -> Iterator[dict[str, Tensor]]:
    """While active, every forward pass of `model` in this thread leaves its backbone's global
    feature in the yielded dict under "global" ((B, G) float), when the backbone has a
    `GLOBAL_MODULE` child; else the dict stays empty."""
    found: dict[str, Tensor] = {}
    module = getattr(getattr(model, "backbone", None), GLOBAL_MODULE, None)
    if not isinstance(module, torch.nn.Module):
        yield found
        return
    owner = threading.get_ident()  # only this thread's passes: another may run the model too

    def hook(_mod: Any, _inputs: Any, output: Any) -> None:
        if threading.get_ident() != owner:
            return
        out = output[0] if isinstance(output, (tuple, list)) else output
        found["global"] = out.detach().reshape(out.shape[0], -1)

    handle = module.register_forward_hook(hook)
    try:
        yield found
    finally:
        handle.remove()


@contextlib.contextmanager
def watch_descriptors(model: Any) -> Iterator[Callable[[Tensor], dict[str, Tensor]]]:
    """While active, a function of the features (B, N, D) of `model`'s last forward pass ->
    that batch's raw descriptor blocks (`descriptors`, with the global feature the pass left):
    `KeptFeatures(..., watch=watch_descriptors)` keeps them in a projection's first pass."""
    with capture_global(model) as cap:
        yield lambda features: descriptors(features, cap.get("global"))


def descriptors(features: Tensor, global_features: Tensor | None = None) -> dict[str, Tensor]:
    """The raw descriptor blocks of B shapes: features (B, N, D) -> {"feature max": (B, D),
    "global": (B, G) when given}, float32 on the CPU."""
    out = {"feature max": features.detach().float().amax(dim=1).cpu()}
    if global_features is not None:
        out["global"] = global_features.detach().float().reshape(features.shape[0], -1).cpu()
    return out


def _kth_distance(query: Tensor, bank: Tensor, k: int, exclude: Tensor | None = None) -> Tensor:
    """(Q,) distance of each query row (Q, d) to its k-th nearest bank row (S, d), float64;
    `exclude` (Q, S) bool masks bank rows out (a held-out shape's own copies)."""
    d = torch.cdist(query.double(), bank.double())
    if exclude is not None:
        d = d.masked_fill(exclude, math.inf)
    k = min(k, bank.shape[0])
    return d.topk(k, dim=-1, largest=False).values[:, -1]


@dataclass
class ShapeCalibration:
    """The bank and threshold of the shape test (module docstring).

    bank: block -> (S, d) float32 raw descriptors of the bank shapes; mean, std: block -> (d,)
    their standardisation; scale: block -> its held-out distance quantile; groups: (S,) int64
    the training shape each bank row came from (copies share it); threshold: the statistic at
    which a shape fails; shapes: distinct training shapes; source: where they came from.
    """

    bank: dict[str, Tensor]
    mean: dict[str, Tensor]
    std: dict[str, Tensor]
    scale: dict[str, float]
    groups: Tensor
    threshold: float
    shapes: int
    source: str
    quantile: float = SHAPE_QUANTILE
    ramp_start: float = RAMP_START
    k: int = SHAPE_K
    held_out: list[float] = field(default_factory=list)
    """Held-out statistics' 0.5, 0.9, 0.99 quantiles (for the record)."""
    turned: int | None = None
    """Bank shapes with turned copies (None: not known; the bank rows beyond `shapes` are the
    copies, `groups` says whose)."""

    @property
    def blocks(self) -> list[str]:
        return sorted(self.bank)

    def to_record(self, exact: bool = False) -> dict[str, Any]:
        """A checkpoint-friendly dict: the bank standardised, as float16 (`exact`: raw float32,
        for caches that must give exactly a fresh calibration's results)."""
        bank = {
            b: self.bank[b].float() if exact else self._standard(b, self.bank[b]).half()
            for b in self.blocks
        }
        return {
            "blocks": self.blocks,
            "bank": bank,
            "bank_standardised": not exact,
            "mean": {b: self.mean[b].float() for b in self.blocks},
            "std": {b: self.std[b].float() for b in self.blocks},
            "scale": {b: float(self.scale[b]) for b in self.blocks},
            "groups": self.groups.to(torch.int32),
            "threshold": float(self.threshold),
            "shapes": int(self.shapes),
            "source": self.source,
            "quantile": float(self.quantile),
            "ramp_start": float(self.ramp_start),
            "k": int(self.k),
            "held_out": [float(v) for v in self.held_out],
            **({} if self.turned is None else {"turned": int(self.turned)}),
        }

    @classmethod
    def from_record(cls, rec: Mapping[str, Any]) -> ShapeCalibration:
        """The inverse of `to_record`."""
        blocks = list(rec["blocks"])
        mean = {b: torch.as_tensor(rec["mean"][b]).float() for b in blocks}
        std = {b: torch.as_tensor(rec["std"][b]).float() for b in blocks}
        bank = {b: torch.as_tensor(rec["bank"][b]).float() for b in blocks}
        if rec.get("bank_standardised", False):
            bank = {b: bank[b] * std[b] + mean[b] for b in blocks}
        return cls(
            bank=bank,
            mean=mean,
            std=std,
            scale={b: float(rec["scale"][b]) for b in blocks},
            groups=torch.as_tensor(rec["groups"]).long(),
            threshold=float(rec["threshold"]),
            shapes=int(rec["shapes"]),
            source=str(rec["source"]),
            quantile=float(rec.get("quantile", SHAPE_QUANTILE)),
            ramp_start=float(rec.get("ramp_start", RAMP_START)),
            k=int(rec.get("k", SHAPE_K)),
            held_out=[float(v) for v in rec.get("held_out", [])],
            turned=None if rec.get("turned") is None else int(rec["turned"]),
        )

    def usable(self, desc: Mapping[str, Tensor]) -> list[str]:
        """The calibrated blocks `desc` has (a global feature missing: the others)."""
        return [b for b in self.blocks if b in desc and desc[b].shape[1] == self.bank[b].shape[1]]

    def _standard(self, block: str, x: Tensor) -> Tensor:
        return (x.float() - self.mean[block]) / self.std[block]

    def statistic(self, desc: Mapping[str, Tensor]) -> np.ndarray:
        """(B,) the shape statistic of B shapes' raw descriptor blocks (`descriptors`)."""
        blocks = self.usable(desc)
        if not blocks:
            raise ValueError(f"no calibrated descriptor block among {sorted(desc)}")
        parts = [
            _kth_distance(self._standard(b, desc[b]), self._standard(b, self.bank[b]), self.k)
            / self.scale[b]
            for b in blocks
        ]
        return torch.stack(parts).mean(0).numpy()

    def share(self, statistic: np.ndarray) -> np.ndarray:
        """(B,) the share of each shape's points the shape test makes unfamiliar, in [0, 1]."""
        start = self.ramp_start * self.threshold
        ramp = (np.asarray(statistic, np.float64) - start) / max(self.threshold - start, 1e-12)
        return np.where(statistic >= self.threshold, 1.0, np.clip(ramp, 0.0, 1.0))


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _unit_sphere(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    return centred / max(float(np.linalg.norm(centred, axis=1).max()), 1e-12)


def turned_rows(shapes: int, turned: int | None = None) -> np.ndarray:
    """The indices of the bank shapes (of `shapes`) that get turned copies: at most `turned`
    (None: all) spread evenly over them (`spread`)."""
    return np.arange(shapes) if turned is None else spread(shapes, max(int(turned), 0))


def bank_inputs(
    shapes: np.ndarray, seed: int = 0, turned: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The bank's model inputs from training shapes (S, N, 3): each as it is, then
    `YAW_COPIES` copies of the `turned_rows(S, turned)` shapes (T of them; all by default)
    turned by a random yaw (unit-sphere normalised again). A shape's yaws are the same
    whatever `turned` (every shape's angles are drawn, in order).

    Returns:
        inputs (S + T * YAW_COPIES, N, 3) float32 and groups (S + T * YAW_COPIES,) int64.
    """
    rows = turned_rows(len(shapes), turned)
    out = [np.asarray(shapes, np.float32)]
    for angles in _yaw_angles(len(shapes), seed):
        turned_copies = [_turned_copy(shapes[i], angles[i]) for i in rows]
        out.append(np.asarray(turned_copies, np.float32).reshape((len(rows), *shapes.shape[1:])))
    return np.concatenate(out), _groups(len(shapes), rows)


def _turned_copy(points: np.ndarray, angle: float) -> np.ndarray:
    """One bank shape (N, 3) turned by `angle` about +y, unit-sphere normalised again."""
    return _unit_sphere(points @ _yaw(angle).T)


def _yaw_angles(shapes: int, seed: int) -> list[list[float]]:
    """Per copy (`YAW_COPIES`) the yaw of every bank shape, drawn in order from `seed`."""
    rng = np.random.default_rng(seed)
    return [[rng.uniform(0, 2 * math.pi) for _ in range(shapes)] for _ in range(YAW_COPIES)]


def _groups(shapes: int, rows: np.ndarray) -> np.ndarray:
    """The bank row -> training shape map of `bank_inputs`: the shapes, then the copies."""
    return np.concatenate([np.arange(shapes)] + [rows] * YAW_COPIES)


class TurnedCopies:
    """The shape test's turned copies run through the model during a projection's first pass,
    in the time that pass waits for its reader (`xpoint.models.push.SideWork`).

    The bank's shapes are the ones `calibrate_shapes_on_dataset` picks (`spread(n, count)`);
    their model inputs are kept as the pass reads them, and each chunk of `batch_size` copies
    (the chunks `calibrate_shapes` runs, in its order, with the same yaws) runs once its shapes
    were read. The descriptors are those `calibrate_shapes` computes itself, bit for bit
    (tested), so the calibration only skips work done already: reading the bank again and the
    copies' forward passes."""

    def __init__(
        self,
        n: int,
        batch_size: int = 16,
        count: int = MAX_SHAPE_BANK,
        turned: int | None = TURNED_SHAPES,
        seed: int = 0,
    ) -> None:
        self._key = (int(n), int(batch_size), int(count), turned, int(seed))
        self.pick = spread(n, count)
        self._where = {int(i): r for r, i in enumerate(self.pick.tolist())}
        self.rows = turned_rows(len(self.pick), turned)
        self._angles = _yaw_angles(len(self.pick), seed)
        order = [(c, int(r)) for c in range(YAW_COPIES) for r in self.rows.tolist()]
        self._chunks = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        self._points: dict[int, np.ndarray] = {}
        self._done: list[dict[str, Tensor]] = []

    def offer(self, index: Tensor, points: Tensor) -> None:
        """Keep the model inputs (B, N, 3) of the bank shapes among dataset indices (B,)."""
        for r, i in enumerate(index.tolist()):
            at = self._where.get(int(i))
            if at is not None:
                self._points[at] = points[r].detach().cpu().numpy().astype(np.float32, copy=True)

    def step(self, model: Any) -> bool:
        """Run the next chunk of copies when its shapes were read; False otherwise."""
        k = len(self._done)
        if k >= len(self._chunks) or any(r not in self._points for _, r in self._chunks[k]):
            return False
        chunk = self._chunks[k]
        inputs = np.asarray(
            [_turned_copy(self._points[r], self._angles[c][r]) for c, r in chunk], np.float32
        )
        self._done.append(shape_descriptors(model, inputs, batch_size=len(chunk)))
        return True

    def matches(
        self, n: int, batch_size: int, count: int, turned: int | None, seed: int = 0
    ) -> bool:
        """Whether these are the copies `calibrate_shapes_on_dataset` would run with these
        settings (the same bank, chunks and yaws)."""
        return self._key == (int(n), int(batch_size), int(count), turned, int(seed))

    def complete(self) -> bool:
        """Whether every bank shape was read (a whole first pass on one process)."""
        return len(self._points) == len(self.pick)

    def shapes(self) -> np.ndarray:
        """(S, N, 3) the bank shapes' model inputs, in bank order (after `complete()`)."""
        return np.stack([self._points[r] for r in range(len(self.pick))])

    def copies(self, model: Any) -> dict[str, Tensor] | None:
        """{block: (T * YAW_COPIES, d)} the copies' raw descriptors, the chunks not run yet run
        now; None without copies or before `complete()`. Only the backbone and add-on run
        (`shape_descriptors`), so a projection runs the rest on a thread beside its refit."""
        while self.step(model):
            pass
        if not self._chunks or len(self._done) < len(self._chunks):
            return None
        return {b: torch.cat([d[b] for d in self._done]) for b in self._done[0]}


def shape_descriptors(model: Any, inputs: np.ndarray, batch_size: int = 16) -> dict[str, Tensor]:
    """The raw descriptor blocks of model inputs (S, N, 3), one forward pass per chunk."""
    dtype = next(model.parameters()).dtype
    device = next(model.parameters()).device
    parts: dict[str, list[Tensor]] = {}
    features = getattr(model, "point_features", None)  # the backbone and add-on, no head
    for start in range(0, len(inputs), batch_size):
        x = torch.as_tensor(inputs[start : start + batch_size], dtype=dtype, device=device)
        with torch.inference_mode(), capture_global(model) as cap:
            feats = features(x) if features is not None else model(x).features
        for b, v in descriptors(feats, cap.get("global")).items():
            parts.setdefault(b, []).append(v)
    return {b: torch.cat(v) for b, v in parts.items()}


def calibrate_shapes(
    model: Any,
    shapes: np.ndarray,
    source: str,
    batch_size: int = 16,
    seed: int = 0,
    describe: Callable[[Any, np.ndarray], dict[str, Tensor]] | None = None,
    turned: int | None = TURNED_SHAPES,
    kept: Mapping[str, Tensor] | None = None,
    copies: Mapping[str, Tensor] | None = None,
) -> ShapeCalibration:
    """Calibrate the shape test on training shapes (S, N, 3), unit-sphere normalised model
    inputs, S >= 2 (module docstring). `describe(model, inputs)`: `shape_descriptors` unless
    given (tests). `turned`: how many of the shapes get turned copies (`bank_inputs`;
    `TURNED_SHAPES` by default, None: all). `kept`: the raw descriptor blocks (S, d) of the
    shapes as they are, from a forward pass that already ran on them (a projection's first
    pass, `KeptFeatures.descriptors_of`): then only the turned copies run through the model.
    `copies`: the turned copies' raw descriptor blocks, run already (`TurnedCopies`, with
    `kept`): then nothing runs through the model."""
    if shapes.ndim != 3 or shapes.shape[0] < 2:
        raise ValueError(f"calibrate_shapes needs at least 2 shapes (S, N, 3), got {shapes.shape}")
    model.eval()
    run = describe or (lambda m, x: shape_descriptors(m, x, batch_size))
    s = len(shapes)
    if kept is not None and any(v.shape[0] != s for v in kept.values()):
        raise ValueError("calibrate_shapes: kept descriptors must have one row per shape")
    if copies is not None and kept is not None and set(copies) == set(kept):
        inputs = np.asarray(shapes, np.float32)  # the copies ran already: only the groups
        groups_np = _groups(s, turned_rows(s, turned))
    else:
        inputs, groups_np = bank_inputs(shapes, seed, turned)
        copies = None
    # the shapes and the copies run as two sequences of chunks: a projection's first pass in
    # batches of `batch_size` gives the shapes' descriptors bit for bit (the same batches)
    plain = kept if kept is not None else run(model, inputs[:s])
    if copies is None and len(inputs) > s:
        copies = run(model, inputs[s:])
    if copies is not None and set(copies) != set(plain):  # kept with other blocks: run them
        plain = run(model, inputs[:s])
    desc = {
        b: v.float().cpu() if copies is None else torch.cat([v.float().cpu(), copies[b]])
        for b, v in plain.items()
    }
    groups = torch.as_tensor(groups_np)
    same = groups[:, None] == groups[None, :]
    mean = {b: v.mean(0) for b, v in desc.items()}
    std = {b: v.std(0).clamp_min(1e-6) for b, v in desc.items()}
    held: dict[str, Tensor] = {}
    for b, v in desc.items():
        z = (v - mean[b]) / std[b]
        held[b] = _kth_distance(z, z, SHAPE_K, exclude=same)
    scale = {b: max(float(torch.quantile(h, BLOCK_SCALE_QUANTILE)), 1e-12) for b, h in held.items()}
    stat = torch.stack([held[b] / scale[b] for b in sorted(desc)]).mean(0).numpy()
    return ShapeCalibration(
        bank={b: v.float() for b, v in desc.items()},
        mean=mean,
        std=std,
        scale=scale,
        groups=groups,
        threshold=float(np.quantile(stat, 1.0 - SHAPE_QUANTILE)),
        shapes=int(shapes.shape[0]),
        source=source,
        held_out=[float(v) for v in np.quantile(stat, [0.5, 0.9, 0.99])],
        turned=int((len(groups_np) - len(shapes)) // max(YAW_COPIES, 1)),
    )


def spread(n: int, count: int = MAX_SHAPE_BANK) -> np.ndarray:
    """At most `count` indices spread evenly over range(n)."""
    return np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))


def calibrate_shapes_on_dataset(
    model: Any,
    dataset: Any,
    batch_size: int = 16,
    count: int = MAX_SHAPE_BANK,
    turned: int | None = TURNED_SHAPES,
) -> ShapeCalibration | None:
    """`calibrate_shapes` on up to `count` shapes spread evenly over `dataset` (the projection
    set: sample dicts whose `points` are model inputs), `turned` of them with turned copies;
    None with fewer than 2. A `dataset` with `descriptors_of` (a projection's `KeptFeatures`,
    its first pass run under `watch_descriptors`) gives the descriptors of the shapes as they
    are, so only the turned copies run through the model: the same calibration, bit for bit
    when the first pass ran the same batches (`count` >= len(dataset), the same `batch_size`,
    one process), else up to the float rounding of other batch compositions."""
    n = len(dataset)
    if n < 2:
        return None
    pick = spread(n, count)
    of = getattr(dataset, "descriptors_of", None)
    kept = of([int(i) for i in pick]) if of is not None else None
    side = getattr(dataset, "side", None)
    copies = None
    if (
        isinstance(side, TurnedCopies)
        and side.matches(n, batch_size, count, turned)
        and side.complete()
        and kept is not None
    ):  # the first pass read the bank and ran (most of) the copies
        coords = side.shapes()
        copies = side.copies(model)
    else:
        coords = np.stack([np.asarray(dataset[int(i)]["points"], dtype=np.float32) for i in pick])
    return calibrate_shapes(
        model,
        coords,
        f"{len(pick)} shapes spread over the projection set",
        batch_size,
        turned=turned,
        kept=kept,
        copies=copies,
    )


def unfamiliar_by_share(share: np.ndarray, order_key: np.ndarray) -> np.ndarray:
    """(B, N) bool: per shape, the ceil(share x N) points with the largest `order_key` (B, N)
    (ties by index); all points at share 1, none at 0."""
    b, n = order_key.shape
    count = np.ceil(np.clip(share, 0.0, 1.0) * n - 1e-9).astype(int)
    ranks = np.argsort(np.argsort(-np.nan_to_num(order_key, nan=np.inf), axis=1, kind="stable"))
    return ranks < count[:, None]


def shape_records(
    cal: ShapeCalibration, statistic: np.ndarray, share: np.ndarray, blocks: Sequence[str]
) -> list[dict[str, Any]]:
    """Per shape, the JSON `familiarity.shape` record."""
    return [
        {
            "statistic": float(s),
            "threshold": float(cal.threshold),
            "ramp_start": float(cal.ramp_start * cal.threshold),
            "share": float(u),
            "failed": bool(s >= cal.threshold),
            "blocks": list(blocks),
        }
        for s, u in zip(statistic, share)
    ]


__all__ = [
    "MAX_SHAPE_BANK",
    "RAMP_START",
    "SHAPE_K",
    "SHAPE_MEASURE",
    "SHAPE_QUANTILE",
    "ShapeCalibration",
    "TURNED_SHAPES",
    "TurnedCopies",
    "YAW_COPIES",
    "bank_inputs",
    "calibrate_shapes",
    "calibrate_shapes_on_dataset",
    "capture_global",
    "descriptors",
    "shape_descriptors",
    "shape_records",
    "spread",
    "turned_rows",
    "unfamiliar_by_share",
    "watch_descriptors",
]
