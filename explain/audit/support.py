"""Support sets, ground-truth regions and the running top-K shapes of every prototype.

Definitions (used by every audit metric):

- **Support** R_j(x): the k points of shape x with the highest activation of prototype j, where
  k = max(1, round(support_fraction * N)) (default 5 % of the N points, the analogue of a fixed
  patch size). Ties are broken towards the lower point index, so R_j(x) is a function of the
  activations alone.
- **Ground-truth region** G_a(x): multi-label models, {i : y_{i,a} >= 0.5} (18 overlapping
  regions); multi-class models, {i : class_i = a} where class_i is the point's class by the
  No Label rule (`xpoint.data.transforms.multiclass_targets`: the highest score if it is
  >= 0.5, else No Label), 19 disjoint regions.
- **Assigned class** c(j): the prototype's own class; for shared prototypes (class -1) the class
  with the largest head weight argmax_c w_{c,j}.
- **Top-K shapes** of prototype j: the K shapes of the audit data with the largest
  max_i act_j(x_i) (ties towards the lower dataset index), kept by a streaming tracker whose
  memory does not grow with the data.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from xpoint.data.transforms import multiclass_targets

GT_THRESHOLD = 0.5
"""A point belongs to affordance a when its ground-truth score y_{i,a} >= 0.5."""


def support_size(num_points: int, fraction: float) -> int:
    """k = max(1, round(fraction * num_points)), the size of every support set R_j(x).

    Raises:
        ValueError: if `fraction` is not in (0, 1] or `num_points` < 1.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"support_fraction must be in (0, 1], got {fraction}")
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    return max(1, int(round(fraction * num_points)))


def support_indices(activations: Tensor, k: int) -> Tensor:
    """Indices of the support R_j(x) of every prototype.

    Args:
        activations: (..., N, P) activations of the points of one shape (or a batch).
        k: support size, 1 <= k <= N.

    Returns:
        (..., P, k) int64 point indices, most activated first; ties go to the lower index.
    """
    n = activations.shape[-2]
    if not 1 <= k <= n:
        raise ValueError(f"support size k={k} must be in [1, N={n}]")
    per_prototype = activations.transpose(-1, -2)  # (..., P, N)
    if per_prototype.device.type == "cpu" and per_prototype.dtype == torch.float32:
        return torch.from_numpy(_packed_order(per_prototype.numpy(), k))
    order = torch.sort(per_prototype, dim=-1, descending=True, stable=True).indices
    return order[..., :k]


def _packed_order(values: np.ndarray, k: int) -> np.ndarray:
    """The first k of `values` (..., N) float32 by descending value, ties to the lower index.

    Exactly the order of a stable descending sort (-0.0 equals 0.0, NaN first, as torch puts
    it), in one NumPy sort of int64 keys (value bits, reversed, then the index), which runs
    on the CPU's vector sort: about 10x torch's stable sort of (P, N) float rows.
    """
    n = values.shape[-1]
    bits = np.ascontiguousarray(values + np.float32(0.0)).view(np.int32)  # -0.0 -> +0.0
    ordered = np.where(bits < 0, bits ^ np.int32(0x7FFFFFFF), bits)  # signed order = float order
    nan = np.isnan(values)
    if nan.any():  # torch's descending sort puts NaN first, ties by index
        ordered = np.where(nan, np.int32(np.iinfo(np.int32).max), ordered)
    keys = (~ordered).astype(np.int64) << 32  # descending value in the high half
    keys |= np.arange(n, dtype=np.int64)  # then the index
    return np.sort(keys, axis=-1)[..., :k] & np.int64(0xFFFFFFFF)


def support_mask(activations: Tensor, k: int) -> Tensor:
    """R_j(x) as a boolean mask.

    Args:
        activations: (..., N, P).
        k: support size.

    Returns:
        (..., P, N) bool, True on the k support points of each prototype.
    """
    idx = support_indices(activations, k)
    shape = (*activations.shape[:-2], activations.shape[-1], activations.shape[-2])
    mask = torch.zeros(shape, dtype=torch.bool, device=activations.device)
    return mask.scatter_(-1, idx, True)


def class_masks(labels: Tensor, multiclass: bool, threshold: float = GT_THRESHOLD) -> Tensor:
    """The ground-truth regions G_a(x) of every class, per point.

    Args:
        labels: (..., N, 18) soft ground-truth scores.
        multiclass: True for a 19-class model (disjoint regions by the No Label rule), False for
            an 18-class multi-label model (y >= threshold, regions may overlap).
        threshold: the ground-truth threshold of the multi-label regions.

    Returns:
        (..., N, C) bool with C = 19 (multi-class) or 18 (multi-label).
    """
    if labels.shape[-1] != 18:
        raise ValueError(f"labels must be (..., N, 18), got {tuple(labels.shape)}")
    if multiclass:
        return torch.nn.functional.one_hot(multiclass_targets(labels), 19).bool()
    return labels >= threshold


