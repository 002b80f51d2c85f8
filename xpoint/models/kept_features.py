"""A projection set whose forward passes run once: the later passes replay kept features.

    kept = KeptFeatures(dataset, max_bytes=1 << 30)
    for index, labels, out in _batches(model, kept, ...):  # the model; features kept
        ...
    push / refit the prototypes
    for index, labels, out in _batches(model, kept, ...):  # model.from_features(kept)
        ...

The passes of a projection (`xpoint.explain.projection`: before, refit, after) change only the
prototype layer (anchors, mu, sigma); the backbone and add-on layer stay as they are. So every
pass after the first gets the same features for the same batches, and its outputs are the
prototype layer and head on them: `XPointNet.from_features`, the operations of `forward` after
the add-on layer, on the same tensors, so the same numbers as a forward pass (tested). The
labels come with them, so the set is read once too.

The features and labels are kept while all of them fit `max_bytes` (B N (D + 18) numbers per
batch, on the model's device); a larger set is read and run through the model in every pass,
as before. A replay with another batch size, or of a first pass that did not finish, also runs
the model.

`features_of(indices)` hands out the kept features of a few shapes (the familiarity
calibration's, `xpoint.explain.familiarity.calibrate_on_dataset`) when they are what a forward
pass of exactly those shapes as one batch gives: every backbone's per-shape outputs are the
same bits whatever the other shapes of a batch of the same size (tested for each backbone, with
one intra-op thread; with two, up to float rounding: ~1e-8 measured), not across batch sizes,
so only shapes whose kept batch had as many shapes as asked qualify.

`descriptors_of(indices)` hands out small per-shape summaries of the first pass through the
model (the shape test's descriptors, `xpoint.explain.shape_familiarity.watch_descriptors`,
S x (D + G) numbers, kept whatever `max_bytes`): `watch(model)` is a context manager, active
while the model runs, that gives a function of a batch's features (B, N, D) -> {name: (B, d)},
read right after the model's forward pass on that batch (so a forward hook it installs has seen
that batch). They are those of the batch compositions of the first pass, so they may differ from
a forward pass of other batches by float rounding.

`side` (`xpoint.models.push.SideWork`) sees the model inputs of every batch of the first pass
and runs its own forward passes while that pass waits for its reader (a projection's shape-test
copies, `xpoint.explain.shape_familiarity.TurnedCopies`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from xpoint.models.push import SideWork

DEFAULT_MAX_BYTES = 1 << 30
"""Features and labels kept by default (1 GiB: 1,000 shapes of 2,048 points at D = 128 do not
fit and run the model in every pass; at the 512 points of the cpu presets they take 170 MB)."""

Summarise = Callable[[Tensor], Mapping[str, Tensor]]
"""A batch's features (B, N, D) -> {name: (B, d)} per-shape summaries (`KeptFeatures.watch`)."""


