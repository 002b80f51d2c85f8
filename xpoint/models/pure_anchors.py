"""Pure anchors for a push: each class's anchors on the training points whose neighbourhoods
are most its own.

    sample = PuritySample.for_dataset(len(dataset), num_points=N)
    sample.add(shape_index, features, labels, task)          # per batch, in dataset order
    features, regions, shape = sample.tensors()
    rows, scores = pure_anchors(bank.of_class(c), features, regions[..., c], shape, count,
                                taken=anchors_of_other_classes)   # per class

A prototype explains by its support: in each shape, the points it activates most. With mu = 1
(the push's `keep` refit and the cap refit) the activation rises with the cosine to the anchor,
so the support of anchor a in shape x is the `ceil(5 % N)` points of x nearest a, and its purity
(`xpoint.health`, `xpoint.explain.audit.purity`) is the share of those points that carry the
prototype's class, averaged over the `PURITY_SHAPES` shapes where a's peak is highest. The
nearest-point push picks the class point nearest the trained anchor, whatever its
neighbourhood; here each candidate of the class bank (`xpoint.models.class_kmeans.ClassBank`) is
scored by exactly that purity on a sample of whole training shapes (leaving the candidate's own
shape out, which would otherwise count its own neighbourhood), and the class's anchors are the
highest-scoring candidates that keep cosine <= `DISTINCT_COSINE` to each other and to the
anchors other classes hold (ties: where the model is surest of the class, then bank order).

Scoring is O(M S N D) for M candidates over S sample shapes of N points: the sample keeps at
most `SAMPLE_POINTS` points in all (spread over the set), the candidates at most
`MAX_CANDIDATES` per class (the most confident ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from xpoint.health import PURITY_SHAPES, SUPPORT_FRACTION
from xpoint.models.class_kmeans import DISTINCT_COSINE, ClassBank

SAMPLE_POINTS = 1 << 17
"""Points of whole training shapes kept for scoring (256 shapes of 512 points, 64 of 2048)."""
MAX_CANDIDATES = 1024
"""Candidates scored per class: the bank's most confident points."""
CHUNK = 128
"""Candidates scored at once (memory S N CHUNK floats)."""
OBJECTIVE = "purity"
"""What ranks the candidates: `purity`, or `purity+consistency` (their sum)."""


