"""Training: epochs, validation with the benchmark's metrics, best.pt / last.pt, exact resume.

    summary = train(cfg, "data/synth", "runs/pn2-proto")        # DIR/train.h5 + DIR/val.h5
    summary = train(cfg, "data/synth", "runs/pn2-proto", resume=True)

A run folder holds:

- `config.yaml`: the resolved config (written first),
- `metrics.jsonl`: one JSON object per finished epoch (`epoch`, `train` losses, `val` mAP / mIoU /
  mAUC / MSE_sum / MSE_mean (fractions), `seconds`, `lr`, `best`),
- `last.pt`: the model after the latest finished epoch plus everything resume needs (optimizer,
  scheduler, epochs done, the RNG states of torch / NumPy / Python / the loader's generator, the
  best metric so far),
- `best.pt`: the model of the epoch with the best validation mAP (`>=` like the benchmark, so a
  tie goes to the later epoch), with its full validation metrics.

Every file is written atomically. Resuming continues after the last finished epoch and, on the
CPU, gives bit-identical weights to an uninterrupted run: shuffling comes from a seeded
`torch.Generator` whose state is saved, augmentation is a function of (seed, epoch, shape), and
the global RNG states are restored.

Data: `data` is a folder holding `train.h5` and `val.h5`, or one `.h5` file. For one file, a
share `cfg.data.val_fraction` (10 % by default) of every category is held out for validation,
chosen with `cfg.seed` (`holdout_split`). Validation numbers are on val; the 3D-AffordanceNet
test split is unreleased.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from xpoint.errors import UsageError

log = logging.getLogger("xpoint")

RESUME_FREE_KEYS: frozenset[str] = frozenset({"data.workers"})
"""Config keys that may differ on resume: they change speed, never results."""


@dataclass
class _Splits:
    """Where the training and validation shapes come from."""

    train_file: Path
    val_file: Path
    train_indices: list[int] | None
    """None: every shape of `train_file` (up to `max_train_shapes`)."""
    val_indices: list[int] | None
    holdout: dict[str, Any] | None
    """How a single file was split (fraction, seed, counts), or None for a folder."""
    select_indices: list[int] | None = None
    """Shapes of `train_file` held out for selection (never trained on); None: select on val."""
    selection: dict[str, Any] | None = None
    """How the selection holdout was carved (fraction, seed, counts, indices)."""


# --- data ---------------------------------------------------------------------------------------


def holdout_split(
    categories: Sequence[str], fraction: float, seed: int
) -> tuple[list[int], list[int]]:
    """Split shape indices into train and validation, stratified per category.

    For every category (in sorted order) its shapes are permuted with one
    `numpy.random.default_rng(seed)` and the first `round(fraction * n)` go to validation, at
    least one and at most `n - 1` when the category has two or more shapes (a single shape stays
    in train).

    Args:
        categories: the category of each of S shapes.
        fraction: the share held out, in (0, 1).
        seed: seeds the permutation.

    Returns:
        `(train_indices, val_indices)`, each sorted.
    """
    import numpy as np

    if not 0.0 < fraction < 1.0:
        raise UsageError(f"data.val_fraction must be in (0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    by_category: dict[str, list[int]] = {}
    for index, category in enumerate(categories):
        by_category.setdefault(str(category), []).append(index)
    train_idx: list[int] = []
    val_idx: list[int] = []
    for category in sorted(by_category):
        members = np.asarray(by_category[category], dtype=np.int64)
        order = rng.permutation(members)
        n = len(members)
        k = 0 if n < 2 else min(n - 1, max(1, round(fraction * n)))
        val_idx.extend(int(i) for i in order[:k])
        train_idx.extend(int(i) for i in order[k:])
    return sorted(train_idx), sorted(val_idx)


def _resolve_data(data: str | os.PathLike[str], cfg: Any) -> _Splits:
    """Find the split files (or split one file) and apply the `max_*_shapes` limits."""
    from xpoint.data.h5 import ShapeDataset
    from xpoint.errors import DataError

    path = Path(data)
    if path.is_dir():
        train_file, val_file = path / "train.h5", path / "val.h5"
        missing = [p.name for p in (train_file, val_file) if not p.is_file()]
        if missing:
            raise DataError(
                f"{path}: missing {', '.join(missing)} (a data folder holds "
                f"train.h5 and val.h5; or pass one .h5 file to hold out "
                f"{cfg.data.val_fraction:.0%} for validation)"
            )
        train_indices = val_indices = None
        holdout = None
        if cfg.data.max_train_shapes is not None:
            count = len(ShapeDataset(train_file))
            train_indices = list(range(min(count, cfg.data.max_train_shapes)))
        if cfg.data.max_val_shapes is not None:
            count = len(ShapeDataset(val_file))
            val_indices = list(range(min(count, cfg.data.max_val_shapes)))
        return _Splits(train_file, val_file, train_indices, val_indices, holdout)
    if not path.exists():
        raise DataError(f"{path}: no such file or folder")
    categories = ShapeDataset(path).categories
    train_indices, val_indices = holdout_split(categories, cfg.data.val_fraction, cfg.seed)
    if not train_indices or not val_indices:
        raise DataError(
            f"{path}: {len(categories)} shapes are too few to hold out a "
            f"validation share; give a folder with train.h5 and val.h5"
        )
    holdout = {
        "fraction": cfg.data.val_fraction,
        "seed": cfg.seed,
        "stratified": "category",
        "train_shapes": len(train_indices),
        "val_shapes": len(val_indices),
    }
    if cfg.data.max_train_shapes is not None:
        train_indices = train_indices[: cfg.data.max_train_shapes]
    if cfg.data.max_val_shapes is not None:
        val_indices = val_indices[: cfg.data.max_val_shapes]
    return _Splits(path, path, train_indices, val_indices, holdout)


_SELECTION_SEED_OFFSET = 7_919
"""The selection holdout is drawn with `seed + this`, so it is not the val split's draw."""


