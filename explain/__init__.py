"""explain: prototype projection, explanations and audits (builds on xpoint).

Public API (imported lazily, so `import explain` and `xpoint --help` do not load torch):

- `project_prototypes(model, dataset, ...) -> ProjectionResult`, `apply_projection(ckpt, result)`
  (`xpoint.explain.projection`)
- `explain_shape(model, ckpt, shape, ...) -> Explanation`, `summary_text(expl)`
  (`xpoint.explain.explanation`)
- `Explanation`, `TrainingExample` (`xpoint.explain.types`)
"""

from __future__ import annotations

from typing import Any

from xpoint.lazy import lazy_attribute as _lazy_attribute

_EXPORTS = {
    "ProjectionResult": "xpoint.explain.projection",
    "apply_projection": "xpoint.explain.projection",
    "fit_truncated_normal": "xpoint.models.refit",
    "project_prototypes": "xpoint.explain.projection",
    "explain_shape": "xpoint.explain.explanation",
    "summary_text": "xpoint.explain.explanation",
    "Explanation": "xpoint.explain.types",
    "TrainingExample": "xpoint.explain.types",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    return _lazy_attribute("xpoint.explain", _EXPORTS, globals(), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
