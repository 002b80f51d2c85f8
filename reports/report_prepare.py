"""Reading and preparing a report's shapes ahead of the model (the report's read-ahead thread).

    recipe = explainer.preparation()          # what preparing needs, no model
    ready = read_one(src, recipe)             # a PreparedShape, or a ShapeFailure

Preparing a shape (`xpoint.explain.preparation.prepare_shapes`: the scene checks, cleaning and
resampling) needs no model, so a thread of the report's process does it for the next batch while
this one runs through the model (`xpoint.reports.report`). A failure is returned, not raised,
as a `ShapeFailure` that names its stage.
"""

from __future__ import annotations

import errno as _errno
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from xpoint.errors import XPointError
from xpoint.reports.report_shapes import ShapeSource, load_source

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.data.shapes import OpenSplits


NO_SPACE = (_errno.ENOSPC, _errno.EDQUOT)
"""The errno values of a full disk (or quota)."""


def is_no_space(exc: BaseException) -> bool:
    """Whether `exc` says the disk (or the quota) is full."""
    return isinstance(exc, OSError) and exc.errno in NO_SPACE


def reason(exc: BaseException) -> str:
    """One line for a failure: xpoint's own errors as their message, others with their type."""
    text = " ".join(str(exc).split())
    if isinstance(exc, XPointError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class ShapeFailure(Exception):
    """A shape that could not be read (`stage` "reading") or prepared ("explaining": explaining
    it would have failed the same way), with the reason as one line."""

    def __init__(self, stage: str, reason: str, errno: int | None = None):
        super().__init__(f"{stage}: {reason}")
        self.stage, self.reason, self.errno = stage, reason, errno

    @property
    def no_space(self) -> bool:
        """The disk (or the quota) was full."""
        return self.errno in NO_SPACE

    @classmethod
    def of(cls, stage: str, exc: BaseException) -> ShapeFailure:
        code = exc.errno if isinstance(exc, OSError) else None
        return cls(stage, reason(exc), code)


@dataclass(frozen=True)
class Preparation:
    """How a shape is prepared for the model: `prepare` (`prepare_shapes`) with the model's
    checkpoint (it reads the config) and the explanation's options (`top_k`, `seed`, `up`, ...;
    not the device)."""

    prepare: Callable[..., list[Any]]
    ckpt: Mapping[str, Any]
    options: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, src: ShapeSource, shape: Any) -> Any:
        """`shape` (a `LoadedShape`) prepared for the model: a `PreparedShape`."""
        return self.prepare(self.ckpt, [shape], indices=[src.index], **self.options)[0]


def read_one(
    src: ShapeSource, preparation: Preparation | None, splits: OpenSplits | None = None
) -> Any:
    """The shape of `src` read and, with a `preparation`, prepared (None: the `LoadedShape` as
    read, for an explain function of the caller's); a `ShapeFailure` where either failed.
    `splits`: the `.h5` files kept open between shapes."""
    try:
        shape = load_source(src, splits)
    except Exception as exc:
        return ShapeFailure.of("reading", exc)
    if preparation is None:
        return shape
    try:
        return preparation(src, shape)
    except Exception as exc:
        return ShapeFailure.of("explaining", exc)


__all__ = ["NO_SPACE", "Preparation", "ShapeFailure", "is_no_space", "read_one", "reason"]