def _carve_selection(splits: _Splits, cfg: Any) -> _Splits:
    """Hold out `cfg.data.select_fraction` of each category of the training shapes for selection
    (`holdout_split` with seed `cfg.seed + _SELECTION_SEED_OFFSET`). Too few shapes to hold any
    out, or a fraction of 0: selection falls back to val (recorded as such)."""
    from xpoint.data.h5 import ShapeDataset

    fraction = cfg.data.select_fraction
    if fraction <= 0:
        splits.selection = {"split": "val", "reason": "data.select_fraction is 0"}
        return splits
    categories = ShapeDataset(splits.train_file).categories
    pool = splits.train_indices if splits.train_indices is not None else range(len(categories))
    pool = list(pool)
    seed = cfg.seed + _SELECTION_SEED_OFFSET
    keep, held = holdout_split([categories[i] for i in pool], fraction, seed)
    if not held or not keep:
        reason = f"{len(pool)} training shapes are too few to hold out 2+ per category"
        log.warning("selecting on val: %s (data.select_fraction %s)", reason, fraction)
        splits.selection = {"split": "val", "reason": reason}
        return splits
    splits.train_indices = [pool[i] for i in keep]
    splits.select_indices = [pool[i] for i in held]
    splits.selection = {
        "split": "selection",
        "fraction": fraction,
        "seed": seed,
        "stratified": "category",
        "train_shapes": len(splits.train_indices),
        "selection_shapes": len(splits.select_indices),
        "indices": splits.select_indices,
    }
    return splits


def _datasets(splits: _Splits, cfg: Any) -> tuple[Any, Any, Any, Any]:
    """(train dataset, val dataset, the underlying train ShapeDataset, val ShapeDataset).

    The val dataset is at the model's input size (the per-epoch log); the final report on val
    is over the annotated points (`xpoint.evaluate.AnnotatedPoints`)."""
    from torch.utils.data import Subset

    from xpoint.data.h5 import ShapeDataset
    from xpoint.data.transforms import Augmentation

    train_base = ShapeDataset(
        splits.train_file,
        num_points=cfg.data.num_points,
        transform=Augmentation(cfg.augment),
        seed=cfg.seed,
    )
    val_base = ShapeDataset(splits.val_file, num_points=cfg.data.num_points, seed=cfg.seed)
    train_ds: Any = (
        train_base
        if splits.train_indices is None
        else Subset(cast(Any, train_base), splits.train_indices)
    )
    val_ds: Any = (
        val_base if splits.val_indices is None else Subset(cast(Any, val_base), splits.val_indices)
    )
    if len(train_ds) == 0:
        raise UsageError(f"{splits.train_file}: no training shapes")
    if len(val_ds) == 0:
        raise UsageError(f"{splits.val_file}: no validation shapes")
    return train_ds, val_ds, train_base, val_base


def _data_provenance(
    splits: _Splits, train_base: Any, val_base: Any, train_len: int, val_len: int
) -> dict[str, Any]:
    """Paths, sha256s, sizes and the data files' own provenance (generator and seed)."""
    from xpoint.runtime import file_sha256

    def describe(path: Path, base: Any, used: int) -> dict[str, Any]:
        source = base.provenance
        keep = {
            key: source[key]
            for key in ("source", "generator", "seed", "split", "categories", "num_points")
            if key in source
        }
        return {
            "path": str(path.resolve()),
            "sha256": file_sha256(path),
            "shapes": used,
            "file_shapes": len(base),
            "file_num_points": base.file_num_points,
            "source": keep,
        }

    train = describe(splits.train_file, train_base, train_len)
    if splits.holdout is not None:  # one file: val is the held-out share of the same file
        val = {**train, "shapes": val_len}
    else:
        val = describe(splits.val_file, val_base, val_len)
    return {
        "train": train,
        "val": val,
        "holdout": splits.holdout,
        "selection": splits.selection,
    }


