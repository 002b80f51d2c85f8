"""Model-level faithfulness: deletion / insertion curves and the suppression test.

**Deletion / insertion** (RISE, adapted to points). For a shape x and an affordance a the model
predicts there, let U = the points predicted as a on the whole shape (multi-class: argmax class a;
multi-label: p_a >= 0.5), used only when |U| >= `min_points` (default 10). The *evidence* for a at
point i is e_i = sum over prototypes j with c(j) = a of act_ij * w_{a,j} (the prototypes' share of
logit a, "contribution"), or max over those j of act_ij ("activation"). U is ordered by evidence,
highest first (ties to the lower index), and, as the reference, in R random orders (seeded).

- deletion, t in {0, 0.1, ..., 0.9}: drop the first floor(t |U|) points of U in that order from
  the shape (they are removed, not moved: the model is re-run on the remaining points, which
  PointNet++ and DGCNN accept for any N above their sampling sizes), and record the mean predicted
  probability of a over the points of U that remain. Points outside U always stay, as context.
- insertion, t in {0.1, ..., 1.0}: start from the shape without U (the baseline: only the
  context points), add the first ceil(t |U|) points of U in that order, re-run, and record the
  mean probability of a over the inserted points.

Curves are averaged over all (shape, affordance) pairs (and per affordance). The **deletion area**
is the mean over t (trapezoid rule, divided by the t span) of random - evidence; the **insertion
area** of evidence - random. Positive = the evidence ranks the points that carry the prediction
first (faithful); 0 = no better than chance; negative = anti-faithful.

**Suppression** (PIPNet3D's suppression test): zero prototype j's head column, w_{:,j} = 0. Since
logits = act @ W^T + b exactly and activations do not depend on the head, the suppressed logits
are logits - act_{:,j} w_{:,j}^T, computed from the cached activations without re-running the
backbone. Report the drop (original - suppressed) of mIoU and mAP over the audit data, and of
aIoU and AP of the prototype's own class (NaN for No Label prototypes).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from xpoint.explain.audit import _model

DELETION_FRACTIONS: tuple[float, ...] = tuple(i / 10 for i in range(10))
"""t of the deletion curve: 0, 0.1, ..., 0.9 of the covered points removed."""
INSERTION_FRACTIONS: tuple[float, ...] = tuple(i / 10 for i in range(1, 11))
"""t of the insertion curve: 0.1, ..., 1.0 of the covered points present."""

Evidence = Literal["contribution", "activation"]


def evidence_scores(
    activations: Tensor,
    weight: Tensor,
    classes: Sequence[int] | np.ndarray,
    affordance: int,
    mode: Evidence = "contribution",
) -> Tensor:
    """Per-point prototype evidence for one affordance.

    Args:
        activations: (..., N, P).
        weight: (C, P) head weights.
        classes: (P,) assigned classes c(j).
        affordance: a.
        mode: "contribution" (sum_{c(j)=a} act_ij w_{a,j}) or "activation" (max_{c(j)=a} act_ij).

    Returns:
        (..., N); zeros when no prototype is assigned to a.
    """
    own = torch.as_tensor(np.asarray(classes) == affordance, device=activations.device)
    if not bool(own.any()):
        return torch.zeros(
            activations.shape[:-1], dtype=activations.dtype, device=activations.device
        )
    act = activations[..., own]
    if mode == "contribution":
        return act @ weight[affordance, own].to(act.dtype)
    if mode == "activation":
        return act.amax(dim=-1)
    raise ValueError(f"evidence must be 'contribution' or 'activation', got {mode!r}")


def _descending(scores: np.ndarray) -> np.ndarray:
    """Indices sorting `scores` from highest to lowest, ties to the lower index."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


def _mean_prob(
    model: Any, batch: Tensor, positions: Sequence[np.ndarray], affordance: int
) -> list[float]:
    """Run `model` on batch (B, n, 3); mean probability of `affordance` at positions[b]."""
    logits, _ = _model.forward(model, batch)
    probs = _model.probabilities(model, logits)[..., affordance].to(torch.float64).cpu().numpy()
    return [float(probs[b, pos].mean()) for b, pos in enumerate(positions)]


