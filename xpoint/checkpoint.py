"""xpoint checkpoints: one file, a plain dict of primitives and tensors, never executed.

A checkpoint is what `torch.save` writes for a dict like

    {
      "format": "xpoint.checkpoint", "format_version": 2,
      "versions": {"xpoint": ..., "torch": ..., "python": ..., "numpy": ...},
      "created": "2025-01-01T00:00:00+00:00",
      "config": {...},                   # xpoint.config.to_dict(cfg): the resolved config
      "affordances": [18 names], "class_names": [C names of the head],
      "state_dict": {name: tensor},      # the model's weights (on the CPU)
      "metrics": {...},                  # validation metrics (JSON-like), may be empty
      "provenance": {...},               # data file sha256s, seed, epochs, command line, ...
      "projection": {...},               # optional: written by `xpoint project`
      "optimizer": ..., "scheduler": ..., "epoch": int, "rng": {...},   # resume only
      "extra": {...},                    # optional, JSON-like
    }

It is always read with `torch.load(path, map_location="cpu", weights_only=True)`, so a file that
would run code when unpickled is refused before anything in it runs. Older format versions are
upgraded by the small functions in `_MIGRATIONS`; newer ones are refused with a message.

Checkpoints are untrusted input: only regular files are read; a `state_dict` entry that is not a
tensor or holds NaN / Inf is refused at load; the config is checked against `MODEL_LIMITS`
before any model is built (an absurd width would otherwise allocate gigabytes first).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from xpoint.errors import CheckpointError, UsageError
from xpoint.metrics import nested_metrics, pick

FORMAT = "xpoint.checkpoint"
FORMAT_VERSION = 5

RESUME_KEYS: tuple[str, ...] = ("optimizer", "scheduler", "epoch", "rng")
"""Entries that only `xpoint train --resume` needs; dropped by `load_checkpoint` by default."""

REQUIRED_KEYS: tuple[str, ...] = ("format", "format_version", "config", "state_dict")

MODEL_LIMITS: dict[str, tuple[float, float]] = {
    "model.feature_dim": (1, 2048),
    "model.width": (0.01, 8.0),
    "model.knn": (1, 128),
    "model.prototypes_per_class": (1, 64),
    "model.sigma_min": (1e-6, 1.0),
    "data.num_points": (1, 1_000_000),
}
"""Sane ranges for the config values that size a model, checked before it is built."""

V1_CONFIG_DEFAULTS: dict[str, dict[str, Any]] = {
    "model": {"add_on": False, "learn_mu": True, "head_init": 1.0},
    "loss": {"cluster_form": "paper"},
    "train": {"init_anchors": "random", "last_layer_sigma": False},
}
"""The config keys version 2 added, at the values that reproduce a version-1 model and run."""


V2_CONFIG_DEFAULTS: dict[str, dict[str, Any]] = {"train": {"push_select": "nearest"}}
"""The config keys version 3 changed the default of, at the values version-2 files were made with
(version 3: the distinct push, `train.push_select: distinct`)."""

V3_CONFIG_DEFAULTS: dict[str, dict[str, Any]] = {"train": {"push_select": "distinct"}}
"""The same for version 4 (the pure push, `train.push_select: pure`): a version-3 file without
the key was pushed with the distinct push."""


V4_CONFIG_DEFAULTS: dict[str, dict[str, Any]] = {"train": {"push_select": "pure"}}
"""The same for version 5 (the alive push, `train.push_select: alive`): a version-4 file without
the key was pushed with the pure push."""


def _fill_config(ckpt: dict[str, Any], defaults: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """`ckpt` with every missing `defaults[section][key]` written into its config."""
    config = ckpt.get("config")
    if isinstance(config, dict):
        config = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
        for section, values in defaults.items():
            if isinstance(config.get(section), dict):
                for key, value in values.items():
                    config[section].setdefault(key, value)
        ckpt = {**ckpt, "config": config}
    return ckpt


def _v1_to_v2(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Version 2 added prototype-recipe keys (model.add_on, ...) whose new defaults differ from
    what version-1 files were made with: write those files' values in explicitly."""
    return _fill_config(ckpt, V1_CONFIG_DEFAULTS)


