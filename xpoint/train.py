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
from typing import Any

from xpoint.errors import UsageError

log = logging.getLogger("xpoint")

RESUME_FREE_KEYS: frozenset[str] = frozenset({"data.workers"})
"""Config keys that may differ on resume: they change speed, never results."""

_SELF_CHECK_SEED_OFFSET = 1_000_003
"""The self-check split uses the data generator's seed plus this, so its shapes are new."""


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


def _datasets(splits: _Splits, cfg: Any) -> tuple[Any, Any, Any, Any]:
    """(train dataset, val dataset, the underlying train ShapeDataset, val ShapeDataset)."""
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
    train_ds = (
        train_base if splits.train_indices is None else Subset(train_base, splits.train_indices)
    )
    val_ds = val_base if splits.val_indices is None else Subset(val_base, splits.val_indices)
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
    return {"train": train, "val": val, "holdout": splits.holdout}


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
            try:
                ckpt = load_checkpoint(last, allow_resume_state=True)
            except Exception:
                ckpt = None
            if ckpt is not None and not config_differences(ckpt["config"], cfg_dict):
                epochs = ckpt.get("epoch", "?")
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
    """The benchmark's rule: a new best when val mAP >= the best so far (NaN never wins)."""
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


# --- the self-check -----------------------------------------------------------------------------


def self_check_spec(data_provenance: Mapping[str, Any], cfg: Any) -> dict[str, Any] | None:
    """The self-check split for data made by the synthetic generator, else None.

    The split is `cfg.train.self_check` shapes from `xpoint.data.synth.generate_split` with the
    training data's generator seed plus a fixed offset, split "val", at the training file's
    point count and categories. It is recorded in `best.pt` with the model's metrics on it.
    """
    if cfg.train.self_check <= 0:
        return None
    source = data_provenance.get("train", {}).get("source", {})
    generator = str(source.get("generator", ""))
    if not (generator.startswith("xpoint.data.synth") or source.get("source") == "synthetic"):
        return None
    seed = source.get("seed")
    if not isinstance(seed, int):
        return None
    return {
        "generator": "xpoint.data.synth.generate_split",
        "shapes": int(cfg.train.self_check),
        "seed": seed + _SELF_CHECK_SEED_OFFSET,
        "split": "val",
        "num_points": int(data_provenance["train"]["file_num_points"]),
        "categories": source.get("categories"),
    }


def _record_self_check(best_path: Path, spec: Mapping[str, Any], cfg: Any, device: Any) -> dict:
    """Evaluate best.pt on the self-check split and store spec + metrics in it."""
    from xpoint.evaluate import record_self_check

    return record_self_check(
        best_path, spec=spec, batch_size=cfg.train.eval_batch_size, device=device
    )