def deletion_insertion(
    model: Any,
    points: Tensor,
    covered: np.ndarray,
    evidence: np.ndarray,
    affordance: int,
    rng: np.random.Generator,
    *,
    num_random: int = 1,
    deletion_fractions: Sequence[float] = DELETION_FRACTIONS,
    insertion_fractions: Sequence[float] = INSERTION_FRACTIONS,
    max_batch: int = 32,
) -> dict[str, dict[str, np.ndarray]]:
    """Deletion and insertion curves of one (shape, affordance) pair (module docstring).

    Args:
        model: the model (re-run on every reduced shape).
        points: (N, 3) the shape, on the model's device.
        covered: (N,) bool, U: the points predicted as `affordance` on the whole shape.
        evidence: (N,) prototype evidence for `affordance` per point.
        affordance: a.
        rng: draws the random orders.
        num_random: R, random orders averaged into the reference curve.
        deletion_fractions, insertion_fractions: the t grids.
        max_batch: most reduced shapes per forward pass (shapes of equal size share one).

    Returns:
        {"deletion": {"evidence": (T,), "random": (T,)}, "insertion": {...}} mean probabilities.
    """
    covered = np.asarray(covered, dtype=bool)
    u = np.nonzero(covered)[0]
    if u.size == 0:
        raise ValueError("no covered points: nothing to delete")
    n = covered.shape[0]
    orders = [u[_descending(np.asarray(evidence)[u])]]
    orders += [u[rng.permutation(u.size)] for _ in range(num_random)]
    context = np.nonzero(~covered)[0]
    grids = {"deletion": list(deletion_fractions), "insertion": list(insertion_fractions)}
    curves = {kind: np.zeros((len(orders), len(grid))) for kind, grid in grids.items()}
    # every reduced shape: (kind, t index, order index, kept points, tracked points)
    jobs: dict[int, list[tuple[str, int, int, np.ndarray, np.ndarray]]] = {}
    for kind, grid in grids.items():
        for ti, t in enumerate(grid):
            for oi, order in enumerate(orders):
                if kind == "deletion":
                    cut = int(math.floor(t * u.size + 1e-9))
                    keep = np.ones(n, dtype=bool)
                    keep[order[:cut]] = False
                    tracked = order[cut:]
                else:
                    cut = max(1, int(math.ceil(t * u.size - 1e-9)))
                    keep = np.zeros(n, dtype=bool)
                    keep[context] = True
                    keep[order[:cut]] = True
                    tracked = order[:cut]
                jobs.setdefault(int(keep.sum()), []).append((kind, ti, oi, keep, tracked))
    # shapes of equal size run as one batch (deletion at t and insertion at 1 - t keep as many
    # points, so the default grids need 10 forward passes per pair, not 20)
    for group in jobs.values():
        for start in range(0, len(group), max_batch):
            chunk = group[start : start + max_batch]
            batch, positions = [], []
            for _, _, _, keep, tracked in chunk:
                kept = np.nonzero(keep)[0]  # original order of the kept points
                position = np.cumsum(keep) - 1  # original index -> row in the reduced shape
                batch.append(points[torch.as_tensor(kept, device=points.device)])
                positions.append(position[tracked])
            means = _mean_prob(model, torch.stack(batch), positions, affordance)
            for (kind, ti, oi, _, _), value in zip(chunk, means):
                curves[kind][oi, ti] = value
    return {kind: {"evidence": c[0], "random": c[1:].mean(axis=0)} for kind, c in curves.items()}


def curve_area(fractions: Sequence[float], difference: np.ndarray) -> float:
    """Mean height of a curve over its t span (trapezoid rule / span); NaN for empty curves."""
    x = np.asarray(fractions, dtype=np.float64)
    y = np.asarray(difference, dtype=np.float64)
    if y.size == 0 or not np.isfinite(y).all():
        return float("nan")
    if x.size == 1:
        return float(y[0])
    area = float(((y[1:] + y[:-1]) * np.diff(x)).sum() / 2.0)
    return area / float(x[-1] - x[0])


