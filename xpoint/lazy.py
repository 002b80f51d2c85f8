"""Lazy package attributes (PEP 562): `xpoint` and `xpoint.explain` import their public names
on first access, so `import xpoint` and `xpoint --help` do not load torch."""

from __future__ import annotations

import importlib
import threading
from collections.abc import Mapping
from typing import Any


def lazy_attribute(
    package: str, exports: Mapping[str, str], namespace: dict[str, Any], name: str
) -> Any:
    """The body of a package's `__getattr__`: `name` from the module `exports` maps it to,
    cached in the package's `namespace` (its `globals()`); AttributeError for other names."""
    module = exports.get(name)
    if module is None:
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    namespace[name] = value
    return value


def preload(*modules: str) -> threading.Thread:
    """Import `modules` on a daemon thread while the caller goes on (torch work that releases
    the GIL), so that the caller's own import later finds them loaded (or waits for the one in
    progress: imports are locked per module). An import that fails here is left to the caller's
    own import to raise."""

    def load() -> None:
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # the caller's own import reports it
                return

    thread = threading.Thread(target=load, name="xpoint-preload", daemon=True)
    thread.start()
    return thread


__all__ = ["lazy_attribute", "preload"]
