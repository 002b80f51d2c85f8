"""xpoint: interpretable affordance detection on 3D point clouds with probabilistic prototypes.

One public namespace. The core (data, models, training, evaluation) is `xpoint.*`; two layers
build on it: `xpoint.explain` (projection, explanations, audits) and `xpoint.reports` (PNG and
HTML); `xpoint.cli` sits on top. Imports run one way: cli -> reports -> explain -> core.

In the repository the two layers live in the top-level folders `explain/` and `reports/` (the
project's layout); an installed xpoint maps them to `xpoint/explain` and `xpoint/reports`
(`pyproject.toml`, `package-dir`). Run straight from a checkout, without installing, the
folders are found through `__path__` below.
"""

from pathlib import Path as _Path

from xpoint.affordances import AFFORDANCES, CATEGORY_AFFORDANCES, CLASS_NAMES, NO_LABEL
from xpoint.errors import CheckpointError, DataError, UsageError, XPointError

_ROOT = _Path(__file__).resolve().parent.parent
if (_ROOT / "pyproject.toml").is_file() and (_ROOT / "explain" / "__init__.py").is_file():
    # A source checkout: `xpoint.explain` and `xpoint.reports` are the folders beside this one.
    __path__.append(str(_ROOT))  # noqa: F821 (the package's own __path__)

__version__ = "0.1.0"

__all__ = [
    "AFFORDANCES",
    "CATEGORY_AFFORDANCES",
    "CLASS_NAMES",
    "NO_LABEL",
    "CheckpointError",
    "DataError",
    "UsageError",
    "XPointError",
    "__version__",
]
