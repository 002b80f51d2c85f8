"""A running top-k per prototype over (shape, point), merged batch by batch in bounded memory."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor


class RunningTopK:
    """Per prototype, the K best (shape, point) entries from distinct shapes, merged per batch.

    State: value/shape/point (P, K), plus optional whole-shape maps (P, K, N), point vectors
    (P, K, D) and named scalars (P, K). Empty slots have value -inf and shape -1. Ties keep the
    earlier entry (a stable sort with the running entries first and the batch in order), so with
    shapes fed in dataset order the result is the top-k of (value desc, shape index asc).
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
        scores = scores.double()
        scores = scores.masked_fill(torch.isnan(scores), -math.inf)
        b, _, p = scores.shape
        best, arg = scores.max(dim=1)  # (B, P): first maximal point of each shape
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
            cand_maps = maps.permute(2, 0, 1).to(self.maps.dtype)  # (P, B, N)
            all_maps = torch.cat([self.maps, cand_maps], dim=1)
            self.maps = all_maps.gather(1, order.unsqueeze(-1).expand(-1, -1, all_maps.shape[-1]))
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


__all__ = ["RunningTopK"]
