"""Lazy package attributes (PEP 562): `xpoint` and `xpoint.explain` import their public names
on first access, so `import xpoint` and `xpoint --help` do not load torch."""

from __future__ import annotations

import importlib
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


__all__ = ["lazy_attribute"]
