"""The settings of an explanation, checked without loading torch.

`xpoint explain` checks its flags with `ExplainOptions.check` before anything heavy is imported,
so its rendering processes can start while this process loads torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from xpoint.data.orient import check_up
from xpoint.errors import UsageError, check_at_least, check_in_range


@dataclass
class ExplainOptions:
    """The settings of `xpoint.explain.explanation.explain_shapes` (see its docstring)."""

    up: str = "y"
    top_k: int = 3
    min_fraction: float = 0.02
    familiarity: float | None = None
    remove_outliers: bool = False
    remove_plane: bool = False
    largest_cluster: bool = False
    sample_points: int = 10000
    seed: int = 0
    command: str | None = None
    up_model: Any = None

    def check(self) -> None:
        """ValueError (UsageError) naming the parameter for an invalid setting."""
        check_up_or_raise(self.up)
        if self.up_model is not None and self.up != "auto":
            raise UsageError("up_model is used only with up='auto'", parameter="up_model")
        check_at_least("top_k", self.top_k, 1)
        check_in_range("min_fraction", self.min_fraction, 0.0, 1.0, high_open=True)
        check_in_range("familiarity", self.familiarity, 0.0, 1.0)
        check_at_least("sample_points", self.sample_points, 16)


def check_up_or_raise(up: str) -> str:
    """`up` when valid, else a UsageError naming the choices."""
    try:
        return check_up(up)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
