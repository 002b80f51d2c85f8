"""Data-parallel training on torch.distributed: ``torchrun --nproc_per_node=N -m xpoint train``.

torchrun (or any launcher that sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``
and ``MASTER_PORT``; multi-node through torchrun's rendezvous) starts N copies of the command.
`init_distributed` joins them into one process group — ``nccl`` when the processes run on CUDA
(each on ``cuda:LOCAL_RANK``), ``gloo`` on the CPU — and without those variables everything
stays single-process and nothing here changes behaviour.

What a distributed `xpoint train` does (`xpoint.train.train` calls these hooks):

* **Model**: `wrap_model` puts the model in `DistributedDataParallel` (gradients averaged over
  ranks after every backward), optionally converting BatchNorm to `SyncBatchNorm` first (CUDA
  only: PyTorch's SyncBatchNorm has no CPU kernel). Checkpoints hold the unwrapped model.
* **Data**: `ShardSampler` gives every rank a disjoint shard of each epoch's permutation; the
  permutation depends only on (seed, epoch), the shard only on (rank, world size). The global
  batch is ``train.batch_size``; each rank takes ``batch_size // world_size`` shapes per step.
* **Validation**: `evaluate_distributed` predicts a shard per rank (`shard`: batch ``b`` of
  the single-process reading on rank ``b % world``), gathers the per-point scores on every
  rank in dataset order and computes the metrics once over all shapes: the same numbers as a
  single-process evaluation with the same batch size.
* **Files**: only rank 0 writes (config, metrics log, checkpoints, the self-check) and logs; a
  barrier after each epoch's writes keeps the ranks together, so a run killed at any time
  resumes from the last epoch every rank finished.
* **Prototype push** (`xpoint.models.push`, also `xpoint project` under torchrun): each rank
  streams only its shard of the projection set (`shard`: whole batches, batch ``b`` on rank
  ``b % world``);
  after each pass the per-prototype running top-k's are merged exactly
  (`xpoint.models.topk.RunningTopK.all_gather_merge`: the same entries and tie-breaking as
  one pass over all shapes) and the refit statistics and histograms are summed
  (`sum_over_ranks_`), so every rank pushes and refits the same prototypes. The last-layer
  phase and the prototype health check (dead / duplicate prototypes) run unsharded on every
  rank; `broadcast_module` then copies rank 0's model to all ranks.
* **Resume**: every rank loads ``last.pt``; each rank's RNG states are gathered into it
  (``extra["rank_rng"]``) and restored per rank, so a resumed run continues exactly.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Sampler

from xpoint.errors import UsageError

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.metrics import Thresholds

log = logging.getLogger("xpoint")

__all__ = [
    "DistContext",
    "ShardSampler",
    "all_gather_objects",
    "barrier",
    "broadcast_module",
    "context",
    "evaluate_distributed",
    "init_distributed",
    "launched_by_torchrun",
    "pick_owned_rows",
    "shard",
    "shutdown",
    "sum_over_ranks_",
    "train_loader",
    "wrap_model",
]


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: rank, world size, local rank and the backend (None: single)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        """True inside an initialised process group (even of one process)."""
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_by_torchrun() -> bool:
    """True when the environment holds a launcher's RANK and WORLD_SIZE."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def context() -> DistContext:
    """The current process group's context (single-process when none is initialised)."""
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()):
        return DistContext()
    return DistContext(
        rank=dist.get_rank(),
        world_size=dist.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", dist.get_rank())),
        backend=str(dist.get_backend()),
    )


def _device_for(spec: str, local_rank: int) -> torch.device:
    from xpoint.runtime import resolve_device

    device = resolve_device(spec)
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))
    return device


