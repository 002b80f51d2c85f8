"""Device choice, seeding and provenance shared by every library entry and command.

`resolve_device` is the one place a `device=` argument is interpreted; `placed` runs a block on a
caller's model without leaving it moved or in another mode.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import itertools
import os
import platform
import random
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from xpoint.errors import UsageError


def resolve_device(spec: Any = "auto") -> torch.device:
    """The one device resolver: `auto`, `cpu`, `cuda`, `cuda:i`, `mps` or a `torch.device`.

    `auto` (and None) picks CUDA when available, then Apple's MPS, else the CPU. Every library
    entry that takes `device=` resolves it here, so `"auto"` means the same everywhere.

    Raises:
        UsageError: an unknown spec, or CUDA asked for on a machine without it.
    """
    if isinstance(spec, torch.device):
        return spec
    text = "auto" if spec is None else str(spec).strip().lower()
    if text == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(text)
    except RuntimeError as exc:
        raise UsageError(
            f"device {text!r}: {_first_line(str(exc))}; use auto, cpu, cuda, cuda:i or mps",
            parameter="device",
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(
            f"device {text!r}: CUDA is not available on this machine", parameter="device"
        )
    return device


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0] if text.strip() else "invalid"


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of the model's first parameter (or buffer); the CPU for an empty module."""
    for tensor in itertools.chain(model.parameters(), model.buffers()):
        return tensor.device
    return torch.device("cpu")


@contextlib.contextmanager
def placed(model: torch.nn.Module, device: Any = None) -> Iterator[torch.device]:
    """Run a block with `model` in eval mode on `device`, then put it back as it was.

    Library functions that are handed a caller's model use this, so they neither move it nor
    leave it in another mode: on exit the model is on its original device and in its original
    train/eval mode. `device=None` runs it where it is.

    Yields:
        The resolved device.
    """
    home = model_device(model)
    target = home if device is None else resolve_device(device)
    was_training = model.training
    if target != home:
        model.to(target)
    model.eval()
    try:
        yield target
    finally:
        if target != home:
            model.to(home)
        model.train(was_training)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices) with `seed`."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - seeds legacy global-state users too
    torch.manual_seed(seed)


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Run a block that may seed or draw from the global generators (Python's `random`, NumPy's
    legacy global state, torch on the CPU and every CUDA device) and restore them after, so a
    library call leaves the caller's random streams as they were."""
    py_state = random.getstate()
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global state is what we keep
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)  # noqa: NPY002


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def versions() -> dict[str, str]:
    """Versions of xpoint, Python, torch and numpy, for provenance records."""
    import xpoint  # the package's own version (xpoint/__init__ does not import this module)

    return {
        "xpoint": xpoint.__version__,
        "python": platform.python_version(),
        "torch": str(torch.__version__),  # a TorchVersion unpickles only with torch
        "numpy": np.__version__,
    }


def now_iso() -> str:
    """The current UTC time, ISO 8601, seconds precision."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def provenance(**extra: Any) -> dict[str, Any]:
    """A provenance record: versions, creation time, host platform, plus `extra`."""
    record: dict[str, Any] = {
        "created": now_iso(),
        "versions": versions(),
        "platform": platform.platform(),
    }
    for key, value in extra.items():
        record[key] = str(value) if isinstance(value, Path) else value
    return record
