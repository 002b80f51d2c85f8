"""Device choice, seeding and provenance shared by every command."""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import platform
import random
from pathlib import Path
from typing import Any

from xpoint.errors import UsageError


def resolve_device(spec: str = "auto"):
    """Turn `auto`, `cpu`, `cuda` or `cuda:i` into a `torch.device`.

    `auto` picks CUDA when available, then Apple's MPS, else the CPU.
    """
    import torch

    spec = (spec or "auto").strip().lower()
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {spec}: CUDA is not available on this machine")
    try:
        return torch.device(spec)
    except RuntimeError as exc:
        raise UsageError(f"--device {spec}: {exc}") from None


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices) with `seed`."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - seeds legacy global-state users too
    torch.manual_seed(seed)


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def versions() -> dict[str, str]:
    """Versions of xpoint, Python, torch and numpy, for provenance records."""
    import numpy as np
    import torch

    import xpoint

    return {
        "xpoint": xpoint.__version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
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
