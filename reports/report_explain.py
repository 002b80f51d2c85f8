"""Explanations for a report, a batch of shapes at a time, one bad shape never stopping the rest.

    explainer = ReportExplainer(model, ckpt, path=..., sha256=..., top_k=3, device="cpu")
    for src, result, seconds in explainer.explain(sources, loaded_shapes):
        ...   # result: an Explanation, or the exception that shape raised

The batch goes to `xpoint.explain.explanation.explain_shapes` (one forward pass for the batch)
when the explain library has it; otherwise each shape goes through `explain_shape`. On this
model and machine the batched *forward* alone is worth little (measured with the shipped model,
512 points, one thread: 6.8 ms per shape at batch 1, 4.3 ms at batch 16), while everything
else of an explanation (preprocessing, the assembly) is per shape either way; the switch is
this module only.

`preparation` is the part of an explanation that needs no model (cleaning, resampling, the
scene checks; `report_prepare`), so that the report can prepare the next batch in a thread
while this one runs through the model.

The checkpoint's SHA-256 is computed once per report and written into every explanation's
`model` record (instead of once per shape by the explain library); the familiarity calibration
is looked up once, in the disk cache of `xpoint.explain.familiarity`.
"""

from __future__ import annotations

import contextlib
import inspect
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from xpoint.errors import UsageError
from xpoint.reports.report_prepare import Preparation

BATCH_SIZE = 16
"""Shapes explained together (the forward pass of `explain_shapes`)."""


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with `n` torch threads, restoring the caller's count afterwards.

    One small forward pass per batch does not gain from threads that wait for each other (and
    the rendering processes need the other cores)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _accepts(fn: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


class ReportExplainer:
    """Explains the report's shapes with one model (see the module docstring)."""

    def __init__(
        self,
        model: Any,
        ckpt: Mapping[str, Any],
        *,
        path: str | None,
        sha256: str,
        top_k: int,
        device: Any,
        seed: int,
        up: str | None = None,
        up_model: str | None = None,
        explain: Callable[..., Any] | None = None,
    ):
        from xpoint.explain import explanation

        self.model = model
        self.ckpt = {k: v for k, v in ckpt.items() if k != "path"}  # no per-shape hashing
        self._calibrate = ckpt if explain is None else None  # once, with the path (see explain)
        self.path, self.sha256 = path, sha256
        self.single = explain or explanation.explain_shape
        self.batched = None if explain is not None else getattr(explanation, "explain_shapes", None)
        self.preparer = (
            None if explain is not None else getattr(explanation, "prepare_shapes", None)
        )
        self.kwargs: dict[str, Any] = {"top_k": top_k, "device": device, "seed": seed}
        if up is not None:
            if not _accepts(self.single, "up"):
                raise UsageError("up: this version of xpoint.explain has no orientation option")
            self.kwargs["up"] = up
        if up_model is not None:
            if not _accepts(self.single, "up_model"):
                raise UsageError("up_model: this version of xpoint.explain has no up-axis model")
            self.kwargs["up_model"] = up_model

    def explain(
        self, sources: Sequence[Any], shapes: Sequence[Any]
    ) -> list[tuple[Any, Any, float]]:
        """(source, Explanation or the exception raised, seconds) per shape, in order."""
        self._warm_calibration()
        if self.batched is not None and len(shapes) > 1:
            t0 = time.perf_counter()
            try:
                expls = self.batched(
                    self.model,
                    self.ckpt,
                    list(shapes),
                    indices=[s.index for s in sources],
                    **self.kwargs,
                )
            except Exception:  # find the shape that fails: one at a time
                pass
            else:
                dt = (time.perf_counter() - t0) / len(shapes)
                return [(s, self._stamp(e), dt) for s, e in zip(sources, expls)]
        return [self._one(src, shape) for src, shape in zip(sources, shapes)]

    def preparation(self) -> Preparation | None:
        """How a shape is prepared for this model (`report_prepare.Preparation`), or None with
        a custom explain function (its shapes go to it as read). Needs no model."""
        if self.preparer is None:
            return None
        options = {k: v for k, v in self.kwargs.items() if k != "device"}
        return Preparation(self.preparer, self.ckpt, options)

    def _warm_calibration(self) -> None:
        """The model's familiarity calibration, once per model and process, looked up with the
        checkpoint's path (the disk cache is named by the file's hash; the shapes' `ckpt` has
        no path), so a report does not calibrate again in every run."""
        if self._calibrate is None:
            return
        from xpoint.explain.familiarity import calibration_for

        ckpt, self._calibrate = self._calibrate, None
        calibration_for(self.model, ckpt)

    def _one(self, src: Any, shape: Any) -> tuple[Any, Any, float]:
        t0 = time.perf_counter()
        try:
            expl = self.single(self.model, self.ckpt, shape, index=src.index, **self.kwargs)
        except Exception as exc:
            return src, exc, time.perf_counter() - t0
        return src, self._stamp(expl), time.perf_counter() - t0

    def _stamp(self, expl: Any) -> Any:
        """The report's checkpoint path and hash in the explanation's model record (the typed
        record when the explanation has one, and its JSON)."""
        record = getattr(expl, "model", None)
        if record is not None and hasattr(record, "sha256"):
            record.path, record.sha256 = self.path, self.sha256
        model = (expl.data or {}).get("model")
        if isinstance(model, dict):
            model["path"], model["sha256"] = self.path, self.sha256
        return expl
