"""The up-axis model file: one `.pt`, a plain dict of primitives and tensors, never executed.

    {
      "format": "xpoint.up_model", "format_version": 2,
      "versions": {...}, "created": "...",
      "candidate_ups": ["y", "-y", "z", "-z", "x", "-x"],   # the order of the probabilities
      "config": {"widths": [32, 64, 128], "hidden": 64, "n_points": 512,
                 "edge_k": 16, "edge_width": 32},       # edge_*: format 2 (format 1: no EdgeConv)
      "uncertain_below": 0.8,     # best probability below this: the choice is "uncertain"
      "state_dict": {name: tensor},
      "training": {...},          # train_up_model's record: data sha256, history, seconds
    }

Read like xpoint checkpoints (`xpoint.checkpoint`): `torch.load(weights_only=True)` after a
structure scan, so nothing in the file runs; then every field is checked before the network is
built. Any problem is one `CheckpointError` line naming the file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from xpoint.data.orient import CANDIDATE_UPS
from xpoint.errors import CheckpointError

FORMAT = "xpoint.up_model"
FORMAT_VERSION = 2


def build_up_model_dict(net: Any, training: Mapping[str, Any]) -> dict[str, Any]:
    """The file's dict for a trained `UpScorer` and `train_up_model`'s record."""
    from xpoint.checkpoint import _plain
    from xpoint.runtime import now_iso, versions

    cfg = training["config"]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "versions": _plain(versions()),
        "created": now_iso(),
        "candidate_ups": list(CANDIDATE_UPS),
        "config": {
            "widths": list(net.widths),
            "hidden": net.hidden,
            "n_points": cfg["n_points"],
            "edge_k": net.edge_k,
            "edge_width": net.edge_width,
        },
        "uncertain_below": float(training["uncertain_below"]),
        "state_dict": {
            k: v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()
        },
        "training": _plain(dict(training)),
    }


def save_up_model(path: str | os.PathLike[str], net: Any, training: Mapping[str, Any]) -> Path:
    """Write the model atomically; it is read back the safe way before it replaces `path`."""
    import torch

    from xpoint.io import atomic_path

    path = Path(path)
    data = build_up_model_dict(net, training)
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
        read_up_model(tmp)
    return path


def _fail(path: Path, problem: str) -> CheckpointError:
    return CheckpointError(f"{path}: not a usable up-axis model: {problem}")


def _check_config(path: Path, cfg: Any) -> dict[str, Any]:
    from xpoint.orientation.net import MAX_EDGE_K, MAX_WIDTH

    if not isinstance(cfg, Mapping):
        raise _fail(path, "config is not a mapping")
    widths, hidden, n = cfg.get("widths"), cfg.get("hidden"), cfg.get("n_points")
    ok_int = lambda v, lo, hi: type(v) is int and lo <= v <= hi  # noqa: E731
    if not isinstance(widths, list) or not 1 <= len(widths) <= 8:
        raise _fail(path, "config.widths must be a list of 1 to 8 layer widths")
    if not all(ok_int(w, 1, MAX_WIDTH) for w in widths) or not ok_int(hidden, 1, MAX_WIDTH):
        raise _fail(path, f"layer widths must be integers in [1, {MAX_WIDTH}]")
    if not ok_int(n, 16, 100_000):
        raise _fail(path, "config.n_points must be an integer in [16, 100000]")
    edge_k, edge_width = cfg.get("edge_k", 0), cfg.get("edge_width", 0)  # format 1: absent
    if not ok_int(edge_k, 0, MAX_EDGE_K):
        raise _fail(path, f"config.edge_k must be an integer in [0, {MAX_EDGE_K}]")
    if not ok_int(edge_width, 0, MAX_WIDTH) or (edge_k > 0 and edge_width < 1):
        raise _fail(path, f"config.edge_width must be an integer in [1, {MAX_WIDTH}]")
    return {
        "widths": widths,
        "hidden": hidden,
        "n_points": n,
        "edge_k": edge_k,
        "edge_width": edge_width,
    }


def read_up_model(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """Load and check an up-axis model file.

    Returns:
        The `UpScorer` (eval mode, CPU) and the file's dict without its `state_dict`.

    Raises:
        CheckpointError: missing, unreadable, unsafe, of a newer format or inconsistent.
    """
    import torch

    from xpoint.checkpoint import _safe_torch_load
    from xpoint.orientation.net import UpScorer

    path = Path(path)
    data = _safe_torch_load(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise _fail(path, f"its format is not {FORMAT!r} (an xpoint model checkpoint is not one)")
    version = data.get("format_version")
    if type(version) is not int or version < 1:
        raise _fail(path, f"invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: up-axis model format {version} is newer than this xpoint supports "
            f"({FORMAT_VERSION}); upgrade xpoint"
        )
    if data.get("candidate_ups") != list(CANDIDATE_UPS):
        raise _fail(path, f"candidate_ups must be {list(CANDIDATE_UPS)}")
    cfg = _check_config(path, data.get("config"))
    threshold = data.get("uncertain_below")
    if type(threshold) is not float or not 0.0 <= threshold <= 1.0:
        raise _fail(path, "uncertain_below must be a number in [0, 1]")
    state = data.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise _fail(path, "state_dict must map names to tensors")
    if not all(bool(torch.isfinite(v).all()) for v in state.values()):
        raise _fail(path, "the weights hold NaN or Inf")
    net = UpScorer(cfg["widths"], cfg["hidden"], cfg["edge_k"], cfg["edge_width"])
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise _fail(path, f"the weights do not fit its config ({lines[-1][:200]})") from None
    return net.eval(), {k: v for k, v in data.items() if k != "state_dict"}


__all__ = ["FORMAT", "FORMAT_VERSION", "build_up_model_dict", "read_up_model", "save_up_model"]