def init_distributed(device_spec: str = "auto") -> tuple[DistContext, torch.device]:
    """Join the process group when launched by torchrun; return the context and this rank's device.

    Without a launcher's environment this is `resolve_device(device_spec)` and a single-process
    context. Under torchrun, `auto`/`cuda` picks ``cuda:LOCAL_RANK`` and the nccl backend when
    CUDA is available, else the CPU and gloo. Ranks other than 0 log only warnings.
    """
    if not launched_by_torchrun():
        return DistContext(), _device_for(device_spec, 0)
    dist = torch.distributed
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = _device_for(device_spec, local_rank)
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        kwargs: dict[str, Any] = {"device_id": device} if device.type == "cuda" else {}
        dist.init_process_group(backend, **kwargs)
    ctx = context()
    if not ctx.is_main:
        log.setLevel(logging.WARNING)
    return ctx, device


SHUTDOWN_WAIT_S = 120.0
"""How long a rank leaving a run that worked waits for the others to reach `shutdown`."""


def _wait_for_every_rank(dist: Any) -> None:
    """Return once every rank has finished its last collective (or after `SHUTDOWN_WAIT_S`).

    A gloo barrier is not enough: a rank can return from it and tear its connections down while
    another still completes its side of the same barrier, and that one aborts at exit
    ("terminate called without an active exception"). So after the barrier each rank counts
    itself in the rendezvous store (plain request / reply over TCP, no gloo work in flight) and
    leaves only when every rank has: by then no rank has a collective running."""
    import time

    dist.barrier()
    try:
        store = dist.distributed_c10d._get_default_store()
    except (AttributeError, RuntimeError, ValueError):
        return
    world = dist.get_world_size()
    key = "xpoint/shutdown"
    deadline = time.monotonic() + SHUTDOWN_WAIT_S
    count = store.add(key, 1)
    while count < world and time.monotonic() < deadline:
        time.sleep(0.01)
        count = store.add(key, 0)


def shutdown() -> None:
    """Leave the process group (a no-op when single-process).

    On the way out of a run that worked, the ranks first wait for each other
    (`_wait_for_every_rank`): a rank that tears its gloo connections down while another still
    has work in flight from the last collective made that one abort at exit ("terminate called
    without an active exception"; a 2-process push script did so in 5 of 28 runs without any
    wait, and in 1 of 12 on a loaded machine with a barrier alone). When an exception is on its
    way out (`shutdown` is called from `finally`), there is no wait: the other ranks may never
    reach one, and this rank leaving is what lets torchrun stop them."""
    import sys

    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        if sys.exc_info()[0] is None:
            _wait_for_every_rank(dist)
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank (a no-op when single-process)."""
    if context().enabled:
        torch.distributed.barrier()


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's `obj` (picklable), in rank order, on every rank; ``[obj]`` when single."""
    ctx = context()
    if not ctx.enabled:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    torch.distributed.all_gather_object(out, obj)
    return out


