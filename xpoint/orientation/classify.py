"""Which of a shape's six axis directions is up: the up-axis classifier at use.

    clf = load_up_classifier()                  # the shipped model (DEFAULT_UP_MODEL)
    choice = clf.choose(points)                 # points (M, 3) in the file's frame
    choice.up, choice.probabilities, choice.uncertain

The points are subsampled (seeded), centred and scaled, and turned to each candidate of
`CANDIDATE_UPS`; the network scores each view's uprightness, softmax over the six gives the
probabilities, averaged over `repeats` draws (each a fresh subsample and yaw about the view's
up). The choice is *uncertain* when its probability is below the model file's `uncertain_below`
(chosen on held-out training shapes: above it the choices there were right >= 95 % of the time).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.data.orient import CANDIDATE_UPS
from xpoint.orientation.views import candidate_views, subsample

DEFAULT_UP_MODEL = Path(__file__).resolve().parents[2] / "examples" / "models" / "up_axis_synth.pt"
"""The shipped up-axis model (trained on the synthetic benchmark; `examples/make_up_model.py`)."""

NO_UP_MODEL = "none"
"""The `up_model` value that turns the classifier off: `--up auto` then uses the xpoint model's
own familiarity score (the behaviour before the classifier)."""

DEFAULT_REPEATS = 8
"""Draws averaged per shape."""


@dataclass(frozen=True)
class UpChoice:
    """The classifier's answer for one shape.

    Attributes:
        up: the chosen candidate (the most probable).
        probabilities: candidate -> probability (sums to 1), in `CANDIDATE_UPS` order.
        margin: best probability minus the runner-up's.
        uncertain: best probability below the model's `uncertain_below`.
        model: the up-axis model file.
    """

    up: str
    probabilities: dict[str, float] = field(default_factory=dict)
    margin: float = 0.0
    uncertain: bool = False
    model: str = ""


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class UpClassifier:
    """An up-axis network and its settings (build with `load_up_classifier`).

    Attributes:
        net: the `UpScorer` (eval mode, CPU).
        n_points: points per view.
        uncertain_below: the uncertainty threshold.
        path: the model file.
    """

    def __init__(self, net: Any, n_points: int, uncertain_below: float, path: Path) -> None:
        self.net, self.n_points = net, int(n_points)
        self.uncertain_below, self.path = float(uncertain_below), Path(path)

    def views(self, points: np.ndarray, repeats: int, seed: int) -> np.ndarray:
        """(repeats, 6, n_points, 3) float32 candidate views of (M, 3) file-frame points."""
        rng = np.random.default_rng(seed)
        out = []
        for r in range(repeats):
            v = candidate_views(subsample(points, self.n_points, rng))
            out.append(v @ _yaw(2 * np.pi * r / repeats).T.astype(np.float32))
        return np.stack(out).astype(np.float32)

    def probabilities(
        self, points: np.ndarray, repeats: int = DEFAULT_REPEATS, seed: int = 0
    ) -> np.ndarray:
        """(6,) probability of each candidate of `CANDIDATE_UPS` being up; points (M, 3)."""
        import torch

        views = torch.from_numpy(self.views(np.asarray(points, dtype=np.float64), repeats, seed))
        with torch.inference_mode():
            probs = torch.softmax(self.net(views).double(), dim=-1).mean(0)
        return probs.numpy()

    def choose(self, points: np.ndarray, repeats: int = DEFAULT_REPEATS, seed: int = 0) -> UpChoice:
        """The most probable up of (M, 3) file-frame points, with the probabilities."""
        p = self.probabilities(points, repeats, seed)
        order = np.argsort(-p, kind="stable")
        best = float(p[order[0]])
        return UpChoice(
            up=CANDIDATE_UPS[int(order[0])],
            probabilities={u: round(float(v), 6) for u, v in zip(CANDIDATE_UPS, p)},
            margin=round(best - float(p[order[1]]), 6),
            uncertain=best < self.uncertain_below,
            model=str(self.path),
        )


@functools.lru_cache(maxsize=4)
def _cached(path: str, mtime_ns: int, size: int) -> UpClassifier:
    from xpoint.orientation.model_file import read_up_model

    net, meta = read_up_model(path)
    return UpClassifier(net, meta["config"]["n_points"], meta["uncertain_below"], Path(path))


def load_up_classifier(path: str | os.PathLike[str] | None = None) -> UpClassifier:
    """The classifier of an up-axis model file (None: `DEFAULT_UP_MODEL`); cached per file
    version, so explaining many shapes reads it once.

    Raises:
        CheckpointError: the file is missing, unsafe or not an up-axis model (one line naming it).
    """
    from xpoint.checkpoint import _safe_torch_load

    p = Path(DEFAULT_UP_MODEL if path is None else path)
    try:
        st = p.stat()
    except OSError:
        _safe_torch_load(p)  # raises the loader's one-line "no such file" / folder message
        raise
    return _cached(str(p), st.st_mtime_ns, st.st_size)


def resolve_up_classifier(up_model: Any) -> UpClassifier | None:
    """The classifier `up="auto"` uses for an `up_model` setting.

    Args:
        up_model: None (the default: `DEFAULT_UP_MODEL` when it is there; without it, e.g. in
            an installation without `examples/`, None with a warning), `NO_UP_MODEL` ("none":
            no classifier, None), a path to an up-axis model file, or an `UpClassifier`.

    Raises:
        CheckpointError: a named file that is not a usable up-axis model.
        UsageError: a value of another type.
    """
    from xpoint.errors import UsageError

    if isinstance(up_model, UpClassifier):
        return up_model
    if up_model is None:
        if not DEFAULT_UP_MODEL.is_file():
            import logging

            logging.getLogger("xpoint").warning(
                "--up auto: the shipped up-axis model %s is not there; using the model's own "
                "familiarity score instead (pass --up-model PATH)",
                DEFAULT_UP_MODEL,
            )
            return None
        return load_up_classifier(DEFAULT_UP_MODEL)
    if isinstance(up_model, (str, os.PathLike)):
        return None if os.fspath(up_model) == NO_UP_MODEL else load_up_classifier(up_model)
    raise UsageError(
        f"up_model must be a path, {NO_UP_MODEL!r} or an UpClassifier, got "
        f"{type(up_model).__name__}",
        parameter="up_model",
    )


def check_up_setting(up: str | None, up_model: Any) -> None:
    """Check an (`up`, `up_model`) pair before any work: `up_model` only with `up="auto"`,
    and a named file must be a usable up-axis model (read now; cached for the work).

    Raises:
        UsageError: `up_model` without `up="auto"`, or of a wrong type.
        CheckpointError: the file is not a usable up-axis model.
    """
    from xpoint.errors import UsageError

    if up_model is None:
        return
    if up != "auto":
        raise UsageError("up_model is used only with up='auto'", parameter="up_model")
    resolve_up_classifier(up_model)


__all__ = [
    "DEFAULT_REPEATS",
    "DEFAULT_UP_MODEL",
    "NO_UP_MODEL",
    "UpChoice",
    "UpClassifier",
    "check_up_setting",
    "load_up_classifier",
    "resolve_up_classifier",
]
