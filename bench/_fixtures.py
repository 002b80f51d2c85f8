"""What the bench scripts share: a model to time (run them as `python bench/<script>.py`, which
puts this folder on sys.path)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def projected_model(folder: Path, preset: str, seed: int, points: int | None = None) -> Path:
    """An untrained `preset` model (at `points` points, default the preset's) projected onto 8
    random shapes (top-k 5): the cost of explaining and reporting, without training first."""
    import torch
    from xpoint.explain.projection import apply_projection, project_prototypes

    from xpoint.checkpoint import load_checkpoint, save_checkpoint, write_checkpoint_dict
    from xpoint.config import resolve_config
    from xpoint.data.h5 import ShapeDataset, write_dataset
    from xpoint.models import build_model

    overrides = [] if points is None else [f"data.num_points={points}"]
    cfg = resolve_config(preset, overrides=overrides)
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    path = save_checkpoint(folder / "model.pt", model, cfg)
    rng = np.random.default_rng(seed)
    n = cfg.data.num_points
    labels = (rng.random((8, n, 18)) > 0.9).astype(np.float32)
    split = write_dataset(
        folder / "proj.h5",
        rng.normal(size=(8, n, 3)).astype(np.float32),
        labels,
        [f"s{i}" for i in range(8)],
        ["Mug"] * 8,
    )
    result = project_prototypes(model, ShapeDataset(split), top_k=5, batch_size=8, progress=False)
    write_checkpoint_dict(path, apply_projection(load_checkpoint(path), result))
    return path