class ShardSampler(Sampler[int]):
    """Each rank's shard of a seeded per-epoch permutation of ``range(size)``.

    The permutation is a function of (seed, epoch) only; it is padded by wrapping around to a
    multiple of the world size, and rank r takes positions ``r, r + W, r + 2W, ...``. So every
    rank sees ``ceil(size / W)`` indices and the shards of one epoch cover every index.

    Args:
        size: the dataset length.
        seed: the run's seed.
        rank: this process's rank.
        world_size: W.
        shuffle: False keeps the dataset order (for evaluation).
    """

    def __init__(
        self, size: int, *, seed: int, rank: int, world_size: int, shuffle: bool = True
    ) -> None:
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in a world of size {world_size}")
        self.size, self.seed = int(size), int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.shuffle = shuffle
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def permutation(self) -> list[int]:
        """The epoch's permutation of ``range(size)`` (the same on every rank)."""
        if not self.shuffle:
            return list(range(self.size))
        state = np.random.SeedSequence([self.seed, self.epoch]).generate_state(2, np.uint32)
        generator = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
        return torch.randperm(self.size, generator=generator).tolist()

    def __iter__(self) -> Iterator[int]:
        order = self.permutation()
        total = len(self) * self.world_size
        if order and total > len(order):
            order = (order * (total // len(order) + 1))[:total]
        return iter(order[self.rank : total : self.world_size])

    def __len__(self) -> int:
        return -(-self.size // self.world_size)


def wrap_model(
    model: torch.nn.Module, device: torch.device, sync_bn: bool = False, find_unused: bool = False
) -> Any:
    """`model` in DistributedDataParallel (SyncBatchNorm first when asked); itself when single.

    `find_unused`: some parameters may get no gradient in a step (the prototype head frozen
    during warm-up, `xpoint.prototype_schedule.set_head_trainable`)."""
    ctx = context()
    if sync_bn and device.type != "cuda":
        raise UsageError("--sync-bn needs CUDA: PyTorch's SyncBatchNorm has no CPU implementation")
    if not ctx.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel

    if sync_bn:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=find_unused)


def broadcast_module(module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers into every rank's `module`, in place (a no-op when
    single-process). Used after a prototype push and last-layer phase, which every rank runs
    on the unwrapped model, so the ranks stay bit-identical whatever the kernels did."""
    if not context().enabled:
        return
    with torch.no_grad():
        for tensor in module.state_dict().values():
            torch.distributed.broadcast(tensor, src=0)


def per_rank_batch(batch_size: int) -> int:
    """The shapes per step on each rank for a global batch of `batch_size`."""
    ctx = context()
    if batch_size % ctx.world_size:
        log.warning(
            "train.batch_size %d is not divisible by %d processes; each takes %d",
            batch_size,
            ctx.world_size,
            max(1, batch_size // ctx.world_size),
        )
    if batch_size < ctx.world_size:
        raise UsageError(
            f"train.batch_size {batch_size} is smaller than the {ctx.world_size} processes"
        )
    return batch_size // ctx.world_size


def train_loader(dataset: Any, cfg: Any, generator: Any, device: torch.device) -> tuple[Any, Any]:
    """The training DataLoader and its `ShardSampler` (None when single-process)."""
    from torch.utils.data import DataLoader

    ctx = context()
    common = {
        "num_workers": cfg.data.workers,
        "generator": generator,
        "pin_memory": device.type == "cuda",
        "persistent_workers": False,
    }
    if not ctx.enabled:
        batch = cfg.train.batch_size
        loader = DataLoader(
            dataset, batch_size=batch, shuffle=True, drop_last=len(dataset) > batch, **common
        )
        return loader, None
    batch = per_rank_batch(cfg.train.batch_size)
    sampler = ShardSampler(
        len(dataset), seed=cfg.seed, rank=ctx.rank, world_size=ctx.world_size, shuffle=True
    )
    loader = DataLoader(
        dataset, batch_size=batch, sampler=sampler, drop_last=len(sampler) > batch, **common
    )
    return loader, sampler


def _shard(size: int, ctx: DistContext, batch_size: int = 1) -> list[int]:
    """Rank r's indices: the batches ``r, r + W, ...`` of `batch_size` consecutive indices."""
    chunks = range(0, int(size), max(1, int(batch_size)))
    mine = chunks[ctx.rank :: ctx.world_size]
    return [i for start in mine for i in range(start, min(start + batch_size, size))]


def shard(size: int, batch_size: int = 1) -> list[int]:
    """This rank's indices of a dataset of `size` (all of them when single).

    The dataset is cut into batches of `batch_size` consecutive indices, as one process reads
    it, and batch ``b`` goes to rank ``b % W``; so every batch a rank runs is a batch one
    process runs, and a model whose float rounding depends on the batch's other members
    still gives each shape bit-identical outputs. With `batch_size` 1: shape ``i`` on rank
    ``i % W``."""
    return _shard(int(size), context(), batch_size)


def sum_over_ranks_(*tensors: torch.Tensor) -> None:
    """Replace each tensor, in place, by its sum over the ranks (a no-op when single).

    The ranks' tensors are gathered and added in rank order on every rank, so every rank gets
    bit-identical sums whatever the backend's reduction order (integer counts sum exactly;
    float sums differ from one process's running sum only by the order of additions)."""
    ctx = context()
    if not ctx.enabled or ctx.world_size == 1:
        return
    gathered = all_gather_objects([t.detach().cpu() for t in tensors])
    with torch.no_grad():
        for i, tensor in enumerate(tensors):
            total = gathered[0][i].clone()
            for part in gathered[1:]:
                total += part[i]
            tensor.copy_(total.to(tensor.device))


def pick_owned_rows(values: torch.Tensor, owned: torch.Tensor) -> None:
    """Row j of `values` from the rank that computed it, in place, on every rank.

    Args:
        values: (P, ...) rows, meaningful on this rank where `owned` is True.
        owned: (P,) bool; at most one rank owns a row (rows nobody owns keep rank 0's value).
    """
    ctx = context()
    if not ctx.enabled or ctx.world_size == 1:
        return
    parts = all_gather_objects((values.detach().cpu(), owned.detach().cpu().bool()))
    out = parts[0][0].clone()
    for rows, mask in reversed(parts):
        out[mask] = rows[mask]
    with torch.no_grad():
        values.copy_(out.to(values.device))


def evaluate_distributed(
    model: Any,
    dataset: Any,
    *,
    batch_size: int = 16,
    device: Any = "cpu",
    thresholds: Thresholds = "code",
    progress: bool = True,
) -> dict[str, Any]:
    """`xpoint.evaluate.evaluate_model` with the shapes sharded over the ranks.

    Rank r predicts the batches ``r, r + W, ...`` of `batch_size` consecutive shapes (`shard`:
    the batches one process predicts, so each shape's scores are bit-identical to its); the
    predictions are gathered on every rank and put back in dataset order, then the metrics are
    computed once over all shapes (every rank gets the same dict). An
    `xpoint.evaluate.AnnotatedPoints` dataset works the same way (each shape's scores are
    carried to its annotated points before gathering). Single-process:
    exactly `evaluate_model`.
    """
    from torch.utils.data import Subset

    from xpoint.evaluate import dataset_metrics, evaluate_model, predict

    ctx = context()
    inner = getattr(model, "module", model)
    if not ctx.enabled or ctx.world_size == 1:
        return evaluate_model(
            inner,
            dataset,
            batch_size=batch_size,
            device=device,
            thresholds=thresholds,
            progress=progress,
        )
    indices = _shard(len(dataset), ctx, batch_size)  # whole batches of one process's reading
    part = None
    if indices:
        scores, targets, extra = predict(
            inner,
            Subset(dataset, indices),
            batch_size=batch_size,
            device=device,
            progress=progress and ctx.is_main,
        )
        part = (indices, scores, targets, extra)
    parts = [p for p in all_gather_objects(part) if p is not None]
    return dataset_metrics(inner, dataset, _merge(parts, len(dataset)), thresholds=thresholds)


def _merge(parts: Sequence[Any], size: int) -> tuple[Any, Any, dict[str, Any]]:
    """Put the ranks' (indices, scores, targets, extra) back into dataset order."""
    order = np.concatenate([np.asarray(p[0]) for p in parts])
    place = np.argsort(order, kind="stable")
    if len(order) != size or not np.array_equal(order[place], np.arange(size)):
        raise RuntimeError("evaluate_distributed: the ranks' shards do not cover the dataset")
    scores = np.concatenate([p[1] for p in parts])[place]
    targets = np.concatenate([p[2] for p in parts])[place]
    probs = None if parts[0][3]["probs"] is None else np.concatenate([p[3]["probs"] for p in parts])
    extra: dict[str, Any] = {
        "probs": None if probs is None else probs[place],
        "shape_ids": [s for p in parts for s in p[3]["shape_ids"]],
        "categories": [c for p in parts for c in p[3]["categories"]],
    }
    for key in ("shape_ids", "categories"):
        if len(extra[key]) == size:
            extra[key] = [extra[key][i] for i in place]
    return scores, targets, extra


def gather_rng_states(state: Any) -> list[Any]:
    """Every rank's RNG state dict (for `last.pt`), in rank order."""
    return all_gather_objects(state)


def rank_rng_state(extra: Any, fallback: Any) -> Any:
    """This rank's saved RNG state from a checkpoint's `extra`, else `fallback` (rank 0's)."""
    ctx = context()
    states = extra.get("rank_rng") if isinstance(extra, dict) else None
    if ctx.enabled and isinstance(states, list) and len(states) == ctx.world_size:
        return states[ctx.rank]
    return fallback
