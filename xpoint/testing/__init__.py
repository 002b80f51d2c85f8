"""Helpers shared by tests, examples and users: a tiny model config, a small synthetic benchmark,
a toy split, and (`xpoint.testing.explanations`) hand-built explanations with page checks.

    from xpoint.testing import make_synthetic_split, tiny_config
    from xpoint.train import train

    data = make_synthetic_split(tmp, n_train=16, n_val=8, num_points=128, seed=0)
    summary = train(tiny_config(), data, tmp / "run", device="cpu")     # a few seconds on a CPU

The "tiny" backbone (`xpoint.models.tiny`) is a per-point MLP with a global context vector: it
learns something, in seconds, but it is not a model to report numbers with.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.config import Config, Task, deep_merge, from_dict, to_dict

TINY_OVERRIDES: dict[str, Any] = {
    "model": {"backbone": "tiny", "feature_dim": 16, "width": 0.5, "prototypes_per_class": 2},
    "data": {"num_points": 128},
    "augment": {"jitter": 0.01},
    "train": {
        "epochs": 2,
        "batch_size": 4,
        "eval_batch_size": 8,
        "lr": 3e-3,
        "self_check": 0,
        "last_layer_epochs": 1,
    },
}
"""What `tiny_config` changes from the defaults."""

_SECTIONS = ("model", "data", "augment", "loss", "train")


def tiny_config(task: Task = "multiclass", prototypes: bool = True, **overrides: Any) -> Config:
    """A config that trains in seconds on a CPU: the tiny backbone, D = 16, 128 points, 2 epochs.

    Args:
        task: "multiclass" (19 classes with No Label) or "multilabel" (18 sigmoids).
        prototypes: False builds the baseline (plain head).
        **overrides: per section, a dict merged into it (`train={"epochs": 1}`,
            `model={"backbone": "pointnet2_ssg"}`), or `seed=3`.

    Returns:
        A validated `Config` (unknown keys raise `xpoint.errors.UsageError`).
    """
    unknown = sorted(set(overrides) - set(_SECTIONS) - {"seed"})
    if unknown:
        raise TypeError(
            f"tiny_config: unknown override(s) {', '.join(unknown)}; expected "
            f"{', '.join(_SECTIONS)} (dicts) or seed"
        )
    data = deep_merge(to_dict(Config()), TINY_OVERRIDES)
    data["model"] = {**data["model"], "task": task, "prototypes": bool(prototypes)}
    for section in _SECTIONS:
        if section in overrides:
            data = deep_merge(data, {section: dict(overrides[section])})
    if "seed" in overrides:
        data["seed"] = overrides["seed"]
    return from_dict(data)


def make_synthetic_split(
    tmp_dir: str | os.PathLike[str],
    n_train: int = 16,
    n_val: int = 8,
    num_points: int = 128,
    seed: int = 0,
    categories: list[str] | None = None,
) -> Path:
    """Write a small synthetic benchmark (`train.h5`, `val.h5`) into `tmp_dir/synth`.

    Uses `xpoint.data.synth.write_benchmark`, so the shapes carry known affordance regions.

    Returns:
        The folder holding `train.h5` and `val.h5` (pass it to `xpoint.train.train`).
    """
    from xpoint.data.synth import write_benchmark

    out = Path(tmp_dir) / "synth"
    write_benchmark(
        out,
        n_train=n_train,
        n_val=n_val,
        num_points=num_points,
        seed=seed,
        categories=categories,
        overwrite=True,
    )
    return out


def _toy_arrays(
    shapes: int, seed: int, num_points: int, soft_lift: bool
) -> tuple[np.ndarray, np.ndarray]:
    """`toy_split`'s clouds (S, N, 3) and soft labels (S, N, 18) (see there)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(shapes, num_points, 3)).astype(np.float32)
    labels = np.zeros((shapes, num_points, 18), np.float32)
    region = (pts[..., 0] > 0).astype(int) + 2 * (pts[..., 1] > 0)
    for r, a in enumerate([0, 1, 7]):
        labels[..., a][region == r] = 1.0
    if soft_lift:
        labels[..., 2] = 0.4 * (pts[..., 2] > 0)
    return pts, labels


