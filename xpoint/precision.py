"""Mixed precision: ``--precision {fp32,bf16,fp16}`` through `torch.autocast` (CPU and CUDA).

Only the *backbone* runs in reduced precision. `XPointNet.forward` enters
`backbone_autocast(model.precision, device)` around the backbone, casts the features back to
fp32 and runs the HyperPG prototypes (cosines, truncated-normal densities) and the head with
autocast off, so activations, logits, losses and metrics are always fp32. A model's precision is
a runtime setting (`set_precision`), not part of its weights or checkpoint: a model trained in
bf16 can be evaluated in fp32 and vice versa.

fp16 training needs loss scaling: `grad_scaler("fp16", device)` returns an enabled
`torch.amp.GradScaler` (disabled, a no-op pass-through, for fp32 and bf16), used by
`optimizer_step`.

Under bf16/fp16 *training* some backbone ops take reduced-precision paths of their own (fp32 and
inference are unchanged): BatchNorm + max over neighbours as one autograd function
(`xpoint.models.pointnet2.batch_norm_max_pool`), int16 gradient scatters, ptv3's attention as
explicit bf16 products (`xpoint.models.ptv3.reduced_precision_attention`) and a scatter-free
sparse-convolution backward (`xpoint.ops.sparse_conv`). Neighbour searches stay fp32.

The default is fp32 (see bench/README.md, "Mixed precision", for the measured speed and metric
differences of bf16 on a CPU).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from xpoint.errors import UsageError

if TYPE_CHECKING:  # torch is imported lazily: the CLI adds --precision before it loads torch
    import torch

__all__ = [
    "PRECISIONS",
    "add_precision_argument",
    "autocast_dtype",
    "backbone_autocast",
    "fp32_region",
    "grad_scaler",
    "optimizer_step",
    "set_precision",
]

PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "fp16")


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of `precision` (None for fp32)."""
    import torch

    if precision not in PRECISIONS:
        raise UsageError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)


def _device_type(device: Any) -> str:
    import torch

    return device.type if isinstance(device, torch.device) else torch.device(device).type


@contextlib.contextmanager
def backbone_autocast(precision: str, device: Any) -> Iterator[None]:
    """Autocast to `precision` on `device` (a no-op for fp32 or devices autocast lacks)."""
    import torch

    dtype = autocast_dtype(precision)
    kind = _device_type(device)
    if dtype is None or kind not in ("cpu", "cuda"):
        yield
        return
    with torch.autocast(kind, dtype=dtype):
        yield


@contextlib.contextmanager
def fp32_region(device: Any) -> Iterator[None]:
    """Autocast off on `device` for the enclosed ops (a no-op when it is not on)."""
    import torch

    kind = _device_type(device)
    if kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind):
        with torch.autocast(kind, enabled=False):
            yield
    else:
        yield


def set_precision(model: torch.nn.Module, precision: str) -> torch.nn.Module:
    """Run `model`'s backbone in `precision` from now on (the model itself, unwrapped from DDP)."""
    autocast_dtype(precision)  # validates
    inner = getattr(model, "module", model)
    inner.precision = precision
    return model


def grad_scaler(precision: str, device: Any) -> torch.amp.GradScaler:
    """A GradScaler, enabled only for fp16 (fp16 gradients underflow without loss scaling)."""
    import torch

    kind = _device_type(device)
    enabled = autocast_dtype(precision) is torch.float16 and kind in ("cpu", "cuda")
    return torch.amp.GradScaler(kind if kind in ("cpu", "cuda") else "cpu", enabled=enabled)


def optimizer_step(
    loss: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    parameters: Any,
    scaler: torch.amp.GradScaler | None,
    grad_clip: float | None,
) -> None:
    """backward + (unscale, clip) + step, with loss scaling when `scaler` is enabled."""
    import torch

    if scaler is None or not scaler.is_enabled():
        loss.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(parameters, grad_clip)
        optimizer.step()
        return
    scaler.scale(loss).backward()
    if grad_clip is not None:
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(parameters, grad_clip)
    scaler.step(optimizer)
    scaler.update()


def add_precision_argument(parser: argparse.ArgumentParser, default: str | None = "fp32") -> None:
    """Add ``--precision {fp32,bf16,fp16}`` to a command's parser."""
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help="run the backbone in fp32, bf16 or fp16 via torch.autocast; prototypes, losses "
        "and metrics stay fp32 (default: fp32)",
    )