# --- the loop -----------------------------------------------------------------------------------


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
    """Train the model `cfg` describes on `data`, validating after every epoch.

    Under torchrun (a process group initialised by `xpoint.distributed.init_distributed`) this
    trains data-parallel: see `xpoint.distributed` for the sharding, the gathered validation and
    which rank writes what.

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
        A JSON-able summary: `run_dir`, `epochs`, `epochs_done`, `best_epoch`, `best` (the
        best epoch's val mAP / mIoU / mAUC / MSE), `last` (the last epoch's), `checkpoints`
        (`best`, `last`), `metrics_log`, `config_file`, `seconds`, and `self_check` when recorded.
    """
    import torch

    from xpoint import distributed as dist
    from xpoint.checkpoint import save_checkpoint
    from xpoint.config import dump_yaml, to_dict
    from xpoint.errors import DataError
    from xpoint.evaluate import headline
    from xpoint.io import write_text
    from xpoint.metrics import to_json
    from xpoint.models import build_model
    from xpoint.precision import grad_scaler, set_precision
    from xpoint.runtime import resolve_device, seed_everything

    _validate_config(cfg)
    started = time.perf_counter()
    out_dir = Path(out_dir)
    cfg_dict = to_dict(cfg)
    resume_ckpt = _check_out_dir(out_dir, cfg_dict, resume)
    dist.barrier()  # every rank has checked the folder before rank 0 writes into it
    if not isinstance(device, torch.device):
        device = resolve_device(str(device))

    splits = _resolve_data(data, cfg)
    train_ds, val_ds, train_base, val_base = _datasets(splits, cfg)
    data_prov = _data_provenance(splits, train_base, val_base, len(train_ds), len(val_ds))
    if resume_ckpt is not None:
        recorded = resume_ckpt.get("provenance", {}).get("data", {})
        for split in ("train", "val"):
            want = recorded.get(split, {}).get("sha256")
            if want is not None and want != data_prov[split]["sha256"]:
                raise DataError(
                    f"{data_prov[split]['path']}: differs from the {split} data the "
                    f"run in {out_dir} was trained on (sha256 {want[:12]}...); "
                    f"resume with the same data"
                )

    ctx = dist.context()
    if precision is None:
        recorded = (resume_ckpt or {}).get("provenance", {}).get("precision")
        precision = recorded if isinstance(recorded, str) else "fp32"
    seed_everything(cfg.seed)
    model = set_precision(build_model(cfg.model).to(device), precision)
    net = dist.wrap_model(model, device, sync_bn)
    optimizer = make_optimizer(model, cfg.train)
    scheduler = make_scheduler(optimizer, cfg.train)
    scaler = grad_scaler(precision, device)
    generator = torch.Generator()
    generator.manual_seed(cfg.seed)
    loader, sampler = dist.train_loader(train_ds, cfg, generator, device)

    start_epoch, best_map, best_epoch = 0, None, None
    log_path, config_path = out_dir / "metrics.jsonl", out_dir / "config.yaml"
    best_path, last_path = out_dir / "best.pt", out_dir / "last.pt"
    if resume_ckpt is not None:
        model.load_state_dict(resume_ckpt["state_dict"])
        optimizer.load_state_dict(resume_ckpt["optimizer"])
        if scheduler is not None and "scheduler" in resume_ckpt:
            scheduler.load_state_dict(resume_ckpt["scheduler"])
        extra = resume_ckpt.get("extra", {})
        _restore_rng(dist.rank_rng_state(extra, resume_ckpt["rng"]), generator, device)
        if scaler.is_enabled() and "grad_scaler" in extra:
            scaler.load_state_dict(extra["grad_scaler"])
        start_epoch = int(resume_ckpt["epoch"])
        best_map, best_epoch = extra.get("best_map"), extra.get("best_epoch")
        records = _read_log(log_path, start_epoch)
        log.info("resuming %s after epoch %d of %d", out_dir, start_epoch, cfg.train.epochs)
    else:
        if ctx.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
        records = []
    if ctx.is_main:
        write_text(config_path, dump_yaml(cfg))
    if isinstance(command, (list, tuple)):
        command = " ".join(str(c) for c in command)
    base_prov = {
        "data": data_prov,
        "data_source": str(Path(data).resolve()),
        "seed": cfg.seed,
        "command": command,
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "epochs": cfg.train.epochs,
        "precision": precision,
        "world_size": ctx.world_size,
    }

    for epoch in range(start_epoch + 1, cfg.train.epochs + 1):
        tic = time.perf_counter()
        train_base.set_epoch(epoch - 1)
        if sampler is not None:
            sampler.set_epoch(epoch - 1)
        lr = float(optimizer.param_groups[0]["lr"])
        losses = _train_epoch(
            model, loader, optimizer, cfg, device, epoch, progress and ctx.is_main, net, scaler
        )
        if ctx.enabled:  # each rank's mean losses over its shard -> the mean over all shapes
            losses = {k: sum(v) / len(v) for k, v in _gather_losses(losses, dist).items()}
        if scheduler is not None:
            scheduler.step()
        val_metrics = to_json(
            dist.evaluate_distributed(
                model,
                val_ds,
                batch_size=cfg.train.eval_batch_size,
                device=device,
                progress=progress and ctx.is_main,
            )
        )
        val_map = val_metrics.get("mAP")
        improved = _is_better(math.nan if val_map is None else val_map, best_map)
        if improved:
            best_map = val_map if val_map is not None else best_map
            best_epoch = epoch
        record = {
            "epoch": epoch,
            "train": losses,
            "val": {
                **headline(val_metrics),
                **(
                    {"no_label_aIoU": val_metrics["no_label"].get("aIoU")}
                    if isinstance(val_metrics.get("no_label"), dict)
                    else {}
                ),
            },
            "seconds": round(time.perf_counter() - tic, 3),
            "lr": lr,
            "best": bool(improved),
        }
        provenance = {**base_prov, "epochs_done": epoch}
        metrics = {**val_metrics, "epoch": epoch, "split": "val"}
        records.append(record)
        extra = {"best_map": best_map, "best_epoch": best_epoch}
        if scaler.is_enabled():
            extra["grad_scaler"] = scaler.state_dict()
        if ctx.enabled:
            extra["rank_rng"] = dist.gather_rng_states(_rng_state(generator, device))
        if ctx.is_main:
            if improved:
                save_checkpoint(best_path, model, cfg, metrics=metrics, provenance=provenance)
            _write_log(log_path, records)
            save_checkpoint(
                last_path,
                model,
                cfg,
                metrics=metrics,
                provenance=provenance,
                optimizer=optimizer,
                scheduler=scheduler,
                epoch=epoch,
                rng_state=_rng_state(generator, device),
                extra=extra,
            )
        dist.barrier()  # every rank has finished the epoch once rank 0 has written it
        log.info(
            "epoch %d/%d  loss %.4f  val mAP %.1f mIoU %.1f mAUC %.1f  %.1f s%s",
            epoch,
            cfg.train.epochs,
            losses.get("loss", math.nan),
            100 * _or_nan(val_metrics.get("mAP")),
            100 * _or_nan(val_metrics.get("mIoU")),
            100 * _or_nan(val_metrics.get("mAUC")),
            record["seconds"],
            "  (best)" if improved else "",
        )
        if callback is not None:
            callback(record)

    summary: dict[str, Any] = {
        "run_dir": str(out_dir),
        "epochs": cfg.train.epochs,
        "epochs_done": records[-1]["epoch"] if records else start_epoch,
        "best_epoch": best_epoch,
        "best": next((r["val"] for r in records if r["epoch"] == best_epoch), None),
        "last": records[-1]["val"] if records else None,
        "checkpoints": {"best": str(best_path), "last": str(last_path)},
        "metrics_log": str(log_path),
        "config_file": str(config_path),
    }
    spec = self_check_spec(data_prov, cfg)
    if spec is not None and best_path.is_file() and ctx.is_main:
        from xpoint.checkpoint import load_checkpoint

        existing = load_checkpoint(best_path).get("metrics", {}).get("self_check")
        if existing is None or existing.get("spec") != spec:
            existing = _record_self_check(best_path, spec, cfg, device)
        summary["self_check"] = {"spec": existing["spec"], **headline(existing["metrics"])}
    dist.barrier()
    summary["seconds"] = round(time.perf_counter() - started, 3)
    return summary


def _gather_losses(losses: dict[str, float], dist: Any) -> dict[str, list[float]]:
    """Each loss term's per-rank means, over all ranks (equal shards: their mean is the mean)."""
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
    "self_check_spec",
    "train",
]