def _v2_to_v3(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Version 3 made the distinct push the default: version-2 files were pushed with the
    nearest-point push, so that is written in."""
    return _fill_config(ckpt, V2_CONFIG_DEFAULTS)


def _v3_to_v4(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Version 4 made the pure push the default: version-3 files were made with the distinct
    push, so that is written in where the key is missing."""
    return _fill_config(ckpt, V3_CONFIG_DEFAULTS)


def _v4_to_v5(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Version 5 made the alive push the default: version-4 files were made with the pure push,
    so that is written in where the key is missing."""
    return _fill_config(ckpt, V4_CONFIG_DEFAULTS)


_MIGRATIONS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {
    1: _v1_to_v2,
    2: _v2_to_v3,
    3: _v3_to_v4,
    4: _v4_to_v5,
}
"""`_MIGRATIONS[v]` turns a version-`v` checkpoint dict into a version-`v + 1` one; the loader
applies every step from the file's version up to `FORMAT_VERSION` (a missing step is an error).
"""


def _plain(obj: Any) -> Any:
    """`obj` with str / int / float subclasses (e.g. `torch.__version__`), NumPy scalars and paths
    turned into the built-in types that `weights_only` loading accepts; tensors are kept."""
    if obj is None or type(obj) in (bool, int, float, str):
        return obj
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, Mapping):
        return {
            (_plain(k) if isinstance(k, (str, int)) else str(k)): _plain(v) for k, v in obj.items()
        }
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if type(obj).__module__ == "numpy":
        return obj.item() if hasattr(obj, "item") and getattr(obj, "ndim", 0) == 0 else obj.tolist()
    return obj


def _cpu_state_dict(model: Any) -> dict[str, Any]:
    """The model's state dict with every tensor detached, contiguous and on the CPU."""
    return {
        name: tensor.detach().to("cpu").contiguous().clone()
        for name, tensor in model.state_dict().items()
    }


def build_checkpoint(
    model: Any,
    cfg: Any,
    *,
    metrics: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
    optimizer: Any = None,
    scheduler: Any = None,
    epoch: int | None = None,
    rng_state: Mapping[str, Any] | None = None,
    projection: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Assemble the checkpoint dict for `model` (an `XPointNet`) built from `cfg` (a `Config`).

    `optimizer` and `scheduler` are objects with `state_dict()`; `epoch` is the number of
    finished epochs; `rng_state` is a dict of tensors / primitives (see `xpoint.train`). These four
    belong to resume checkpoints only (`last.pt`).
    """
    from xpoint.affordances import AFFORDANCES
    from xpoint.config import to_dict
    from xpoint.runtime import now_iso, versions

    class_names = getattr(model, "class_names", None)
    ckpt: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "versions": _plain(versions()),
        "created": now_iso(),
        "config": to_dict(cfg),
        "affordances": list(AFFORDANCES),
        "class_names": list(class_names) if class_names is not None else None,
        "state_dict": _cpu_state_dict(model),
        "metrics": _plain(copy.deepcopy(dict(metrics or {}))),
        "provenance": _plain(copy.deepcopy(dict(provenance or {}))),
    }
    if projection is not None:
        ckpt["projection"] = _plain(dict(projection))
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        ckpt["scheduler"] = scheduler.state_dict()
    if epoch is not None:
        ckpt["epoch"] = int(epoch)
    if rng_state is not None:
        ckpt["rng"] = dict(rng_state)
    if extra is not None:
        ckpt["extra"] = _plain(copy.deepcopy(dict(extra)))
    return ckpt


def write_checkpoint_dict(path: str | os.PathLike[str], ckpt: Mapping[str, Any]) -> Path:
    """Save an already-built checkpoint dict atomically (e.g. after adding a projection).

    The dict is checked first: it must carry the xpoint format and the required keys, and it must
    survive `weights_only` loading (only tensors and primitives), so nothing is written that
    `load_checkpoint` would refuse.
    """
    import torch

    from xpoint.io import atomic_path

    path = Path(path)
    if not isinstance(ckpt, Mapping) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: refusing to write a dict that is not an xpoint checkpoint")
    missing = [key for key in REQUIRED_KEYS if key not in ckpt]
    if missing:
        raise CheckpointError(
            f"{path}: refusing to write a checkpoint without {', '.join(missing)}"
        )
    data = {key: value for key, value in ckpt.items() if key != "path"}
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
        try:  # prove it reads back the safe way before it replaces anything
            torch.load(tmp, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(
                f"{path}: the checkpoint holds objects that weights_only "
                f"loading refuses ({_refusal_reason(str(exc))}); store only "
                f"tensors and primitives"
            ) from None
    return path


def save_checkpoint(path: str | os.PathLike[str], model: Any, cfg: Any, **parts: Any) -> Path:
    """Write `model` and its `cfg` to `path` atomically as an xpoint checkpoint.

    `parts` are `build_checkpoint`'s keyword arguments (`metrics`, `provenance`, `optimizer`,
    `scheduler`, `epoch`, `rng_state`, `projection`, `extra`); see the module docstring for the
    layout.

    Returns:
        `path`.
    """
    return write_checkpoint_dict(path, build_checkpoint(model, cfg, **parts))


def _safe_torch_load(path: Path) -> Any:
    """`torch.load(path, map_location="cpu", weights_only=True)`, errors as `CheckpointError`."""
    import pickle
    import warnings

    import torch

    if path.is_dir():
        raise CheckpointError(f"{path}: refuses to load: is a folder, not a checkpoint file")
    if not path.exists():
        raise CheckpointError(f"{path}: refuses to load: no such file")
    from xpoint.errors import DataError
    from xpoint.io import require_regular_file

    try:
        require_regular_file(path, "a checkpoint file")
    except DataError as exc:
        reason = str(exc).split(": ", 1)[-1]
        raise CheckpointError(f"{path}: refuses to load: {reason}") from None
    if not _looks_like_torch_file(path):
        raise CheckpointError(
            f"{path}: refuses to load: not a torch file (neither a zip archive nor a pickle)"
        )
    _scan_structure(path)
    try:
        with warnings.catch_warnings():  # e.g. "unexpected pickle protocol": we refuse anyway
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        if "weights only" not in text.lower() and "weights_only" not in text.lower():
            raise CheckpointError(
                f"{path}: refuses to load: not a torch file ({_first_line(text)})"
            ) from None
        raise CheckpointError(
            f"{path}: refuses to load: the safe (weights_only) unpickler "
            f"rejects it; it may hold code that would run on loading "
            f"({_refusal_reason(text)})"
        ) from None
    except (KeyError, EOFError):  # the legacy reader's "magic number" lookup of a non-torch file
        raise CheckpointError(
            f"{path}: refuses to load: not a torch file (neither a zip "
            f"archive nor a legacy torch pickle)"
        ) from None
    except (RuntimeError, OSError, ValueError, AttributeError, ImportError, TypeError) as exc:
        raise CheckpointError(
            f"{path}: refuses to load: not a readable torch file "
            f"({type(exc).__name__}: {_first_line(str(exc)).split('. ')[0]})"
        ) from None


_MAX_CHECKPOINT_PICKLE = 1 << 30
_SCAN_IN_MEMORY = 64 << 20
"""Pickles up to this size are read whole before the scan (one read instead of one per opcode
argument: 0.16 -> 0.10 s for the shipped model's 149 KB pickle)."""


def _scan_structure(path: Path) -> None:
    """Scan the pickles of a torch file for structure bombs before `torch.load` sees them.

    `weights_only` loading refuses code, but not a 200,000-deep tuple used as a dict key, which
    crashes CPython's recursive hash (a segfault), nor shared references that expand to
    gigabytes. `xpoint.data.safe_pickle.scan_pickle(strict=False)` bounds depth and size; the
    globals are left to torch's allow-list. Unreadable streams are left to torch to report.
    """
    import io
    import zipfile

    from xpoint.data.safe_pickle import PickleRefused, scan_pickle

    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                for info in archive.infolist():
                    if not info.filename.endswith(".pkl"):
                        continue
                    if info.file_size > _MAX_CHECKPOINT_PICKLE:
                        raise PickleRefused(f"{info.filename} expands to {info.file_size} bytes")
                    with archive.open(info) as f:
                        # in memory when small: tens of thousands of tiny zip reads otherwise
                        small = info.file_size <= _SCAN_IN_MEMORY
                        source = io.BytesIO(f.read(info.file_size + 1)) if small else f
                        scan_pickle(source, info.file_size, strict=False)
        else:  # the legacy format: magic number, protocol, sys info, the object, storage keys
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                for _ in range(5):
                    scan_pickle(f, size, strict=False)
    except PickleRefused as exc:
        if str(exc).startswith("not a readable pickle"):
            return
        raise CheckpointError(f"{path}: refuses to load: refused as unsafe: {exc}") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return


def _looks_like_torch_file(path: Path) -> bool:
    """A zip archive (what `torch.save` writes) or a pickle (protocol >= 2, the legacy format)."""
    import zipfile

    with open(path, "rb") as f:
        head = f.read(2)
    return zipfile.is_zipfile(path) or (len(head) == 2 and head[0] == 0x80 and head[1] >= 2)


def _refusal_reason(text: str) -> str:
    """The line of a weights_only error that names what was refused."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    reason = next((line for line in lines if "unsupported" in line.lower()), None)
    if reason is None:
        return _first_line(text)
    return reason.split(" Please use")[0].replace("WeightsUnpickler error: ", "")


def _first_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[0] if lines else "no details"


def _migrate(ckpt: dict[str, Any], path: Path) -> dict[str, Any]:
    """Upgrade `ckpt` step by step to `FORMAT_VERSION`; refuse newer or invalid versions."""
    version = ckpt.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CheckpointError(f"{path}: invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {version} is newer than this xpoint "
            f"supports ({FORMAT_VERSION}); upgrade xpoint"
        )
    while version < FORMAT_VERSION:
        step = _MIGRATIONS.get(version)
        if step is None:
            raise CheckpointError(f"{path}: no migration from checkpoint format {version}")
        ckpt = step(ckpt)
        version += 1
        ckpt["format_version"] = version
    return ckpt


def load_checkpoint(
    path: str | os.PathLike[str], *, allow_resume_state: bool = False
) -> dict[str, Any]:
    """Read an xpoint checkpoint safely (`weights_only=True`, on the CPU).

    Args:
        path: the `.pt` file.
        allow_resume_state: keep the resume-only entries (`optimizer`, `scheduler`, `epoch`,
            `rng`); by default they are dropped, so code that only uses the model never sees them.

    Returns:
        The checkpoint dict, migrated to `FORMAT_VERSION`.

    Raises:
        CheckpointError: a missing or unreadable file, a pickle that would execute code, a file
            that is not an xpoint checkpoint, or a newer format. The message names the file.
    """
    path = Path(path)
    obj = _safe_torch_load(path)
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        what = (
            "a dict without a 'format' key"
            if isinstance(obj, dict) and "format" not in obj
            else f"format {obj.get('format')!r}"
            if isinstance(obj, dict)
            else f"a {type(obj).__name__}"
        )
        raise CheckpointError(
            f"{path}: not an xpoint checkpoint (found {what}; expected format {FORMAT!r})"
        )
    ckpt = _migrate(obj, path)
    missing = [key for key in REQUIRED_KEYS if key not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: damaged xpoint checkpoint: missing {', '.join(missing)}")
    if not isinstance(ckpt["config"], dict) or not isinstance(ckpt["state_dict"], dict):
        raise CheckpointError(
            f"{path}: damaged xpoint checkpoint: config and state_dict must be dicts"
        )
    _check_structure(ckpt, path)
    _check_weights(ckpt["state_dict"], path)
    if not allow_resume_state:
        for key in RESUME_KEYS:
            ckpt.pop(key, None)
    for key in ("metrics", "provenance"):
        if ckpt.get(key) is None:
            ckpt[key] = {}
    ckpt["path"] = str(path)
    return ckpt


_OPTIONAL_TYPES: dict[str, tuple[type, ...]] = {
    "versions": (dict,),
    "created": (str,),
    "metrics": (dict,),
    "provenance": (dict,),
    "projection": (dict,),
    "extra": (dict,),
    "class_names": (list, tuple),
    "affordances": (list, tuple),
}
_CONFIG_SECTIONS = ("model", "data", "augment", "loss", "train")


def _check_structure(ckpt: Mapping[str, Any], path: Path) -> None:
    """Refuse entries of the wrong type, so no later reader trips over them."""
    for key, types in _OPTIONAL_TYPES.items():
        value = ckpt.get(key)
        if value is not None and not isinstance(value, types):
            raise CheckpointError(
                f"{path}: damaged xpoint checkpoint: {key!r} must be a "
                f"{' or '.join(t.__name__ for t in types)}, got {type(value).__name__}"
            )
    for key in ("class_names", "affordances"):
        if ckpt.get(key) is not None and not all(isinstance(n, str) for n in ckpt[key]):
            raise CheckpointError(f"{path}: damaged xpoint checkpoint: {key!r} must be names")
    for section in _CONFIG_SECTIONS:
        if not isinstance(ckpt["config"].get(section), dict):
            raise CheckpointError(
                f"{path}: damaged xpoint checkpoint: its config has no {section!r} section"
            )


def _check_weights(state: Mapping[str, Any], path: Path) -> None:
    """Refuse a state dict whose entries are not tensors or hold NaN / Inf."""
    import torch

    for name, tensor in state.items():
        if not isinstance(tensor, torch.Tensor):
            raise CheckpointError(
                f"{path}: damaged xpoint checkpoint: state_dict entry {str(name)[:80]!r} is a "
                f"{type(tensor).__name__}, not a tensor"
            )
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(
                f"{path}: refuses to load: weight {str(name)[:80]!r} holds NaN or Inf "
                f"(a diverged or damaged model would explain nothing)"
            )


def _check_ranges(cfg: Any, where: Any) -> None:
    """Refuse config values outside `MODEL_LIMITS` (before a model is built)."""
    for key, (lo, hi) in MODEL_LIMITS.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if not lo <= value <= hi:
            raise CheckpointError(
                f"{where}: its config is invalid: {key} = {value!r} is outside [{lo:g}, {hi:g}]"
            )


def _check_size_before_building(cfg: Any, state: Mapping[str, Any], where: Any) -> None:
    """Refuse a config whose backbone needs other weights than the file holds, measured on
    PyTorch's meta device (no memory), so a config describing a huge model never allocates it:
    the model is bounded by what the file stores."""
    import torch

    from xpoint.models.xpointnet import create_backbone

    try:
        with torch.device("meta"):
            backbone = create_backbone(cfg.model)
    except (UsageError, ValueError):
        raise
    except Exception:  # a backbone that cannot be built on meta: MODEL_LIMITS still bound it
        return
    need = sum(int(t.numel()) for t in backbone.state_dict().values())
    have = sum(int(t.numel()) for k, t in state.items() if str(k).startswith("backbone."))
    if need != have:
        raise CheckpointError(
            f"{where}: weights do not fit the model its config describes (its backbone needs "
            f"{need} values, the file holds {have})"
        )


def checkpoint_config(ckpt: Mapping[str, Any]) -> Any:
    """The checkpoint's `Config` (validated: unknown keys in a damaged file and values outside
    `MODEL_LIMITS` are an error)."""
    from xpoint.config import from_dict
    from xpoint.errors import one_line

    where = ckpt.get("path", "checkpoint")
    try:
        cfg = from_dict(ckpt["config"])
    except UsageError as exc:
        raise CheckpointError(f"{where}: its config is invalid: {one_line(str(exc))}") from None
    _check_ranges(cfg, where)
    return cfg


def load_model(
    path_or_ckpt: str | os.PathLike[str] | Mapping[str, Any], device: Any = "cpu"
) -> tuple[Any, dict[str, Any]]:
    """Rebuild the model a checkpoint describes and load its weights (strict).

    Args:
        path_or_ckpt: a `.pt` path or a dict from `load_checkpoint`.
        device: a `torch.device` or a spec for `xpoint.runtime.resolve_device` (`auto`, `cpu`, ...).

    Returns:
        `(model, ckpt)`: the `XPointNet` in eval mode on `device`, and the checkpoint dict.
    """
    import torch

    from xpoint.errors import one_line
    from xpoint.models import build_model
    from xpoint.runtime import resolve_device

    if isinstance(path_or_ckpt, Mapping):
        ckpt = dict(path_or_ckpt)
    else:
        ckpt = load_checkpoint(path_or_ckpt)
    where = ckpt.get("path", "checkpoint")
    cfg = checkpoint_config(ckpt)
    try:
        _check_size_before_building(cfg, ckpt["state_dict"], where)
        model = build_model(cfg.model)
    except (UsageError, ValueError) as exc:  # e.g. an unknown backbone name
        raise CheckpointError(f"{where}: its config is invalid: {one_line(str(exc))}") from None
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise CheckpointError(
            f"{where}: weights do not fit the model its config describes "
            f"({' '.join(line.strip() for line in first[:3])})"
        ) from None
    if not isinstance(device, torch.device):
        device = resolve_device(str(device))
    model.to(device)
    model.eval()
    return model, ckpt


def _metrics_summary(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The headline numbers of a metrics dict (validation and self-check)."""
    keys = ("mIoU", "mAP", "mAUC", "MSE_sum", "MSE_mean", "num_samples", "epoch")
    out = pick(metrics, keys)
    for name in ("val", "self_check"):
        inner = nested_metrics(metrics.get(name))
        if inner is not None:
            out[name] = pick(inner, keys)
    before = metrics.get("before_projection")
    if isinstance(before, Mapping):
        out["before_projection"] = _metrics_summary(before)
    stages = metrics.get("projection")
    if isinstance(stages, Mapping):
        out["projection"] = {
            stage: pick(m, keys) for stage, m in stages.items() if isinstance(m, Mapping)
        }
    return out


def checkpoint_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """JSON-able metadata of a checkpoint (what `xpoint info` prints).

    Returns:
        `file`, `sha256`, `size_bytes`, `format`, `format_version`, `versions`, `created`,
        `task`, `backbone`, `baseline`, `prototypes` (count P, 0 for a baseline), `classes` (C),
        `parameters` (count), `metrics` (headline numbers), `provenance`, `projected`,
        `resume_state` (whether it can resume training), `config`.
    """
    from xpoint.io import to_jsonable
    from xpoint.runtime import file_sha256

    path = Path(path)
    ckpt = load_checkpoint(path, allow_resume_state=True)
    cfg = checkpoint_config(ckpt)
    state = ckpt["state_dict"]
    parameters = 0  # floating-point tensors except BatchNorm statistics (integer buffers skip)
    for name, tensor in state.items():
        if getattr(tensor, "is_floating_point", lambda: False)() and not name.endswith(
            ("running_mean", "running_var")
        ):
            parameters += int(tensor.numel())
    prototypes = 0
    if cfg.model.prototypes:
        classes = state.get("prototypes.prototype_class")
        prototypes = int(classes.shape[0]) if classes is not None else 0
    class_names = ckpt.get("class_names") or []
    info = {
        "file": str(path),
        "sha256": file_sha256(path),
        "size_bytes": path.stat().st_size,
        "format": ckpt["format"],
        "format_version": ckpt["format_version"],
        "versions": ckpt.get("versions", {}),
        "created": ckpt.get("created"),
        "task": cfg.model.task,
        "backbone": cfg.model.backbone,
        "baseline": not cfg.model.prototypes,
        "prototypes": prototypes,
        "classes": len(class_names),
        "parameters": parameters,
        "metrics": _metrics_summary(ckpt.get("metrics", {})),
        "provenance": ckpt.get("provenance", {}),
        "projected": ckpt.get("projection") is not None,
        "resume_state": "optimizer" in ckpt,
        "epoch": ckpt.get("epoch", ckpt.get("provenance", {}).get("epochs_done")),
        "config": ckpt["config"],
    }
    return to_jsonable(info)


def with_projection(
    ckpt: Mapping[str, Any],
    projection: Mapping[str, Any],
    state_dict: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A copy of `ckpt` carrying `projection` (and, if given, the projected weights).

    For `xpoint project`: the projection record (JSON-like plus tensors) replaces any earlier
    one, and resume-only entries are dropped (a projected model is not a training state).
    New weights make the recorded metrics describe another model, so they move to
    `metrics["before_projection"]`; re-measure with `xpoint evaluate` (and
    `xpoint.evaluate.record_self_check` for the self-check).
    """
    out = {key: value for key, value in ckpt.items() if key not in RESUME_KEYS and key != "path"}
    out["projection"] = dict(projection)
    if state_dict is not None:
        out["state_dict"] = {
            name: tensor.detach().to("cpu").contiguous().clone()
            for name, tensor in state_dict.items()
        }
        old = dict(out.get("metrics") or {})
        if old:
            earlier = old.pop("before_projection", None)  # projecting a projected model
            out["metrics"] = {"before_projection": earlier if earlier is not None else old}
    return out


def replace_projection(
    path: str | os.PathLike[str],
    projection: Mapping[str, Any],
    state_dict: Mapping[str, Any] | None = None,
    out: str | os.PathLike[str] | None = None,
) -> Path:
    """Load `path`, attach `projection` (and weights) with `with_projection`, save atomically.

    Writes to `out` when given, else replaces `path`. Returns the written path.
    """
    ckpt = load_checkpoint(path)
    return write_checkpoint_dict(
        out if out is not None else path, with_projection(ckpt, projection, state_dict)
    )


__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RESUME_KEYS",
    "build_checkpoint",
    "checkpoint_config",
    "checkpoint_info",
    "load_checkpoint",
    "load_model",
    "replace_projection",
    "save_checkpoint",
    "with_projection",
    "write_checkpoint_dict",
]