@dataclass
class PuritySample:
    """Whole training shapes: unit features (S, N, D), each point's regions (S, N, C) bool and
    each shape's dataset index (S,). Region c of a point: its multi-class target is c
    (multi-class models), or its score of affordance c is >= 0.5 (multi-label)."""

    stride: int
    limit: int
    _parts: list[tuple[Tensor, Tensor, Tensor]] = field(default_factory=list)

    @classmethod
    def for_dataset(cls, shapes: int, num_points: int, max_points: int = SAMPLE_POINTS):
        """Keep every `stride`-th shape, at most `max_points // num_points` shapes (>= 1)."""
        limit = max(1, max_points // max(1, num_points))
        return cls(max(1, math.ceil(shapes / limit)), limit)

    def add(self, shape_index: Tensor, features: Tensor, labels: Tensor, task: str) -> None:
        """One batch: shape_index (B,), features (B, N, D), labels (B, N, 18) soft scores."""
        from xpoint.data.transforms import multiclass_targets

        take = [b for b in range(len(shape_index)) if int(shape_index[b]) % self.stride == 0]
        if not take or self.count >= self.limit:
            return
        take = take[: self.limit - self.count]
        rows = torch.tensor(take, device=features.device)
        unit = torch.nn.functional.normalize(features[rows].float(), dim=-1)
        lab = labels[rows]
        if task == "multiclass":
            target = multiclass_targets(lab)
            regions = target.unsqueeze(-1) == torch.arange(lab.shape[-1] + 1, device=lab.device)
        else:
            regions = lab >= 0.5
        self._parts.append((unit, regions, shape_index[rows].to(unit.device)))

    @property
    def count(self) -> int:
        return sum(len(p[2]) for p in self._parts)

    def all_gather_merge(self) -> None:
        """Under torchrun: every rank's shapes on every rank, in shape order (a no-op in one
        process)."""
        from xpoint.distributed import all_gather_objects, context

        ctx = context()
        if not ctx.enabled or ctx.world_size == 1:
            return
        device = self._parts[0][0].device if self._parts else torch.device("cpu")
        rows = [tuple(t.cpu() for t in p) for p in self._parts]
        merged = [r for part in all_gather_objects(rows) for r in part]
        merged.sort(key=lambda r: int(r[2][0]))
        self._parts = [tuple(t.to(device) for t in r) for r in merged]  # type: ignore[misc]

    def tensors(self) -> tuple[Tensor, Tensor, Tensor] | None:
        """(features (S, N, D), regions (S, N, C), shape (S,)), or None when empty."""
        if not self._parts:
            return None
        return tuple(torch.cat([p[i] for p in self._parts]) for i in range(3))  # type: ignore


def candidate_scores(
    candidates: Tensor,
    own_shape: Tensor,
    features: Tensor,
    region: Tensor,
    shape: Tensor,
    top_shapes: int = PURITY_SHAPES,
    support_fraction: float = SUPPORT_FRACTION,
) -> tuple[Tensor, Tensor]:
    """Purity and consistency of each candidate anchor on the sample, its own shape left out.

    Args:
        candidates: (M, D) unit anchors.
        own_shape: (M,) dataset index of each candidate's shape (-1: none).
        features: (S, N, D) unit features of the sample.
        region: (S, N) bool, the points of the class.
        shape: (S,) dataset index of each sample shape.

    Returns:
        purity (M,) float64: for each candidate, the mean over its `top_shapes` sample shapes
        with the highest peak cosine of the share of its k = `ceil(support_fraction * N)`
        highest-cosine points that lie in `region`; consistency (M,) float64: the share of
        the sample shapes with at least ceil(k / 2) region points in which at least half of
        those k points lie in `region` (`xpoint.explain.audit.stability`). NaN where no other
        shape (no eligible one) is in the sample.
    """
    s, n, _ = features.shape
    k = max(1, math.ceil(support_fraction * n))
    purity_out = torch.empty(len(candidates), dtype=torch.float64)
    consistency_out = torch.empty(len(candidates), dtype=torch.float64)
    eligible = region.sum(1) >= math.ceil(k / 2)  # (S,)
    for lo in range(0, len(candidates), CHUNK):
        cand = candidates[lo : lo + CHUNK].to(features)
        cos = torch.einsum("snd,md->smn", features, cand)  # (S, m, N)
        top, idx = cos.topk(k, dim=-1, sorted=False)
        hit = region.unsqueeze(1).expand(-1, len(cand), -1).gather(-1, idx)
        purity = hit.double().mean(-1)  # (S, m)
        peak = top.amax(-1).double()  # (S, m)
        same = shape.view(-1, 1) == own_shape[lo : lo + CHUNK].to(shape).view(1, -1)
        peak = peak.masked_fill(same, -math.inf)
        t = min(top_shapes, s)
        best = peak.topk(t, dim=0)
        ok = torch.isfinite(best.values)
        vals = purity.gather(0, best.indices).masked_fill(~ok, 0.0)
        count = ok.sum(0)
        purity_out[lo : lo + len(cand)] = torch.where(
            count > 0, vals.sum(0) / count.clamp(min=1), torch.nan
        ).cpu()
        counted = eligible.view(-1, 1) & ~same  # (S, m)
        hits = ((purity >= 0.5) & counted).sum(0).double()
        total = counted.sum(0)
        consistency_out[lo : lo + len(cand)] = torch.where(
            total > 0, hits / total.clamp(min=1), torch.nan
        ).cpu()
    return purity_out, consistency_out


def _rank_score(purity: Tensor, consistency: Tensor) -> Tensor:
    """What orders the candidates (`OBJECTIVE`)."""
    return purity if OBJECTIVE == "purity" else purity + consistency.nan_to_num(0.0)


def _candidates(bank: ClassBank, limit: int) -> Tensor:
    """(M,) bank rows scored: all of them, or the `limit` most confident (ties: bank order)."""
    m = len(bank.features)
    if m <= limit or bank.confidence is None:
        return torch.arange(min(m, limit))
    order = torch.sort(-bank.confidence.double().cpu(), stable=True).indices
    return order[:limit].sort().values


def pure_anchors(
    bank: ClassBank,
    features: Tensor,
    region: Tensor,
    shape: Tensor,
    count: int,
    max_candidates: int = MAX_CANDIDATES,
    taken: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Rows of `bank` for a class's `count` anchors (module docstring).

    Args:
        bank: the class's bank (M points).
        features, region, shape: the purity sample, `region` the class's (S, N) bool.
        count: anchors wanted.
        taken: (T, D) unit anchors other classes already hold: the chosen ones keep cosine
            <= `DISTINCT_COSINE` to these too (no duplicates across classes) where enough
            candidates can; distinctness within the class comes first.

    Returns:
        rows (count,) int64 of the bank, and their scores (count,) float64. Fewer distinct
        candidates than `count` (the most confident points of a class can lie close together):
        the points of the whole bank least similar to those chosen fill up.
    """
    rows = _candidates(bank, max_candidates)
    x = bank.features[rows]
    score = _rank_score(*candidate_scores(x, bank.shape[rows], features, region, shape))
    conf = (
        bank.confidence[rows].double().cpu()
        if bank.confidence is not None
        else torch.zeros(len(rows), dtype=torch.float64)
    )
    by_conf = torch.sort(-conf, stable=True).indices  # ties of purity: the surest first
    order = by_conf[torch.sort(-score.nan_to_num(-1.0)[by_conf], stable=True).indices]
    others = x[:0] if taken is None else taken.to(x)
    near_others = (x @ others.T).amax(1) if len(others) else torch.full((len(x),), -math.inf)
    chosen: list[int] = []
    for across in (True, False):  # away from other classes' anchors where possible, then not
        for r in order.tolist():
            if len(chosen) == count:
                break
            if r in chosen or (across and float(near_others[r]) > DISTINCT_COSINE):
                continue
            if chosen and float((x[chosen] @ x[r]).max()) > DISTINCT_COSINE:
                continue
            chosen.append(r)
    picked = rows[torch.tensor(chosen, dtype=torch.long)]
    scores = score[torch.tensor(chosen, dtype=torch.long)]
    everything = bank.features
    while len(picked) < count:  # the point of the whole bank least similar to the chosen
        closest = (everything @ everything[picked].T).amax(1)
        closest[picked] = math.inf
        r = int(closest.argmin())
        extra = _rank_score(
            *candidate_scores(everything[r : r + 1], bank.shape[r : r + 1], features, region, shape)
        )
        picked = torch.cat([picked, torch.tensor([r])])
        scores = torch.cat([scores, extra])
    return picked, scores


__all__ = [
    "MAX_CANDIDATES",
    "PURITY_SHAPES",
    "PuritySample",
    "SAMPLE_POINTS",
    "candidate_scores",
    "pure_anchors",
]
