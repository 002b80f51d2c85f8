"""Atomic file and folder writes: nothing half-written is ever left behind.

    with atomic_path("out/model.pt") as tmp:
        torch.save(obj, tmp)          # written to out/.model.pt.<random>.tmp
    # renamed onto out/model.pt only if the block finished

`atomic_dir` does the same for a whole output folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(dst: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `dst`; rename it onto `dst` when the block succeeds.

    On any exception the temporary file is removed and `dst` is left untouched.
    """
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes files owner-only; give normal modes
    try:
        yield tmp
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(dst: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `dst`; move it onto `dst` when the block succeeds.

    With `overwrite`, an existing `dst` is replaced only after the new one is complete.
    On failure the temporary folder is removed and no `dst` is created.
    """
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if dst.exists():
            if not overwrite:
                raise FileExistsError(f"{dst} exists")
            old = dst.with_name(f".{dst.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dst, old)
            os.replace(tmp, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(dst: str | os.PathLike[str], text: str) -> None:
    """Write `text` to `dst` atomically (UTF-8)."""
    with atomic_path(dst) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(dst: str | os.PathLike[str], obj: Any) -> None:
    """Write `obj` as indented JSON to `dst` atomically."""
    write_text(dst, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    """Make numpy scalars and arrays JSON-serialisable."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def to_jsonable(obj: Any) -> Any:
    """Round-trip `obj` through JSON rules (numpy to Python, NaN kept as float)."""
    return json.loads(json.dumps(obj, default=_json_default))
