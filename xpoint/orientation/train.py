"""Train the up-axis classifier on the synthetic benchmark's training shapes (y up).

    net, record = train_up_model("data/synth/train.h5", UpTrainConfig(epochs=30))
    save_up_model("examples/models/up_axis_synth.pt", net, record)   # xpoint.orientation.model_file

Every `holdout_every`-th training shape is held out: the epoch and the uncertainty threshold are
chosen on it (each held-out shape in each of the six up directions, a fixed random yaw and tilt).
The validation split and real objects are never looked at here. Every random choice comes from
`seed`, so the same data, config and torch version give the same model.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.data.orient import CANDIDATE_UPS
from xpoint.orientation.views import (
    Augmentation,
    candidate_views,
    evaluation_sample,
    subsample,
    training_sample,
)


@dataclass(frozen=True)
class UpTrainConfig:
    """How `train_up_model` trains (all recorded in the model file).

    Attributes:
        epochs: passes over the training shapes (each a fresh random re-orientation).
        n_points: points per view, in training and at use.
        batch_size: shapes per step (each 6 views).
        lr: AdamW learning rate (cosine decay to 5 % of it).
        weight_decay: AdamW weight decay.
        holdout_every: every k-th training shape is held out to choose the epoch and threshold.
        widths, hidden: the network's size (`UpScorer`).
        edge_k, edge_width: its EdgeConv layer (`UpScorer`; edge_k 0: none).
        min_accuracy: the uncertainty threshold is the smallest best-probability above which
            the held-out choices are right at least this often.
        seed: seeds the split of nothing (it is fixed), the initial weights and every
            augmentation.
        aug: the training perturbations.
    """

    epochs: int = 40
    n_points: int = 384
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    holdout_every: int = 10
    widths: tuple[int, ...] = (64, 128, 256)
    hidden: int = 128
    edge_k: int = 16
    edge_width: int = 32
    min_accuracy: float = 0.95
    seed: int = 0
    aug: Augmentation = field(default_factory=Augmentation)


def holdout_split(n: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, held-out indices): every `every`-th of n shapes (from index 0) held out."""
    idx = np.arange(n)
    held = idx % every == 0
    return idx[~held], idx[held]


