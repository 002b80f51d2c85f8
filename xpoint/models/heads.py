"""Classification heads: the prototype head (linear over activations), the benchmark's plain head.

`PrototypeHead` is what makes the model explainable: every logit is a sum of prototype
contributions, `logits[..., c] = sum_j activations[..., j] * weight[c, j] + bias[c]`.

`PlainHead` is the baseline head of 3D-AffordanceNet (reference notes section 4.1): one separate
head per class, each Conv1d(D, 128) -> BatchNorm1d(128) -> Conv1d(128, 1), no ReLU. It is computed
for all C heads at once (see the class docstring) and is exactly equivalent to C separate heads.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class PrototypeHead(nn.Module):
    """Linear layer from P prototype activations to C class logits, channels-last.

    Initialisation as ProtoPNet's last layer: in class-specific mode weight[c, j] = +1 when
    prototype j belongs to class c and -0.5 otherwise; prototypes with class -1 (shared mode) get
    small random weights U(-1/sqrt(P), 1/sqrt(P)) (PyTorch's Linear default). The bias starts at 0.

    Args:
        num_prototypes: P.
        num_classes: C.
        prototype_class: (P,) int64 class of each prototype (-1 = shared).
    """

    prototype_class: Tensor

    def __init__(self, num_prototypes: int, num_classes: int, prototype_class: Tensor) -> None:
        super().__init__()
        prototype_class = torch.as_tensor(prototype_class, dtype=torch.long)
        if prototype_class.shape != (num_prototypes,):
            raise ValueError(
                f"PrototypeHead: prototype_class has shape "
                f"{tuple(prototype_class.shape)}, expected ({num_prototypes},)"
            )
        if bool((prototype_class >= num_classes).any()):
            raise ValueError(f"PrototypeHead: prototype_class has entries >= C={num_classes}")
        self.num_prototypes = int(num_prototypes)
        self.num_classes = int(num_classes)
        self.register_buffer("prototype_class", prototype_class.clone())
        self.weight = nn.Parameter(torch.empty(num_classes, num_prototypes))
        self.bias = nn.Parameter(torch.empty(num_classes))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """+1 own class / -0.5 other classes; small random for shared prototypes; bias 0."""
        own = self.prototype_class.unsqueeze(0) == torch.arange(self.num_classes).unsqueeze(1)
        self.weight.copy_(torch.where(own, 1.0, -0.5))
        shared = self.prototype_class < 0
        if bool(shared.any()):
            bound = 1.0 / math.sqrt(self.num_prototypes)
            self.weight[:, shared] = torch.empty(self.num_classes, int(shared.sum())).uniform_(
                -bound, bound
            )
        self.bias.zero_()

    def forward(self, activations: Tensor) -> Tensor:
        """Logits from activations.

        Args:
            activations: (B, N, P).

        Returns:
            logits (B, N, C) = activations @ weight.T + bias.
        """
        if activations.shape[-1] != self.num_prototypes:
            raise ValueError(
                f"PrototypeHead: activations have shape {tuple(activations.shape)}, "
                f"expected (..., {self.num_prototypes})"
            )
        return activations @ self.weight.T + self.bias

    def contributions(self, activations: Tensor) -> Tensor:
        """Per-prototype contributions activation x weight.

        Args:
            activations: (B, N, P).

        Returns:
            (B, N, C, P); `contributions(a).sum(-1) + bias == forward(a)` up to float rounding.
        """
        return activations.unsqueeze(-2) * self.weight


class PlainHead(nn.Module):
    """The benchmark's baseline head: C separate Conv1d(D,128) -> BN(128) -> Conv1d(128,1) heads.

    Computed for all classes at once and exactly equivalent to C separate heads:
    the C first convolutions stacked are one Linear(D, C*128); BatchNorm1d normalises each channel
    independently, so one BatchNorm1d(C*128) over the stacked channels is the C BatchNorm1d(128)s;
    the C second convolutions are a block-diagonal map, an einsum with weight (C, 128) and bias
    (C,). Initialisation is PyTorch's Conv1d default for both convolutions (as the benchmark's).

    Args:
        dim: D, the feature size.
        num_classes: C.
        hidden: the per-head hidden width (128 in the benchmark).
    """

    def __init__(self, dim: int, num_classes: int, hidden: int = 128) -> None:
        super().__init__()
        self.dim = int(dim)
        self.num_classes = int(num_classes)
        self.hidden = int(hidden)
        self.hidden_layer = nn.Linear(dim, num_classes * hidden)
        self.norm = nn.BatchNorm1d(num_classes * hidden)
        self.out_weight = nn.Parameter(torch.empty(num_classes, hidden))
        self.out_bias = nn.Parameter(torch.empty(num_classes))
        bound = 1.0 / math.sqrt(hidden)
        with torch.no_grad():
            self.out_weight.uniform_(-bound, bound)
            self.out_bias.uniform_(-bound, bound)

    def forward(self, features: Tensor) -> Tensor:
        """Logits from point features.

        Args:
            features: (B, N, D).

        Returns:
            logits (B, N, C).
        """
        if features.shape[-1] != self.dim:
            raise ValueError(
                f"PlainHead: features have shape {tuple(features.shape)}, "
                f"expected (..., {self.dim})"
            )
        lead = features.shape[:-1]
        h = self.hidden_layer(features.reshape(-1, self.dim))
        h = self.norm(h).reshape(*lead, self.num_classes, self.hidden)
        return torch.einsum("...ck,ck->...c", h, self.out_weight) + self.out_bias
