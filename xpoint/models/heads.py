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
        init_scale: s in the +s / -s/2 initialisation (1.0 is ProtoPNet's).
    """

    prototype_class: Tensor

    def __init__(
        self,
        num_prototypes: int,
        num_classes: int,
        prototype_class: Tensor,
        init_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if not init_scale > 0:
            raise ValueError(f"PrototypeHead: init_scale must be > 0, got {init_scale}")
        self.init_scale = float(init_scale)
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
        """+s own class / -s/2 other classes (s = init_scale); small random for shared
        prototypes; bias 0."""
        own = self.prototype_class.unsqueeze(0) == torch.arange(self.num_classes).unsqueeze(1)
        scale = self.init_scale
        self.weight.copy_(torch.where(own, scale, -0.5 * scale))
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

    The parameters are those of the C heads stacked (the checkpoint layout): the C first
    convolutions are one Linear(D, C*128) (`hidden_layer`), the C BatchNorm1d(128) one
    BatchNorm1d(C*128) (`norm`; it normalises each channel independently), the C second
    convolutions a weight (C, 128) and a bias (C,).

    There is no activation, so a head is affine in its input once the BatchNorm's statistics
    are known, and the (rows, C*128) hidden tensor need not be built. With ``x_c`` the input
    rows minus their mean, ``Σ = x_c^T x_c / R`` (D x D), and per hidden channel ``j`` of class
    ``c`` the batch variance ``v_j = w1_j Σ w1_j^T``, the head is

        logits[:, c] = x_c @ A_c + sum_k w2[c, k] beta[c, k] + b2[c],
        A_c = sum_k w2[c, k] gamma[c, k] / sqrt(v_ck + eps) w1_ck

    (the first bias cancels in the BatchNorm). In eval mode the running statistics take the
    place of the batch's. This is about 15x fewer FLOPs than the stacked form at D = 128
    (one D x D Gram matrix instead of a D x 2432 product per row) and the same function: the
    running statistics are updated as `nn.BatchNorm1d` does. `stacked_forward` is the direct
    form, kept as the test oracle.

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

    def _check(self, features: Tensor) -> None:
        if features.shape[-1] != self.dim:
            raise ValueError(
                f"PlainHead: features have shape {tuple(features.shape)}, "
                f"expected (..., {self.dim})"
            )

    def forward(self, features: Tensor) -> Tensor:
        """Logits from point features.

        Args:
            features: (B, N, D).

        Returns:
            logits (B, N, C).
        """
        self._check(features)
        lead = features.shape[:-1]
        x = features.reshape(-1, self.dim)
        norm = self.norm
        w1 = self.hidden_layer.weight  # (C*H, D)
        if self.training or norm.running_mean is None or norm.running_var is None:
            rows = x.shape[0]
            if rows < 2:
                raise ValueError(
                    "PlainHead: BatchNorm needs more than 1 value per channel when training, "
                    f"got {rows} rows"
                )
            mean_x = x.mean(0)
            x = x - mean_x
            cov = x.t() @ x / rows  # (D, D)
            var = ((w1 @ cov) * w1).sum(-1)  # (C*H,) biased batch variance of the hidden layer
            if self.training:
                self._update_running_stats(w1 @ mean_x + self.hidden_layer.bias, var, rows)
            scale = torch.rsqrt(var + norm.eps)
            offset = torch.zeros_like(scale)
        else:
            scale = torch.rsqrt(norm.running_var + norm.eps)
            offset = (self.hidden_layer.bias - norm.running_mean) * scale  # (C*H,)
        if norm.weight is not None:
            scale, offset = scale * norm.weight, offset * norm.weight
        if norm.bias is not None:
            offset = offset + norm.bias
        coef = (self.out_weight.reshape(-1) * scale).view(self.num_classes, self.hidden, 1)
        a = (coef * w1.view(self.num_classes, self.hidden, self.dim)).sum(1)  # (C, D)
        const = (self.out_weight * offset.view(self.num_classes, self.hidden)).sum(-1)
        const = const + self.out_bias
        if self.training:  # the first bias gets its (zero) gradient, as in the direct form
            const = const + 0.0 * self.hidden_layer.bias.sum()
        return torch.addmm(const, x, a.t()).view(*lead, self.num_classes)

    @torch.no_grad()
    def _update_running_stats(self, mean: Tensor, var: Tensor, rows: int) -> None:
        """What `nn.BatchNorm1d` does in training with the batch's mean and biased variance."""
        norm = self.norm
        if not norm.track_running_stats or norm.running_mean is None:
            return
        assert norm.running_var is not None and norm.num_batches_tracked is not None
        norm.num_batches_tracked.add_(1)
        if norm.momentum is None:
            factor = 1.0 / float(norm.num_batches_tracked)
        else:
            factor = norm.momentum
        norm.running_mean.lerp_(mean.detach().to(norm.running_mean.dtype), factor)
        unbiased = var.detach() * (rows / (rows - 1))
        norm.running_var.lerp_(unbiased.to(norm.running_var.dtype), factor)

    def stacked_forward(self, features: Tensor) -> Tensor:
        """The direct form (the hidden tensor built, `nn.BatchNorm1d` applied): (B, N, D) ->
        (B, N, C). Same function as `forward`, about 15x the FLOPs; a test oracle."""
        self._check(features)
        lead = features.shape[:-1]
        h = self.hidden_layer(features.reshape(-1, self.dim))
        h = self.norm(h).reshape(*lead, self.num_classes, self.hidden)
        return torch.einsum("...ck,ck->...c", h, self.out_weight) + self.out_bias