def evaluation_inputs(
    shapes: np.ndarray, seed: int, max_tilt_deg: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Fixed evaluation inputs: each y-up shape in each of the six up directions (random yaw and
    tilt), in its file frame.

    Args:
        shapes: (S, M, 3) y-up shapes.

    Returns:
        points (6S, M, 3) float64 and labels (6S,) int64 (the true up's index).
    """
    rng = np.random.default_rng(seed)
    points, labels = [], []
    for pts in shapes:
        for k, up in enumerate(CANDIDATE_UPS):
            points.append(evaluation_sample(pts, rng, up, max_tilt_deg))
            labels.append(k)
    return np.stack(points), np.asarray(labels, dtype=np.int64)


def evaluation_views(points: np.ndarray, n_points: int, seed: int) -> np.ndarray:
    """(B, 6, n_points, 3) one seeded draw of candidate views per (B, M, 3) file-frame input."""
    rng = np.random.default_rng(seed)
    return np.stack([candidate_views(subsample(p, n_points, rng)) for p in points])


def probabilities(net: Any, views: np.ndarray, batch: int = 64) -> np.ndarray:
    """(B, 6) softmax over each input's candidate views; `views` (B, 6, N, 3)."""
    import torch

    out = []
    net.eval()
    with torch.inference_mode():
        for i in range(0, len(views), batch):
            logits = net(torch.from_numpy(np.ascontiguousarray(views[i : i + batch])))
            out.append(torch.softmax(logits, dim=-1).numpy())
    return np.concatenate(out) if out else np.zeros((0, len(CANDIDATE_UPS)))


def uncertainty_threshold(probs: np.ndarray, labels: np.ndarray, min_accuracy: float) -> float:
    """The smallest t such that the choices whose best probability is >= t are right at least
    `min_accuracy` of the time (1.0 when no t achieves it)."""
    best = probs.max(1)
    right = probs.argmax(1) == labels
    for t in np.unique(np.round(best, 4)):
        sel = best >= t
        if sel.any() and right[sel].mean() >= min_accuracy:
            return float(t)
    return 1.0


def _epoch(net, opt, sched, shapes, order, rng, cfg) -> tuple[float, float]:  # noqa: ANN001
    import torch

    net.train()
    losses, hits = [], 0
    for i in range(0, len(order), cfg.batch_size):
        batch = [
            training_sample(shapes[j], rng, cfg.n_points, cfg.aug)
            for j in order[i : i + cfg.batch_size]
        ]
        views = torch.from_numpy(np.stack([b[0] for b in batch]))
        labels = torch.tensor([b[1] for b in batch])
        logits = net(views)
        loss = torch.nn.functional.cross_entropy(logits, labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        hits += int((logits.argmax(1) == labels).sum())
    return float(np.mean(losses)), hits / len(order)


def train_up_model(
    train_h5: str | Path,
    cfg: UpTrainConfig = UpTrainConfig(),
    log: Callable[[str], None] = print,
) -> tuple[Any, dict[str, Any]]:
    """Train an `UpScorer` on a y-up training split; keep the epoch best on the held-out shapes.

    Returns:
        The network (eval mode, the best epoch's weights) and its record: `config`, `data`
        (path, sha256, shape counts), `history` (per epoch: loss, train / held-out accuracy),
        `best_epoch`, `holdout_accuracy` (one draw per input, what chose the epoch),
        `holdout_accuracy_at_use` (as `UpClassifier` predicts: `repeats_at_use` draws averaged),
        `uncertain_below` (the threshold, from the at-use probabilities), `seconds`.
    """
    import torch

    from xpoint.data.h5 import read_split
    from xpoint.orientation.classify import DEFAULT_REPEATS, UpClassifier
    from xpoint.orientation.net import UpScorer
    from xpoint.runtime import file_sha256

    if cfg.epochs < 1:
        raise ValueError(f"train_up_model: epochs must be >= 1, got {cfg.epochs}")
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    coords = read_split(train_h5)["coords"]
    train_idx, held_idx = holdout_split(len(coords), cfg.holdout_every)
    held_points, held_labels = evaluation_inputs(coords[held_idx], cfg.seed + 1)
    held_views = evaluation_views(held_points, cfg.n_points, cfg.seed + 2)
    net = UpScorer(cfg.widths, cfg.hidden, cfg.edge_k, cfg.edge_width)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * -(-len(train_idx) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s, steps) / steps))
    )
    history: list[dict[str, Any]] = []
    best: tuple[float, int, dict[str, Any] | None] = (-1.0, 0, None)
    for epoch in range(1, cfg.epochs + 1):
        loss, acc = _epoch(net, opt, sched, coords, rng.permutation(train_idx), rng, cfg)
        held_acc = float((probabilities(net, held_views).argmax(1) == held_labels).mean())
        history.append({"epoch": epoch, "loss": loss, "train_accuracy": acc,
                        "holdout_accuracy": held_acc})  # fmt: skip
        log(f"epoch {epoch:3d}  loss {loss:.4f}  train {acc:.3f}  holdout {held_acc:.3f}")
        if held_acc > best[0]:
            best = (held_acc, epoch, copy.deepcopy(net.state_dict()))
    assert best[2] is not None  # an epoch ran (checked above) and its accuracy is >= 0
    net.load_state_dict(best[2])
    clf = UpClassifier(net.eval(), cfg.n_points, 0.0, Path("."))
    probs = np.stack([clf.probabilities(p) for p in held_points])  # as at use (`classify`)
    record = {
        "config": {**asdict(cfg), "widths": list(cfg.widths)},
        "data": {
            "path": str(train_h5),
            "sha256": file_sha256(train_h5),
            "train_shapes": len(train_idx),
            "holdout_shapes": len(held_idx),
        },  # fmt: skip
        "history": history,
        "best_epoch": best[1],
        "holdout_accuracy": best[0],
        "holdout_accuracy_at_use": float((probs.argmax(1) == held_labels).mean()),
        "repeats_at_use": DEFAULT_REPEATS,
        "uncertain_below": uncertainty_threshold(probs, held_labels, cfg.min_accuracy),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return net.eval(), record


__all__ = [
    "UpTrainConfig",
    "evaluation_inputs",
    "evaluation_views",
    "holdout_split",
    "probabilities",
    "train_up_model",
    "uncertainty_threshold",
]