class KeptFeatures:
    """A map-style dataset (the wrapped one's items) whose passes replay kept features."""

    def __init__(
        self,
        dataset: Any,
        max_bytes: int = DEFAULT_MAX_BYTES,
        watch: Callable[[Any], AbstractContextManager[Summarise]] | None = None,
        side: SideWork | None = None,
    ) -> None:
        self.dataset = dataset
        self.side = side
        self.max_bytes = int(max_bytes)
        self.watch = watch
        self._summaries: dict[int, Mapping[str, Tensor]] | None = None
        self.batch_size: int | None = None
        self.kept: list[tuple[Tensor, Tensor, Tensor]] | None = None
        self.forward_passes = 0
        self.replays = 0
        self._where: dict[int, tuple[int, int]] | None = None
        self._cosine: list[Tensor] | None = None
        self._cosine_anchors: Tensor | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> Any:
        return self.dataset[i]

    @property
    def path(self) -> Any:
        """The wrapped dataset's `path` (None when it has none)."""
        return getattr(self.dataset, "path", None)

    def feature_batches(
        self,
        model: Any,
        batch_size: int,
        device: Any,
        desc: str,
        progress: bool,
        *,
        forward: Callable[..., Iterable[tuple[Tensor, Tensor, Any]]],
        outputs: str = "model",
    ) -> Iterator[tuple[Tensor, Tensor, Any]]:
        """The batches of `forward` (`xpoint.models.push._model_batches`) over the dataset:
        through the model the first time, replayed from the kept features afterwards.

        outputs: what a replay computes (the model computes everything): "model" (the whole
            `ModelOutput`), "cosine" (only the cosines to the anchors, the refit's; kept for a
            later "prototypes" replay while they fit), "prototypes" (cosine, log density,
            activations, no logits: the cases after projection; from the kept cosines when
            the anchors have not moved since)."""
        if outputs not in ("model", "cosine", "prototypes"):
            raise ValueError(
                f"feature_batches: outputs must be model, cosine or prototypes: {outputs}"
            )
        if self.kept is not None and self.batch_size == batch_size:
            yield from self._replay(model, desc, progress, outputs)
            return
        record: list[tuple[Tensor, Tensor, Tensor]] | None = (
            [] if self.max_bytes > 0 and hasattr(model, "from_features") else None
        )
        size = 0
        summaries: dict[int, Mapping[str, Tensor]] | None = (
            {} if self.watch is not None and self._summaries is None else None
        )

        def keep(index: Tensor, labels: Tensor, features: Tensor) -> None:
            nonlocal record, size
            if summaries is not None and summarise is not None:
                rows = summarise(features)
                for r, i in enumerate(index.tolist()):
                    summaries[int(i)] = {k: v[r] for k, v in rows.items()}
            if record is None:
                return
            size += sum(t.numel() * t.element_size() for t in (index, labels, features))
            if size <= self.max_bytes:
                record.append((index, labels, features))
            else:  # too large: drop what was kept, every pass runs the model
                record = None

        self.forward_passes += 1
        with contextlib.ExitStack() as stack:  # the watch is active while the model runs
            summarise: Summarise | None = (
                stack.enter_context(self.watch(model))
                if summaries is not None and self.watch is not None
                else None
            )
            side = self.side if self.forward_passes == 1 else None  # the first pass only
            yield from forward(
                model, self.dataset, batch_size, device, desc, progress, keep=keep, side=side
            )
        if summaries is not None:  # the pass ran to its end
            self._summaries = summaries
        if record is not None:  # the pass ran to its end and everything fitted
            self.kept, self.batch_size, self._where = record, batch_size, None

    def descriptors_of(self, indices: Sequence[int]) -> dict[str, Tensor] | None:
        """{name: (len(indices), d)} the summaries `watch` gave of these dataset indices in the
        first finished pass through the model, in that order; None without a `watch`, before
        such a pass, or when one of them was not in it (another rank's shard)."""
        if self._summaries is None or not indices:
            return None
        rows = [self._summaries.get(int(i)) for i in indices]
        if any(r is None for r in rows):
            return None
        names = list(rows[0])  # type: ignore[arg-type]
        return {k: torch.stack([r[k] for r in rows]) for k in names}  # type: ignore[index]

    def features_of(self, indices: Sequence[int]) -> Tensor | None:
        """(len(indices), N, D) the kept features of these dataset indices, in that order, when
        each of them was kept from a batch of exactly len(indices) shapes (so the features are
        those of a forward pass of these shapes as one batch); otherwise None."""
        if self.kept is None:
            return None
        if self._where is None:
            self._where = {
                int(i): (b, r)
                for b, (index, _, _) in enumerate(self.kept)
                for r, i in enumerate(index.tolist())
            }
        rows = []
        for i in indices:
            at = self._where.get(int(i))
            if at is None or self.kept[at[0]][2].shape[0] != len(indices):
                return None
            rows.append(self.kept[at[0]][2][at[1]])
        return torch.stack(rows) if rows else None

    def _replay(
        self, model: Any, desc: str, progress: bool, outputs: str = "model"
    ) -> Iterator[tuple[Tensor, Tensor, Any]]:
        from xpoint.distributed import context
        from xpoint.models.push import stats_side
        from xpoint.progress import progress as progress_bar

        assert self.kept is not None
        self.replays += 1
        kept = self.kept
        progress = progress and context().is_main  # as `_model_batches`: rank 0's bar only
        iterable = (
            progress_bar(kept, desc=desc, total=len(kept), unit="batch") if progress else kept
        )
        protos = getattr(model, "prototypes", None)
        if protos is None:
            outputs = "model"
        cosines = self._kept_cosines(protos) if outputs == "prototypes" else None
        record = self._cosine_record(protos) if outputs == "cosine" else None
        for b, (index, labels, features) in enumerate(iterable):
            with torch.inference_mode():
                if outputs == "model":
                    out = model.from_features(features)
                else:
                    out = _prototype_outputs(
                        model, features, None if cosines is None else cosines[b], outputs
                    )
            if record is not None:
                record.append(out.cosine)
            yield stats_side(index, labels, out, features.device)
        if record is not None and self._fits(record):
            self._cosine = record

    def _cosine_record(self, protos: Any) -> list[Tensor]:
        """A fresh list for this replay's cosines, tied to the anchors they were computed with."""
        self._cosine = None
        self._cosine_anchors = protos.anchors.detach().clone()
        return []

    def _kept_cosines(self, protos: Any) -> list[Tensor] | None:
        """The cosines of the last "cosine" replay, if the anchors are still the same."""
        if self._cosine is None or self._cosine_anchors is None:
            return None
        if not torch.equal(self._cosine_anchors, protos.anchors.detach()):
            return None
        return self._cosine

    def _fits(self, cosines: list[Tensor]) -> bool:
        """Whether the kept features, labels and these cosines fit `max_bytes` together."""
        assert self.kept is not None
        held = sum(t.numel() * t.element_size() for batch in self.kept for t in batch)
        return held + sum(t.numel() * t.element_size() for t in cosines) <= self.max_bytes


def _prototype_outputs(model: Any, features: Tensor, cosine: Tensor | None, outputs: str) -> Any:
    """A `ModelOutput` with the prototype layer's parts that a pass needs (the same operations
    as `XPointNet.from_features`, in the same precision region); logits None."""
    from xpoint.models.xpointnet import ModelOutput
    from xpoint.precision import fp32_region

    protos = model.prototypes
    with fp32_region(features.device):
        if cosine is None:
            cosine = protos.cosine(features)
        if outputs == "cosine":
            return ModelOutput(None, features, None, cosine, None)  # type: ignore[arg-type]
        log_density = protos.log_density(cosine)
        return ModelOutput(None, features, torch.exp(log_density), cosine, log_density)  # type: ignore[arg-type]


__all__ = ["DEFAULT_MAX_BYTES", "KeptFeatures"]
