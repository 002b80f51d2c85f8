"""A running top-k per prototype over (shape, point), merged batch by batch in bounded memory."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor


def _pick_rows(kept: Tensor, new: Tensor, order: Tensor) -> Tensor:
    """(P, K, N) rows `order` (P, K) of cat([kept, new], 1) without building that cat: slots
    below K come from `kept` (P, K, N), the others from `new` (P, B, N)."""
    k, n = kept.shape[1], kept.shape[-1]
    from_kept = (order < k).unsqueeze(-1)
    old = kept.gather(1, order.clamp(max=k - 1).unsqueeze(-1).expand(-1, -1, n))
    fresh = new.gather(1, (order - k).clamp(min=0).unsqueeze(-1).expand(-1, -1, n))
    return torch.where(from_kept, old, fresh)


class RunningTopK:
    """Per prototype, the K best (shape, point) entries from distinct shapes, merged per batch.

    State: value/shape/point (P, K), plus optional whole-shape maps (P, K, N), point vectors
    (P, K, D) and named scalars (P, K). Empty slots have value -inf and shape -1. Ties keep the
    earlier entry (a stable sort with the running entries first and the batch in order), so with
    shapes fed in dataset order the result is the top-k of (value desc, shape index asc).

    Top-k's of disjoint sets of shapes (the ranks of a distributed projection, each streaming
    its shard) combine exactly with `merge` (in-process) or `all_gather_merge` (over the ranks
    of a process group): the same entries, in the same order, as one pass over all shapes.
    """

    def __init__(
        self,
        num_prototypes: int,
        k: int,
        *,
        map_points: int = 0,
        vector_dim: int = 0,
        extras: Sequence[str] = (),
        device: Any = "cpu",
    ) -> None:
        p = int(num_prototypes)
        self.k = int(k)
        self.value = torch.full((p, self.k), -math.inf, dtype=torch.float64, device=device)
        self.shape = torch.full((p, self.k), -1, dtype=torch.long, device=device)
        self.point = torch.full((p, self.k), -1, dtype=torch.long, device=device)
        self.maps = (
            torch.zeros((p, self.k, map_points), dtype=torch.float32, device=device)
            if map_points
            else None
        )
        self.vectors = (
            torch.zeros((p, self.k, vector_dim), dtype=torch.float64, device=device)
            if vector_dim
            else None
        )
        self.extras = {
            name: torch.full((p, self.k), math.nan, dtype=torch.float64, device=device)
            for name in extras
        }

    def kept_maps(self) -> Tensor:
        """The whole-shape maps (P, K, N); a ValueError when this top-k keeps none."""
        if self.maps is None:
            raise ValueError("RunningTopK: this top-k keeps no maps (map_points=0)")
        return self.maps

    def kept_vectors(self) -> Tensor:
        """The point vectors (P, K, D); a ValueError when this top-k keeps none."""
        if self.vectors is None:
            raise ValueError("RunningTopK: this top-k keeps no vectors (vector_dim=0)")
        return self.vectors

    def nbytes(self) -> int:
        """Bytes held by the state (independent of how many shapes were seen)."""
        tensors = [self.value, self.shape, self.point, *self.extras.values()]
        tensors += [t for t in (self.maps, self.vectors) if t is not None]
        return sum(t.numel() * t.element_size() for t in tensors)

    def update(
        self,
        scores: Tensor,
        shape_index: Tensor,
        *,
        maps: Tensor | None = None,
        vectors: Tensor | None = None,
        extras: Mapping[str, Tensor] | None = None,
    ) -> None:
        """Merge one batch.

        Args:
            scores: (B, N, P), -inf at points that are not candidates of a prototype.
            shape_index: (B,) int64 dataset index of each shape.
            maps: (B, N, P) values kept whole for every kept shape (the heatmaps).
            vectors: (B, N, D) per-point vectors kept at the kept point (features).
            extras: name -> (B, N, P) values kept at the kept point.
        """
        # the reduction in the scores' own dtype, then float64: the conversion is exact and
        # monotone, so the same maxima and the same (first) maximal points as in float64
        scores = scores.masked_fill(torch.isnan(scores), -math.inf)
        b, _, p = scores.shape
        best, arg = scores.max(dim=1)  # (B, P): first maximal point of each shape
        best = best.double()
        valid = best > -math.inf
        cand_value = best.T  # (P, B)
        cand_shape = torch.where(
            valid.T,
            shape_index.to(self.shape.device).view(1, b).expand(p, b),
            torch.full_like(arg.T, -1),
        )
        cand_point = torch.where(valid.T, arg.T, torch.full_like(arg.T, -1))
        all_value = torch.cat([self.value, cand_value], dim=1)  # (P, K + B)
        order = torch.sort(all_value, dim=1, descending=True, stable=True).indices[:, : self.k]
        self.value = all_value.gather(1, order)
        self.shape = torch.cat([self.shape, cand_shape], 1).gather(1, order)
        self.point = torch.cat([self.point, cand_point], 1).gather(1, order)
        safe_arg = arg.clamp(min=0)  # (B, P)
        if self.maps is not None:
            if maps is None:
                raise ValueError("RunningTopK.update: this top-k keeps maps; pass maps")
            cand_maps = maps.permute(2, 0, 1).to(self.maps.dtype)  # (P, B, N), a view
            self.maps = _pick_rows(self.maps, cand_maps, order)
        if self.vectors is not None:
            if vectors is None:
                raise ValueError("RunningTopK.update: this top-k keeps vectors; pass vectors")
            picked = vectors.gather(1, safe_arg.unsqueeze(-1).expand(-1, -1, vectors.shape[-1]))
            cand_vec = picked.permute(1, 0, 2).to(self.vectors.dtype)  # (P, B, D)
            all_vec = torch.cat([self.vectors, cand_vec], dim=1)
            self.vectors = all_vec.gather(1, order.unsqueeze(-1).expand(-1, -1, all_vec.shape[-1]))
        for name, kept in self.extras.items():
            if extras is None or name not in extras:
                raise ValueError(f"RunningTopK.update: pass the extra {name!r}")
            picked = extras[name].gather(1, safe_arg.unsqueeze(1)).squeeze(1)  # (B, P)
            all_extra = torch.cat([kept, picked.T.double()], dim=1)
            self.extras[name] = all_extra.gather(1, order)

    def _state(self) -> dict[str, Any]:
        """The state as CPU tensors (what `all_gather_merge` sends)."""
        state = {"value": self.value, "shape": self.shape, "point": self.point}
        state.update({f"extra:{name}": t for name, t in self.extras.items()})
        if self.maps is not None:
            state["maps"] = self.maps
        if self.vectors is not None:
            state["vectors"] = self.vectors
        return {key: t.detach().cpu() for key, t in state.items()}

    def merge(self, others: Sequence[RunningTopK]) -> None:
        """Merge the top-k's of other, disjoint sets of shapes into this one, in place.

        The result is the top-k of (value desc, shape index asc) over the union: exactly what
        one `update` pass over all the shapes in dataset order keeps (that pass breaks a tie
        between shapes towards the earlier shape; a shape's own tie between points, towards
        its first point, was settled where it was seen). Empty slots (-inf, shape -1) come
        last, with this top-k's initial maps / vectors / extras.

        Args:
            others: top-k's with the same P, K and kept fields, over shapes none of which is
                in this one or in another of them.
        """
        parts = [self._state(), *(o._state() for o in others)]
        if {tuple(p) for p in parts} != {tuple(parts[0])} or any(
            p["value"].shape != parts[0]["value"].shape for p in parts
        ):
            raise ValueError("RunningTopK.merge: the top-k's keep different fields or sizes")
        every = {key: torch.cat([p[key] for p in parts], dim=1) for key in parts[0]}
        empty = every["shape"] < 0
        if bool(((every["value"] > -math.inf) & empty).any()):
            raise ValueError("RunningTopK.merge: a kept entry has no shape")
        # (value desc, shape asc): a stable sort by shape, then a stable sort by value
        by_shape = torch.sort(every["shape"], dim=1, stable=True).indices
        value = every["value"].gather(1, by_shape)
        order = by_shape.gather(1, torch.sort(value, dim=1, descending=True, stable=True).indices)
        order = order[:, : self.k]
        real = every["shape"].gather(1, order) >= 0
        device = self.value.device

        def pick(t: Tensor, initial: Tensor) -> Tensor:
            idx = order.view(*order.shape, *([1] * (t.dim() - 2))).expand(-1, -1, *t.shape[2:])
            chosen = t.gather(1, idx).to(device)
            keep = real.view(*real.shape, *([1] * (t.dim() - 2))).to(device)
            return torch.where(keep, chosen, initial)  # empty slots: the initial fill

        empty_like = RunningTopK(
            self.value.shape[0],
            self.k,
            map_points=0 if self.maps is None else self.maps.shape[-1],
            vector_dim=0 if self.vectors is None else self.vectors.shape[-1],
            extras=tuple(self.extras),
            device=device,
        )
        self.value = pick(every["value"], empty_like.value)
        self.shape = pick(every["shape"], empty_like.shape)
        self.point = pick(every["point"], empty_like.point)
        if self.maps is not None:
            self.maps = pick(every["maps"], empty_like.kept_maps())
        if self.vectors is not None:
            self.vectors = pick(every["vectors"], empty_like.kept_vectors())
        for name in self.extras:
            self.extras[name] = pick(every[f"extra:{name}"], empty_like.extras[name])

    def all_gather_merge(self) -> None:
        """Merge every rank's top-k into this one, in place, on every rank (a no-op without a
        process group of more than one rank). Each rank must have streamed a disjoint shard
        of the shapes (`xpoint.distributed.shard`); every rank ends with the same state."""
        from xpoint.distributed import all_gather_objects, context

        ctx = context()
        if not ctx.enabled or ctx.world_size == 1:
            return
        states = [self._from_state(s) for s in all_gather_objects(self._state())]
        merged = states[0]
        merged.merge(states[1:])  # the order of the parts does not matter (`merge`)
        self.value, self.shape, self.point = merged.value, merged.shape, merged.point
        self.maps, self.vectors, self.extras = merged.maps, merged.vectors, merged.extras

    def _from_state(self, state: Mapping[str, Tensor]) -> RunningTopK:
        """A top-k like this one (same device) holding `state` (from `_state`)."""
        device = self.value.device
        out = RunningTopK(self.value.shape[0], self.k, extras=tuple(self.extras), device=device)
        out.value, out.shape = state["value"].to(device), state["shape"].to(device)
        out.point = state["point"].to(device)
        out.maps = state["maps"].to(device) if "maps" in state else None
        out.vectors = state["vectors"].to(device) if "vectors" in state else None
        out.extras = {name: state[f"extra:{name}"].to(device) for name in self.extras}
        return out


__all__ = ["RunningTopK"]