def summarise_curves(
    curves: Sequence[dict[str, dict[str, np.ndarray]]],
    deletion_fractions: Sequence[float] = DELETION_FRACTIONS,
    insertion_fractions: Sequence[float] = INSERTION_FRACTIONS,
) -> dict[str, Any]:
    """Average curves of several (shape, affordance) pairs and their areas.

    Returns:
        {"pairs": n, "deletion": {"fractions", "evidence", "random", "area"},
        "insertion": {...}}; curves as lists, areas NaN when `curves` is empty.
    """
    out: dict[str, Any] = {"pairs": len(curves)}
    for kind, fractions, sign in (
        ("deletion", deletion_fractions, -1.0),
        ("insertion", insertion_fractions, 1.0),
    ):
        if curves:
            ev = np.mean([c[kind]["evidence"] for c in curves], axis=0)
            rnd = np.mean([c[kind]["random"] for c in curves], axis=0)
            area = curve_area(fractions, sign * (ev - rnd))
        else:
            ev = rnd = np.full(len(fractions), np.nan)
            area = float("nan")
        out[kind] = {
            "fractions": list(map(float, fractions)),
            "evidence": ev.tolist(),
            "random": rnd.tolist(),
            "area": area,
        }
    return out


def suppression_drops(
    activations: Tensor,
    logits: Tensor,
    weight: Tensor,
    labels: Tensor,
    classes: Sequence[int] | np.ndarray,
    probabilities: Callable[[Tensor], Tensor],
    metrics: Callable[[np.ndarray, np.ndarray], dict[str, Any]] | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Metric drop when each prototype's head column is zeroed (module docstring).

    Args:
        activations: (S, N, P) cached activations of the audit data.
        logits: (S, N, C) the model's logits on the same points.
        weight: (C, P) head weights.
        labels: (S, N, 18) ground truth.
        classes: (P,) assigned classes c(j).
        probabilities: logits (..., C) -> affordance probabilities (..., 18).
        metrics: (scores, targets) -> {"mIoU", "mAP", "per_class": {name: {"aIoU", "AP"}}}
            (default `xpoint.metrics.affordancenet_metrics`).
        workers: prototypes evaluated at once, in threads (NumPy's sorts and the torch ops
            release the GIL); each prototype's numbers do not depend on it.

    Returns:
        {"base": {"mIoU", "mAP"}, "drop_mIoU", "drop_mAP", "drop_class_aIoU", "drop_class_AP":
        (P,) arrays}.
    """
    from xpoint.metrics import affordancenet_metrics

    measure = metrics if metrics is not None else affordancenet_metrics
    from xpoint.affordances import AFFORDANCES

    targets = labels.detach().cpu().numpy()
    weight = weight.to(logits.dtype).to(logits.device)

    def evaluate(lg: Tensor) -> dict[str, Any]:
        with torch.no_grad():
            scores = probabilities(lg).detach().cpu().numpy()
        return measure(scores, targets)

    base = evaluate(logits)
    p = activations.shape[-1]
    drops = {
        key: np.full(p, np.nan)
        for key in ("drop_mIoU", "drop_mAP", "drop_class_aIoU", "drop_class_AP")
    }

    def suppressed(j: int) -> dict[str, Any]:
        return evaluate(logits - activations[..., j, None].to(logits.dtype) * weight[:, j])

    if workers > 1 and p > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(int(workers), p)) as pool:
            results = list(pool.map(suppressed, range(p)))
    else:
        results = [suppressed(j) for j in range(p)]
    for j, result in enumerate(results):
        drops["drop_mIoU"][j] = base["mIoU"] - result["mIoU"]
        drops["drop_mAP"][j] = base["mAP"] - result["mAP"]
        c = int(classes[j])
        if c < len(AFFORDANCES):
            name = AFFORDANCES[c]
            drops["drop_class_aIoU"][j] = (
                base["per_class"][name]["aIoU"] - result["per_class"][name]["aIoU"]
            )
            drops["drop_class_AP"][j] = (
                base["per_class"][name]["AP"] - result["per_class"][name]["AP"]
            )
    return {"base": {"mIoU": float(base["mIoU"]), "mAP": float(base["mAP"])}, **drops}