def assigned_classes(
    prototype_class: Tensor | np.ndarray, weight: Tensor | np.ndarray
) -> np.ndarray:
    """c(j): the prototype's class, or argmax_c w_{c,j} for shared prototypes (class -1).

    Args:
        prototype_class: (P,) int, -1 for shared prototypes.
        weight: (C, P) head weights.

    Returns:
        (P,) int64 class indices in [0, C).
    """
    owners = np.asarray(prototype_class, dtype=np.int64).reshape(-1)
    w = np.asarray(weight, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != owners.shape[0]:
        raise ValueError(f"head weight must be (C, P={owners.shape[0]}), got {w.shape}")
    return np.where(owners >= 0, owners, w.argmax(axis=0)).astype(np.int64)


def support_fractions(support: Tensor, masks: Tensor) -> Tensor:
    """|R_j(x) ∩ G_a(x)| / |R_j(x)| for every prototype j and class a.

    Args:
        support: (..., P, k) support indices (from `support_indices`).
        masks: (..., N, C) bool ground-truth regions (from `class_masks`).

    Returns:
        (..., P, C) float fractions in [0, 1].
    """
    k = support.shape[-1]
    gathered = torch.gather(  # (..., P, k, C): the classes of each support point
        masks.unsqueeze(-3).expand(*masks.shape[:-2], support.shape[-2], *masks.shape[-2:]),
        -2,
        support.unsqueeze(-1).expand(*support.shape, masks.shape[-1]),
    )
    return gathered.sum(dim=-2, dtype=torch.float64).div(k).to(torch.float32)


class TopKShapes:
    """Running top-K shapes per prototype by max activation, with a payload per (prototype, shape).

    Memory is O(P K * payload) whatever the number of shapes. Order: larger score first, then
    lower shape index, so the result does not depend on the batch size or the batch order.

    Args:
        num_prototypes: P.
        k: K, shapes kept per prototype.
    """

    def __init__(self, num_prototypes: int, k: int) -> None:
        if k < 1:
            raise ValueError(f"top_k must be >= 1, got {k}")
        self.num_prototypes = int(num_prototypes)
        self.k = int(k)
        self.scores = np.full((self.num_prototypes, 0), -np.inf, dtype=np.float64)
        self.indices = np.full((self.num_prototypes, 0), -1, dtype=np.int64)
        self.payload: dict[str, np.ndarray] = {}

    def update(
        self, scores: np.ndarray, shape_index: np.ndarray, payload: Mapping[str, np.ndarray]
    ) -> None:
        """Offer a batch of B shapes to every prototype.

        Args:
            scores: (B, P) max activation of each prototype in each shape.
            shape_index: (B,) dataset indices of the shapes.
            payload: name -> (B, P, ...) values kept with each (shape, prototype) entry.
        """
        scores = np.asarray(scores, dtype=np.float64)
        b, p = scores.shape
        if p != self.num_prototypes:
            raise ValueError(f"scores have {p} prototypes, expected {self.num_prototypes}")
        index = np.broadcast_to(np.asarray(shape_index, dtype=np.int64)[:, None], (b, p))
        all_scores = np.concatenate([self.scores, scores.T], axis=1)  # (P, K + B)
        all_index = np.concatenate([self.indices, index.T], axis=1)
        key_index = np.where(all_index < 0, np.iinfo(np.int64).max, all_index)
        key_scores = np.where(np.isnan(all_scores), -np.inf, all_scores)
        order = np.lexsort((key_index, -key_scores), axis=-1)[:, : self.k]  # (P, K')
        self.scores = np.take_along_axis(all_scores, order, axis=1)
        self.indices = np.take_along_axis(all_index, order, axis=1)
        for name, values in payload.items():
            values = np.moveaxis(np.asarray(values), 0, 1)  # (P, B, ...)
            old = self.payload.get(name)
            if old is None:
                old = np.zeros((p, 0, *values.shape[2:]), dtype=values.dtype)
            joined = np.concatenate([old, values], axis=1)
            pick = order.reshape(*order.shape, *([1] * (joined.ndim - 2)))
            self.payload[name] = np.take_along_axis(joined, pick, axis=1)

    @property
    def valid(self) -> np.ndarray:
        """(P, K') bool, False on padding (fewer than K shapes seen)."""
        return self.indices >= 0