# --- config and run folder ----------------------------------------------------------------------


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two config dicts, as `key: a -> b`."""
    fa, fb = _flatten(a), _flatten(b)
    diffs = []
    for key in sorted(set(fa) | set(fb)):
        if key in RESUME_FREE_KEYS:
            continue
        if fa.get(key, "<absent>") != fb.get(key, "<absent>"):
            diffs.append(f"{key}: {fa.get(key, '<absent>')!r} -> {fb.get(key, '<absent>')!r}")
    return diffs


def _check_out_dir(out_dir: Path, cfg_dict: dict[str, Any], resume: bool) -> dict[str, Any] | None:
    """Validate the run folder; return the resume checkpoint (with its state) or None."""
    from xpoint.checkpoint import load_checkpoint
    from xpoint.io import holds_only

    last = out_dir / "last.pt"
    if resume:
        if not last.is_file():
            raise UsageError(
                f"{out_dir}: nothing to resume (no last.pt); start the run without --resume"
            )
        ckpt = load_checkpoint(last, allow_resume_state=True)
        if "optimizer" not in ckpt or "epoch" not in ckpt or "rng" not in ckpt:
            raise UsageError(f"{last}: has no training state to resume from")
        diffs = config_differences(ckpt["config"], cfg_dict)
        if diffs:
            raise UsageError(
                f"{out_dir}: cannot resume with a different config (" + "; ".join(diffs) + ")"
            )
        return ckpt
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: exists and is not a folder")
    # a run killed before its first checkpoint leaves only config.yaml (and temporaries): re-run
    if out_dir.is_dir() and not holds_only(out_dir, ("config.yaml",)):
        if last.is_file():
            previous: dict[str, Any] | None
            try:
                previous = load_checkpoint(last, allow_resume_state=True)
            except Exception:
                previous = None
            if previous is not None and not config_differences(previous["config"], cfg_dict):
                epochs = previous.get("epoch", "?")
                raise UsageError(
                    f"{out_dir}: already holds a run of this config ({epochs} of "
                    f"{cfg_dict['train']['epochs']} epochs done); continue it with "
                    f"--resume {out_dir}, or choose another --out"
                )
            raise UsageError(f"{out_dir}: holds a run of a different config; choose another --out")
        raise UsageError(f"{out_dir}: is not empty; choose a new or empty folder for --out")
    return None


# --- RNG state ----------------------------------------------------------------------------------


def _rng_state(generator: Any, device: Any) -> dict[str, Any]:
    """Every RNG state training touches, as tensors and primitives (weights_only-safe)."""
    import numpy as np
    import torch

    # the legacy global NumPy RNG is what seed_everything seeds and third-party code may use
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": int(version), "internal": list(internal), "gauss_next": gauss_next},
        "loader": generator.get_state(),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _restore_rng(state: Mapping[str, Any], generator: Any, device: Any) -> None:
    import numpy as np
    import torch

    torch.set_rng_state(state["torch"])
    npy = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (the legacy global RNG is what users' code seeds)
        (
            npy["kind"],
            npy["keys"].numpy().astype(np.uint32),
            npy["pos"],
            npy["has_gauss"],
            npy["cached_gaussian"],
        )
    )
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss_next"]))
    generator.set_state(state["loader"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


# --- optimisation -------------------------------------------------------------------------------


def make_optimizer(model: Any, train_cfg: Any) -> Any:
    """AdamW (the paper), Adam, or SGD with momentum 0.9, per `cfg.train`."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]
    name = train_cfg.optimizer
    if name == "adamw":
        return torch.optim.AdamW(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    if name == "adam":
        return torch.optim.Adam(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    if name == "sgd":
        return torch.optim.SGD(
            params, lr=train_cfg.lr, momentum=0.9, weight_decay=train_cfg.weight_decay
        )
    raise UsageError(f"train.optimizer {name!r}: choose adamw, adam or sgd")


def make_scheduler(optimizer: Any, train_cfg: Any) -> Any:
    """None (constant learning rate) or cosine decay over the epochs, stepped once per epoch."""
    import torch

    if train_cfg.scheduler == "none":
        return None
    if train_cfg.scheduler == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=max(1, train_cfg.epochs), eta_min=train_cfg.min_lr
        )
    raise UsageError(f"train.scheduler {train_cfg.scheduler!r}: choose none or cosine")


def _validate_config(cfg: Any) -> None:
    t = cfg.train
    if t.epochs < 1:
        raise UsageError(f"train.epochs must be >= 1, got {t.epochs}")
    if t.batch_size < 1 or t.eval_batch_size < 1:
        raise UsageError("train.batch_size and train.eval_batch_size must be >= 1")
    if not t.lr > 0:
        raise UsageError(f"train.lr must be > 0, got {t.lr}")
    if cfg.data.num_points < 1:
        raise UsageError(f"data.num_points must be >= 1, got {cfg.data.num_points}")
    if cfg.data.workers < 0:
        raise UsageError(f"data.workers must be >= 0, got {cfg.data.workers}")
    if t.grad_clip is not None and not t.grad_clip > 0:
        raise UsageError(f"train.grad_clip must be > 0 or null, got {t.grad_clip}")
    if not 0.0 <= cfg.data.select_fraction < 1.0:
        raise UsageError(f"data.select_fraction must be in [0, 1), got {cfg.data.select_fraction}")
    if t.warmup_epochs < 0 or t.last_layer_epochs < 0 or t.val_every < 0:
        raise UsageError("train.warmup_epochs, last_layer_epochs and val_every must be >= 0")
    bad = [e for e in t.push_epochs if not 1 <= e <= t.epochs]
    if bad:
        raise UsageError(f"train.push_epochs {bad}: each must be an epoch in 1..{t.epochs}")


def _train_epoch(
    model: Any,
    loader: Any,
    optimizer: Any,
    cfg: Any,
    device: Any,
    epoch: int,
    show_progress: bool,
    net: Any = None,
    scaler: Any = None,
) -> dict[str, float]:
    """One pass over the training loader; the mean of each loss term over the shapes.

    `net` is what runs the forward (the DDP wrapper of `model` when distributed); `scaler` the
    fp16 GradScaler (`xpoint.precision`)."""
    import torch

    from xpoint.errors import XPointError
    from xpoint.losses import total_loss
    from xpoint.precision import optimizer_step
    from xpoint.progress import progress

    net = model if net is None else net
    net.train()
    sums: dict[str, float] = {}
    shapes = 0
    bar = (
        progress(loader, desc=f"epoch {epoch}/{cfg.train.epochs}", total=len(loader), unit="batch")
        if show_progress
        else loader
    )
    for step, batch in enumerate(bar):
        xyz = batch["points"].to(device, non_blocking=True)
        labels = batch["labels"].to(device, non_blocking=True)
        output = net(xyz)
        losses = total_loss(output, labels, model, cfg.loss)
        loss = losses["loss"]
        if not bool(torch.isfinite(loss)):
            raise XPointError(
                f"training diverged: the loss is {loss.item()} at epoch {epoch}, "
                f"batch {step + 1}; lower train.lr or set train.grad_clip"
            )
        optimizer.zero_grad(set_to_none=True)
        optimizer_step(loss, optimizer, model.parameters(), scaler, cfg.train.grad_clip)
        b = int(xyz.shape[0])
        shapes += b
        for key, value in losses.items():
            sums[key] = sums.get(key, 0.0) + float(value.detach()) * b
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{sums['loss'] / shapes:.4f}", refresh=False)
    return {key: value / max(shapes, 1) for key, value in sums.items()}


def _is_better(value: float, best: float | None) -> bool:
    """A new best when the score >= the best so far (`>=` like the benchmark, so a tie goes to the
    later epoch; NaN never wins)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return best is None
    return best is None or value >= best


def _read_log(path: Path, upto: int) -> list[dict[str, Any]]:
    """The records of `metrics.jsonl` for epochs <= `upto` (a resumed run rewrites the rest)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and int(record.get("epoch", 0)) <= upto:
            records.append(record)
    return records


def _write_log(path: Path, records: list[dict[str, Any]]) -> None:
    from xpoint.io import write_text

    write_text(
        path, "".join(json.dumps(r, sort_keys=False, allow_nan=False) + "\n" for r in records)
    )


# --- the self-check (moved to xpoint.self_check; the name stays importable from here) ----------


def self_check_spec(data_provenance: Mapping[str, Any], cfg: Any) -> dict[str, Any] | None:
    """See `xpoint.self_check.self_check_spec`."""
    from xpoint.self_check import self_check_spec as spec

    return spec(data_provenance, cfg)


# --- one run ------------------------------------------------------------------------------------


@dataclass
class _Run:
    """Everything one training run holds between epochs (set up by `_setup`)."""

    cfg: Any
    out_dir: Path
    device: Any
    splits: _Splits
    train_ds: Any
    select_ds: Any
    """The selection holdout at the model's input size (val when there is none)."""
    val_ds: Any
    model: Any
    optimizer: Any
    scheduler: Any
    generator: Any
    loader: Any
    train_base: Any
    data_prov: dict[str, Any]
    base_prov: dict[str, Any]
    records: list[dict[str, Any]]
    start_epoch: int = 0
    best_score: float | None = None
    best_epoch: int | None = None
    progress: bool = True
    net: Any = None
    """What runs the training forward: the DDP wrapper of `model` under torchrun, else `model`."""
    scaler: Any = None
    """The fp16 GradScaler (disabled for fp32 / bf16), `xpoint.precision.grad_scaler`."""
    sampler: Any = None
    """The training `ShardSampler` under torchrun (None single-process)."""
    ctx: Any = None
    """`xpoint.distributed.context()` of this process."""

    @property
    def is_main(self) -> bool:
        """Whether this process writes the files and logs (rank 0, or single-process)."""
        return self.ctx is None or self.ctx.is_main

    @property
    def select_split(self) -> str:
        """`selection` (the holdout carved from the training split) or `val` (no holdout)."""
        return "selection" if self.splits.select_indices is not None else "val"

    @property
    def paths(self) -> dict[str, Path]:
        d = self.out_dir
        return {
            "best": d / "best.pt",
            "last": d / "last.pt",
            "log": d / "metrics.jsonl",
            "config": d / "config.yaml",
            "unprojected": d / "unprojected.pt",
        }


def _check_resume_data(resume_ckpt: Mapping[str, Any], data_prov: Mapping[str, Any], out_dir: Path):
    from xpoint.errors import DataError

    recorded = resume_ckpt.get("provenance", {}).get("data", {})
    for split in ("train", "val"):
        want = recorded.get(split, {}).get("sha256")
        if want is not None and want != data_prov[split]["sha256"]:
            raise DataError(
                f"{data_prov[split]['path']}: differs from the {split} data the "
                f"run in {out_dir} was trained on (sha256 {want[:12]}...); "
                f"resume with the same data"
            )


def _selection_dataset(splits: _Splits, cfg: Any, val_ds: Any) -> Any:
    """The selection holdout (no augmentation, the model's input size), or val without one."""
    from torch.utils.data import Subset

    from xpoint.data.h5 import ShapeDataset

    if splits.select_indices is None:
        return val_ds
    base = ShapeDataset(splits.train_file, num_points=cfg.data.num_points, seed=cfg.seed)
    return Subset(cast(Any, base), splits.select_indices)


def projection_set(cfg: Any, data: str | os.PathLike[str]) -> Any:
    """The training shapes a run pushes onto (no augmentation, the model's input size, the
    selection holdout left out), for recording a pushed model's cases afterwards."""
    from torch.utils.data import Subset

    from xpoint.data.h5 import ShapeDataset

    splits = _carve_selection(_resolve_data(data, cfg), cfg)
    base = ShapeDataset(splits.train_file, num_points=cfg.data.num_points, seed=cfg.seed)
    return base if splits.train_indices is None else Subset(cast(Any, base), splits.train_indices)


def push_set(splits: _Splits, cfg: Any) -> Any:
    """The training shapes without augmentation (what a push and the last layer see)."""
    from torch.utils.data import Subset

    from xpoint.data.h5 import ShapeDataset

    base = ShapeDataset(splits.train_file, num_points=cfg.data.num_points, seed=cfg.seed)
    idx = splits.train_indices
    return base if idx is None else Subset(cast(Any, base), idx)


def _push_dataset(run: _Run) -> Any:
    return push_set(run.splits, run.cfg)


def _run_precision(precision: str | None, resume_ckpt: Mapping[str, Any] | None) -> str:
    """`precision` as asked; None: the precision a resumed run was started with, else fp32."""
    if precision is not None:
        return precision
    recorded = (resume_ckpt or {}).get("provenance", {}).get("precision")
    return recorded if isinstance(recorded, str) else "fp32"


def _setup(cfg, data, out_dir, device, resume, progress, command, precision, sync_bn) -> _Run:
    """Validate, resolve the data, build model / optimiser / loader, restore a resumed state.

    Under torchrun every rank builds the same run; the model is wrapped in DDP, the loader
    shards the epoch (`xpoint.distributed`) and only rank 0 creates the folder and writes."""
    import torch

    from xpoint import distributed as dist
    from xpoint.config import dump_yaml, to_dict
    from xpoint.io import write_text
    from xpoint.models import build_model
    from xpoint.precision import grad_scaler, set_precision
    from xpoint.runtime import resolve_device, seed_everything

    _validate_config(cfg)
    out_dir = Path(out_dir)
    cfg_dict = to_dict(cfg)
    resume_ckpt = _check_out_dir(out_dir, cfg_dict, resume)
    dist.barrier()  # every rank has checked the folder before rank 0 writes into it
    ctx = dist.context()
    precision = _run_precision(precision, resume_ckpt)
    if not isinstance(device, torch.device):
        device = resolve_device(str(device))
    splits = _carve_selection(_resolve_data(data, cfg), cfg)
    train_ds, val_ds, train_base, val_base = _datasets(splits, cfg)
    data_prov = _data_provenance(splits, train_base, val_base, len(train_ds), len(val_ds))
    if resume_ckpt is not None:
        _check_resume_data(resume_ckpt, data_prov, out_dir)
    seed_everything(cfg.seed)
    model = set_precision(build_model(cfg.model).to(device), precision)
    # warm-up freezes the head: DDP must then tolerate parameters without gradients
    frozen = bool(cfg.model.prototypes) and cfg.train.warmup_epochs > 0
    net = dist.wrap_model(model, device, sync_bn, find_unused=frozen)
    optimizer = make_optimizer(model, cfg.train)
    generator = torch.Generator()
    generator.manual_seed(cfg.seed)
    loader, sampler = dist.train_loader(train_ds, cfg, generator, device)
    if isinstance(command, (list, tuple)):
        command = " ".join(str(c) for c in command)
    run = _Run(
        cfg=cfg,
        out_dir=out_dir,
        device=device,
        splits=splits,
        train_ds=train_ds,
        select_ds=_selection_dataset(splits, cfg, val_ds),
        val_ds=val_ds,
        model=model,
        optimizer=optimizer,
        scheduler=make_scheduler(optimizer, cfg.train),
        generator=generator,
        loader=loader,
        train_base=train_base,
        data_prov=data_prov,
        base_prov={
            "data": data_prov,
            "data_source": str(Path(data).resolve()),
            "seed": cfg.seed,
            "command": command,
            "device": str(device),
            "torch_threads": torch.get_num_threads(),
            "epochs": cfg.train.epochs,
            "precision": precision,
            "world_size": ctx.world_size,
        },
        records=[],
        progress=progress and ctx.is_main,
        net=net,
        scaler=grad_scaler(precision, device),
        sampler=sampler,
        ctx=ctx,
    )
    if resume_ckpt is not None:
        _restore(run, resume_ckpt)
    elif ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    if ctx.is_main:
        write_text(run.paths["config"], dump_yaml(cfg))
    return run


def _restore(run: _Run, ckpt: Mapping[str, Any]) -> None:
    """Load a resumed run's weights, optimiser, scheduler, RNG states and best-so-far."""
    run.model.load_state_dict(ckpt["state_dict"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    if run.scheduler is not None and "scheduler" in ckpt:
        run.scheduler.load_state_dict(ckpt["scheduler"])
    from xpoint import distributed as dist

    extra = ckpt.get("extra", {})
    _restore_rng(dist.rank_rng_state(extra, ckpt["rng"]), run.generator, run.device)
    if run.scaler is not None and run.scaler.is_enabled() and "grad_scaler" in extra:
        run.scaler.load_state_dict(extra["grad_scaler"])
    run.start_epoch = int(ckpt["epoch"])
    run.best_score = extra.get("best_score", extra.get("best_map"))
    run.best_epoch = extra.get("best_epoch")
    run.records = _read_log(run.paths["log"], run.start_epoch)
    log.info("resuming %s after epoch %d of %d", run.out_dir, run.start_epoch, run.cfg.train.epochs)


def selection_score(metrics: Mapping[str, Any], criterion: str) -> float:
    """The number that picks best.pt: mean of mIoU and mAP ("mIoU+mAP"), or one of them."""
    if criterion == "mIoU+mAP":
        miou, map_ = metrics.get("mIoU"), metrics.get("mAP")
        if miou is None or map_ is None:
            return math.nan
        return 0.5 * (float(miou) + float(map_))
    value = metrics.get(criterion)
    return math.nan if value is None else float(value)


def _evaluate(run: _Run, dataset: Any) -> dict[str, Any]:
    """Metrics of the run's model on `dataset`, sharded over the ranks under torchrun."""
    from xpoint.distributed import evaluate_distributed
    from xpoint.metrics import to_json

    return to_json(
        evaluate_distributed(
            run.model,
            dataset,
            batch_size=run.cfg.train.eval_batch_size,
            device=run.device,
            progress=run.progress,
        )
    )


def _health(run: _Run, sources: list[list[int]] | None = None) -> dict[str, Any] | None:
    from xpoint.health import prototype_health

    if run.model.prototypes is None:
        return None
    return prototype_health(
        run.model,
        run.select_ds,
        batch_size=run.cfg.train.eval_batch_size,
        device=run.device,
        sources=sources,
    )


def _brief(metrics: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """Headline numbers (+ No Label aIoU) of a metrics dict, for the log."""
    from xpoint.evaluate import headline

    if metrics is None:
        return None
    out = dict(headline(metrics))
    if isinstance(metrics.get("no_label"), dict):
        out["no_label_aIoU"] = metrics["no_label"].get("aIoU")
    return out


def _health_brief(health: Mapping[str, Any] | None) -> dict[str, Any] | None:
    if health is None:
        return None
    return {
        **health["counts"],
        "purity": health["purity"],
        "dead_prototypes": health["dead"],
        "duplicates": health["duplicates"],
        "flat_prototypes": health["flat"],
    }


def _init_anchors(run: _Run) -> None:
    """`train.init_anchors: data` on a fresh prototype run: anchors onto training points."""
    from xpoint import distributed as dist
    from xpoint import prototype_schedule as schedule

    if run.model.prototypes is None or run.cfg.train.init_anchors != "data":
        return
    info = schedule.init_anchors_from_data(
        run.model, _push_dataset(run), run.cfg, device=run.device
    )
    dist.broadcast_module(run.model)
    log.info(
        "anchors initialised on training points (%d without candidates)", len(info["unprojected"])
    )


def _push_phase(run: _Run, epoch: int, health: Mapping[str, Any] | None) -> dict[str, Any]:
    """Push (re-seeding the dead when configured) and the last-layer phase, in place."""
    from xpoint import distributed as dist
    from xpoint import prototype_schedule as schedule
    from xpoint.checkpoint import save_checkpoint

    tic = time.perf_counter()
    if epoch == run.cfg.train.epochs and run.is_main:  # the model before the final push
        save_checkpoint(
            run.paths["unprojected"],
            run.model,
            run.cfg,
            provenance={**run.base_prov, "epochs_done": epoch, "stage": "before the final push"},
        )
    dataset = _push_dataset(run)
    dead = list(health["dead"]) if health is not None else []
    teacher = schedule.prediction_snapshot(run.model) if run.cfg.train.last_layer_distill else None
    info = schedule.push(run.model, dataset, run.cfg, device=run.device, dead=dead)
    info["last_layer"] = schedule.last_layer(
        run.model, dataset, run.cfg, device=run.device, epoch=epoch, teacher=teacher
    )
    if run.cfg.train.tied_epochs > 0:  # the whole network on the pushed anchors, then the head
        from xpoint.tied_joint import TiedSources, tied_joint

        tied = TiedSources.from_push(dataset, info)
        info["tied_joint"] = tied_joint(
            run.model, run.loader.dataset, tied, run.cfg, device=run.device, epoch=epoch
        )
        info["last_layer_after_tied"] = schedule.last_layer(
            run.model, dataset, run.cfg, device=run.device, epoch=epoch + 1
        )
    if run.cfg.train.head_epochs > 0:  # the head alone on the final activations
        info["head_only"] = schedule.head_only(
            run.model, dataset, run.cfg, device=run.device, epoch=epoch + 2
        )
    # every rank pushed the same model on the same shapes; rank 0's result is made everyone's
    dist.broadcast_module(run.model)
    info["seconds"] = round(time.perf_counter() - tic, 3)
    return info


def _run_epoch(run: _Run, epoch: int) -> tuple[dict[str, Any], dict[str, Any], bool]:
    """Train one epoch (+ a push when scheduled), evaluate, pick; returns the log record, the
    selection metrics and whether this epoch is the new best."""
    from xpoint import prototype_schedule as schedule

    cfg, model = run.cfg, run.model
    tic = time.perf_counter()
    run.train_base.set_epoch(epoch - 1)
    if run.sampler is not None:
        run.sampler.set_epoch(epoch - 1)
    lr = float(run.optimizer.param_groups[0]["lr"])
    stage = schedule.phase(epoch, cfg) if model.prototypes is not None else "joint"
    if model.prototypes is not None:
        schedule.set_head_trainable(model, stage != "warmup")
    losses = _train_epoch(
        model, run.loader, run.optimizer, cfg, run.device, epoch, run.progress, run.net, run.scaler
    )
    if run.ctx is not None and run.ctx.enabled:  # per-rank means -> the mean over all shapes
        losses = {k: sum(v) / len(v) for k, v in _gather_losses(losses).items()}
    if run.scheduler is not None:
        run.scheduler.step()
    selection = _evaluate(run, run.select_ds)
    health = _health(run)
    record: dict[str, Any] = {"epoch": epoch, "phase": stage, "train": losses}
    pushed = model.prototypes is not None and schedule.pushes_after(epoch, cfg)
    if pushed:
        record["before_push"] = {"selection": _brief(selection), "health": _health_brief(health)}
        record["push"] = _push_phase(run, epoch, health)
        selection = _evaluate(run, run.select_ds)
        health = _health(run, record["push"]["duplicate_sources"])
    every = cfg.train.val_every
    val = _evaluate(run, run.val_ds) if every > 0 and epoch % every == 0 else None
    candidate = pushed or not schedule.has_pushes(cfg)
    score = selection_score(selection, cfg.train.select_metric)
    improved = candidate and _is_better(score, run.best_score)
    if improved:
        run.best_score = None if math.isnan(score) else score
        run.best_epoch = epoch
    record.update(
        {
            "selection": _brief(selection),
            "selection_score": None if math.isnan(score) else score,
            "health": _health_brief(health),
            "val": _brief(val),
            "seconds": round(time.perf_counter() - tic, 3),
            "lr": lr,
            "best": bool(improved),
        }
    )
    metrics = {**selection, "epoch": epoch, "split": run.select_split}
    if val is not None:
        metrics["val"] = {**val, "epoch": epoch, "split": "val"}
    if health is not None:
        metrics["health"] = _health_brief(health)
    return record, metrics, improved


def _save_epoch(run: _Run, epoch: int, record: dict, metrics: dict, improved: bool) -> None:
    """best.pt (when improved), metrics.jsonl and last.pt (with the resume state); rank 0
    writes, after gathering every rank's RNG state, and all ranks meet at a barrier after."""
    from xpoint import distributed as dist

    provenance = {**run.base_prov, "epochs_done": epoch}
    run.records.append(record)
    extra: dict[str, Any] = {"best_score": run.best_score, "best_epoch": run.best_epoch}
    if run.scaler is not None and run.scaler.is_enabled():
        extra["grad_scaler"] = run.scaler.state_dict()
    if run.ctx is not None and run.ctx.enabled:
        extra["rank_rng"] = dist.gather_rng_states(_rng_state(run.generator, run.device))
    if run.is_main:
        _write_files(run, epoch, metrics, provenance, extra, improved)
    dist.barrier()  # every rank has finished the epoch once rank 0 has written it


def _write_files(
    run: _Run, epoch: int, metrics: dict, provenance: dict, extra: dict, improved: bool
) -> None:
    from xpoint.checkpoint import save_checkpoint

    if improved:
        save_checkpoint(
            run.paths["best"], run.model, run.cfg, metrics=metrics, provenance=provenance
        )
    _write_log(run.paths["log"], run.records)
    save_checkpoint(
        run.paths["last"],
        run.model,
        run.cfg,
        metrics=metrics,
        provenance=provenance,
        optimizer=run.optimizer,
        scheduler=run.scheduler,
        epoch=epoch,
        rng_state=_rng_state(run.generator, run.device),
        extra=extra,
    )


def _log_epoch(run: _Run, record: Mapping[str, Any]) -> None:
    from xpoint.health import health_line

    sel = record["selection"] or {}
    val = record.get("val") or {}
    health = record.get("health")
    log.info(
        "epoch %d/%d  loss %.4f  %s mIoU %.1f mAP %.1f%s%s%s  %.1f s%s",
        record["epoch"],
        run.cfg.train.epochs,
        record["train"].get("loss", math.nan),
        run.select_split,
        100 * _or_nan(sel.get("mIoU")),
        100 * _or_nan(sel.get("mAP")),
        f"  val mIoU {100 * _or_nan(val.get('mIoU')):.1f}" if val else "",
        f"  [{health_line({'counts': health, 'purity': health['purity']})}]" if health else "",
        "  pushed" if "push" in record else "",
        record["seconds"],
        "  (best)" if record["best"] else "",
    )


def _final_val(run: _Run) -> dict[str, Any] | None:
    """best.pt on val over the annotated points (`AnnotatedPoints`), stored in best.pt (sharded
    over the ranks under torchrun; rank 0 writes)."""
    from xpoint import distributed as dist
    from xpoint.checkpoint import load_checkpoint, load_model, write_checkpoint_dict
    from xpoint.distributed import evaluate_distributed
    from xpoint.evaluate import AnnotatedPoints
    from xpoint.metrics import to_json

    best = run.paths["best"]
    if not best.is_file():
        return None
    ckpt = load_checkpoint(best)
    if (ckpt.get("metrics") or {}).get("val_annotated") is not None:
        return ckpt["metrics"]["val_annotated"]
    model, _ = load_model(ckpt, device=run.device)
    dataset = AnnotatedPoints(
        run.splits.val_file, run.cfg.data.num_points, run.cfg.seed, run.splits.val_indices
    )
    try:
        metrics = to_json(
            evaluate_distributed(
                model,
                dataset,
                batch_size=run.cfg.train.eval_batch_size,
                device=run.device,
                progress=run.progress,
            )
        )
    finally:
        dataset.close()
    metrics["split"] = "val"
    ckpt["metrics"] = {**(ckpt.get("metrics") or {}), "val_annotated": metrics}
    if run.is_main:
        write_checkpoint_dict(best, ckpt)
    dist.barrier()
    return metrics


def _summary(run: _Run, started: float) -> dict[str, Any]:
    from xpoint import distributed as dist
    from xpoint.checkpoint import load_checkpoint
    from xpoint.evaluate import headline
    from xpoint.self_check import record_self_check, self_check_spec

    records, paths = run.records, run.paths
    summary: dict[str, Any] = {
        "run_dir": str(run.out_dir),
        "epochs": run.cfg.train.epochs,
        "epochs_done": records[-1]["epoch"] if records else run.start_epoch,
        "best_epoch": run.best_epoch,
        "selection_split": run.select_split,
        "best": next((r["selection"] for r in records if r["epoch"] == run.best_epoch), None),
        "last": records[-1]["selection"] if records else None,
        "checkpoints": {"best": str(paths["best"]), "last": str(paths["last"])},
        "metrics_log": str(paths["log"]),
        "config_file": str(paths["config"]),
    }
    if paths["unprojected"].is_file():
        summary["checkpoints"]["unprojected"] = str(paths["unprojected"])
    val = _final_val(run)
    if val is not None:
        summary["val"] = _brief(val)
    spec = self_check_spec(run.data_prov, run.cfg)
    if spec is not None and paths["best"].is_file() and run.is_main:
        existing = load_checkpoint(paths["best"]).get("metrics", {}).get("self_check")
        if existing is None or existing.get("spec") != spec:
            existing = record_self_check(
                paths["best"],
                spec=spec,
                batch_size=run.cfg.train.eval_batch_size,
                device=run.device,
            )
        summary["self_check"] = {"spec": existing["spec"], **headline(existing["metrics"])}
    dist.barrier()
    summary["seconds"] = round(time.perf_counter() - started, 3)
    return summary


def train(
    cfg: Any,
    data: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    device: Any = "auto",
    resume: bool = False,
    progress: bool = True,
    command: Sequence[str] | str | None = None,
    callback: Callable[[dict[str, Any]], None] | None = None,
    precision: str | None = None,
    sync_bn: bool = False,
) -> dict[str, Any]:
    """Train the model `cfg` describes on `data`, picking best.pt on the selection holdout.

    Under torchrun (a process group initialised by `xpoint.distributed.init_distributed`) this
    trains data-parallel: see `xpoint.distributed` for the sharding, the gathered evaluations
    (selection holdout, val, best.pt on the annotated val points) and which rank writes what.

    Args:
        cfg: a resolved `xpoint.config.Config`.
        data: a folder with `train.h5` and `val.h5`, or one `.h5` file (then a stratified
            `cfg.data.val_fraction` of it is held out, see `holdout_split`).
        out_dir: the run folder (module docstring). Without `resume` it must be new or empty.
        device: `auto`, `cpu`, `cuda[:i]`, `mps` or a `torch.device`.
        resume: continue the run in `out_dir` after its last finished epoch; `cfg` must equal
            the run's config (`data.workers` may differ) and the data files their recorded hashes.
        progress: a progress bar per epoch on stderr (when it is a terminal).
        command: the command line, recorded in the checkpoints' provenance.
        callback: called with each epoch's record after `last.pt` is written (raising in it stops
            the run as an interruption would: the finished epochs are kept).
        precision: the backbone's autocast precision, fp32 / bf16 / fp16 (`xpoint.precision`);
            None: fp32, or on resume the precision the run was started with.
        sync_bn: convert BatchNorm to SyncBatchNorm when distributed (CUDA only).

    Returns:
        A JSON-able summary: `run_dir`, `epochs`, `epochs_done`, `best_epoch`,
        `selection_split`, `best` (the best epoch's selection metrics), `last`, `val` (best.pt on
        val over the annotated points), `checkpoints` (`best`, `last`, and `unprojected` for a
        pushed run), `metrics_log`, `config_file`, `seconds`, and `self_check` when recorded.
    """
    started = time.perf_counter()
    run = _setup(cfg, data, out_dir, device, resume, progress, command, precision, sync_bn)
    if run.start_epoch == 0:
        _init_anchors(run)
    for epoch in range(run.start_epoch + 1, cfg.train.epochs + 1):
        record, metrics, improved = _run_epoch(run, epoch)
        _save_epoch(run, epoch, record, metrics, improved)
        _log_epoch(run, record)
        if callback is not None:
            callback(record)
    return _summary(run, started)


def _gather_losses(losses: dict[str, float]) -> dict[str, list[float]]:
    """Each loss term's per-rank means, over all ranks (equal shards: their mean is the mean)."""
    from xpoint import distributed as dist

    out: dict[str, list[float]] = {}
    for rank_losses in dist.all_gather_objects(losses):
        for key, value in rank_losses.items():
            out.setdefault(key, []).append(value)
    return out


def _or_nan(value: Any) -> float:
    return math.nan if value is None else float(value)


__all__ = [
    "RESUME_FREE_KEYS",
    "config_differences",
    "holdout_split",
    "make_optimizer",
    "make_scheduler",
    "projection_set",
    "selection_score",
    "self_check_spec",
    "train",
]