def toy_samples(shapes: int = 6, num_points: int = 64, seed: int = 0) -> list[dict[str, Any]]:
    """`toy_split`'s clouds (without the soft lift) as in-memory samples: a list of
    `{"points": (N, 3), "labels": (N, 18)}` float32 tensors, for code that takes a map-style
    dataset."""
    import torch

    pts, labels = _toy_arrays(shapes, seed, num_points, soft_lift=False)
    return [
        {"points": torch.from_numpy(p), "labels": torch.from_numpy(y)}
        for p, y in zip(pts, labels, strict=True)
    ]


def toy_split(
    path: str | os.PathLike[str],
    shapes: int,
    seed: int,
    num_points: int = 64,
    *,
    categories: Sequence[str] = ("Bowl", "Mug"),
    soft_lift: bool = True,
) -> Path:
    """Write an `.h5` split of random clouds whose quadrant in (x, y) decides the affordance.

    Points are standard normal; x <= 0, y <= 0 is grasp, x > 0, y <= 0 contain, x <= 0, y > 0
    wrap_grasp, x > 0, y > 0 nothing. With `soft_lift`, "lift" scores 0.4 (below the 0.5
    threshold everywhere, so it must never count) where z > 0. Shape i is `toy<seed>_<iii>` of
    category `categories[i % len(categories)]`.

    Returns:
        `path`.
    """
    from xpoint.data.h5 import write_dataset

    pts, labels = _toy_arrays(shapes, seed, num_points, soft_lift)
    ids = [f"toy{seed}_{i:03d}" for i in range(shapes)]
    cats = [categories[i % len(categories)] for i in range(shapes)]
    return write_dataset(path, pts, labels, ids, cats, overwrite=True)


def make_tiny_checkpoint(
    path: str | os.PathLike[str],
    task: Task = "multiclass",
    prototypes: bool = True,
    seed: int = 0,
    **overrides: Any,
) -> Path:
    """Save an untrained tiny model as an xpoint checkpoint (instant; for explain/report tests).

    The weights are the seeded initialisation of `tiny_config(task, prototypes, **overrides)`.

    Returns:
        `path`.
    """
    import torch

    from xpoint.checkpoint import save_checkpoint
    from xpoint.models import build_model

    cfg = tiny_config(task, prototypes, seed=seed, **overrides)
    with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG alone
        torch.manual_seed(seed)
        model = build_model(cfg.model)
    return save_checkpoint(path, model, cfg, provenance={"seed": seed, "trained": False})


def pushed_toy_health(select: str) -> dict[str, Any]:
    """A fresh tiny model (seed 0) pushed onto `toy_samples()` with `select` (the `keep`
    refit), its anchors checked to lie on their sources (`assert_anchors_on_sources`); returns
    its `xpoint.health.prototype_health` on the same shapes."""
    import torch

    from xpoint.health import prototype_health
    from xpoint.models.push import push_prototypes
    from xpoint.models.xpointnet import build_model

    data = toy_samples()
    torch.manual_seed(0)
    model = build_model(tiny_config().model)
    sources = push_prototypes(model, data, refit="keep", select=select, batch_size=4)
    assert_anchors_on_sources(model, data, sources)
    return prototype_health(model, data)


def assert_anchors_on_sources(model: Any, samples: Sequence[dict[str, Any]], sources: dict) -> None:
    """Check a push: every prototype with candidates has its anchor on the unit feature of the
    (shape, point) `push_prototypes` names as its source, a point of the prototype's class
    (multi-class target). `samples` are what was pushed onto, in order."""
    import torch

    from xpoint.data.transforms import multiclass_targets

    model.eval()
    with torch.no_grad():
        feats = torch.cat([model(d["points"][None]).features for d in samples])
    target = multiclass_targets(torch.stack([d["labels"] for d in samples]))
    protos = model.prototypes
    for j in torch.nonzero(sources["has_candidates"]).flatten().tolist():
        s, n = int(sources["shape"][j]), int(sources["point"][j])
        assert int(target[s, n]) == int(protos.prototype_class[j]), (j, s, n)
        unit = torch.nn.functional.normalize(feats[s, n], dim=0)
        assert float(unit @ protos.anchors[j].detach()) > 1 - 1e-5, j


__all__ = [
    "TINY_OVERRIDES",
    "assert_anchors_on_sources",
    "pushed_toy_health",
    "make_synthetic_split",
    "make_tiny_checkpoint",
    "tiny_config",
    "toy_samples",
    "toy_split",
]
