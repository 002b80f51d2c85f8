"""xpoint: interpretable affordance detection on 3D point clouds with probabilistic prototypes.

The Python front door (`xpoint.api`, loaded on first use so `import xpoint` and `xpoint --help`
stay fast):

    import xpoint

    ckpt = xpoint.load("model.pt")                          # Checkpoint
    expl = xpoint.Explainer(ckpt, device="auto").explain("mug.ply")
    projected = xpoint.project(ckpt, "data/synth")          # Checkpoint; .save("projected.pt")
    result = xpoint.audit(projected, "data/synth")          # AuditResult
    xpoint.build_report(projected, "data/synth", "report/")
    xpoint.train({"train": {"epochs": 5}}, "data/synth", "runs/a")

One public namespace. The core (data, models, training, evaluation) is `xpoint.*`; two layers
build on it: `xpoint.explain` (projection, explanations, audits) and `xpoint.reports` (PNG and
HTML); `xpoint.api` and `xpoint.cli` sit on top. Imports run one way:
cli -> api -> reports -> explain -> core.

In the repository the two layers live in the top-level folders `explain/` and `reports/` (the
project's layout); an installed xpoint maps them to `xpoint/explain` and `xpoint/reports`
(`pyproject.toml`, `package-dir`). Run straight from a checkout, without installing, the
folders are found through `__path__` below.
"""

from __future__ import annotations

import importlib as _importlib
import sys as _sys
import types as _types
from pathlib import Path as _Path
from typing import TYPE_CHECKING, Any

from xpoint.affordances import AFFORDANCES, CATEGORY_AFFORDANCES, CLASS_NAMES, NO_LABEL
from xpoint.errors import CheckpointError, DataError, UsageError, XPointError
from xpoint.lazy import lazy_attribute as _lazy_attribute

_ROOT = _Path(__file__).resolve().parent.parent
if (_ROOT / "pyproject.toml").is_file() and (_ROOT / "explain" / "__init__.py").is_file():
    # A source checkout: `xpoint.explain` and `xpoint.reports` are the folders beside this one.
    __path__.append(str(_ROOT))  # noqa: F821 (the package's own __path__)

__version__ = "0.4.7"

#: name -> the module it lives in; imported on first access (PEP 562).
_LAZY = {
    "Checkpoint": "xpoint.records",
    "ProjectionRecord": "xpoint.records",
    "AuditSummary": "xpoint.records",
    "Explainer": "xpoint.api",
    "audit": "xpoint.api",
    "build_report": "xpoint.api",
    "load": "xpoint.api",
    "load_shape": "xpoint.api",
    "project": "xpoint.api",
    "resume": "xpoint.api",
    "Explanation": "xpoint.explain.types",
    "AuditResult": "xpoint.explain.audit",
    "ReportSummary": "xpoint.reports.report",
    "resolve_device": "xpoint.runtime",
}

#: Front-door functions named like a submodule (`xpoint.train`, `xpoint.evaluate`). The name stays
#: the module (so `import xpoint.train as t`, `from xpoint.train import ...` and patching work as
#: usual), and the module is also callable: `xpoint.train(config, data, out)` runs
#: `xpoint.api.train`. (Type checkers: call `xpoint.api.train` for the signature.)
_CALLABLE_MODULES = ("train", "evaluate")


class _CallableModule(_types.ModuleType):
    """A submodule that, called, runs the front-door function of the same name."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        api = _importlib.import_module("xpoint.api")
        return getattr(api, self.__name__.rsplit(".", 1)[-1])(*args, **kwargs)


class _Package(_types.ModuleType):
    """The `xpoint` package object: makes `train` / `evaluate` callable however they are
    imported (the import system binds a submodule with setattr on its package)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _CALLABLE_MODULES and type(value) is _types.ModuleType:
            value.__class__ = _CallableModule
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:
    from xpoint.api import (
        Explainer,
        audit,
        build_report,
        load,
        load_shape,
        project,
        resume,
    )
    from xpoint.explain.audit import AuditResult
    from xpoint.explain.types import Explanation
    from xpoint.records import AuditSummary, Checkpoint, ProjectionRecord
    from xpoint.reports.report import ReportSummary
    from xpoint.runtime import resolve_device


def __getattr__(name: str) -> Any:
    if name in _CALLABLE_MODULES:
        return _importlib.import_module(f"xpoint.{name}")  # bound (callable) by _Package
    return _lazy_attribute("xpoint", _LAZY, globals(), name)


_NOT_PUBLIC = {"Any", "TYPE_CHECKING", "annotations"}
"""Names this file binds for itself (typing, the __future__ import), left out of `dir(xpoint)`."""


def __dir__() -> list[str]:
    return sorted((set(globals()) - _NOT_PUBLIC) | set(_LAZY) | set(_CALLABLE_MODULES))


__all__ = [
    "AFFORDANCES",
    "CATEGORY_AFFORDANCES",
    "CLASS_NAMES",
    "NO_LABEL",
    "AuditResult",
    "AuditSummary",
    "Checkpoint",
    "CheckpointError",
    "DataError",
    "Explainer",
    "Explanation",
    "ProjectionRecord",
    "ReportSummary",
    "UsageError",
    "XPointError",
    "__version__",
    "audit",
    "build_report",
    "evaluate",
    "load",
    "load_shape",
    "project",
    "resolve_device",
    "resume",
    "train",
]
