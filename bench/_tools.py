"""What the bench scripts share that imports nothing heavy, so a script may use it before
`xpoint.tuning.apply` (which must run before torch and NumPy load): the repository root, the
arguments of the report benchmarks and the stage timers of the `*_stages.py` scripts."""

from __future__ import annotations

import argparse
import functools
import importlib
import time
from collections.abc import Callable, MutableMapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """--model (the shipped model), --data (an .h5 split; None: synthetic val shapes), --shapes
    (200) and --rounds (3), as the report benchmarks take them."""
    parser.add_argument(
        "--model", type=Path, default=ROOT / "examples/models/xpointnet_pn2_synth.pt"
    )
    parser.add_argument("--data", type=Path, default=None, help="an .h5 split")
    parser.add_argument("--shapes", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)


def wrap_stage(
    totals: MutableMapping[str, float],
    module: str,
    path: str,
    label: str,
    clock: Callable[[], float] = time.perf_counter,
    also: Sequence[str] = (),
) -> bool:
    """Replace `module.path` (a function, a method or a classmethod) by one that adds the
    `clock` seconds of every call to `totals[label]`; the modules in `also` that imported the
    same function by name get the timed one too. False (nothing wrapped) when the code measured
    has no such stage (an older checkout)."""
    owner: Any = importlib.import_module(module)
    *parents, name = path.split(".")
    for part in parents:
        owner = getattr(owner, part)
    raw = vars(owner).get(name) if isinstance(owner, type) else getattr(owner, name, None)
    if raw is None:
        return False
    is_classmethod = isinstance(raw, classmethod)
    func = raw.__func__ if is_classmethod else raw

    @functools.wraps(func)
    def timed(*args: Any, **kwargs: Any) -> Any:
        start = clock()
        try:
            return func(*args, **kwargs)
        finally:
            totals[label] = totals.get(label, 0.0) + clock() - start

    setattr(owner, name, classmethod(timed) if is_classmethod else timed)
    for other in also:
        imported = importlib.import_module(other)
        if getattr(imported, name, None) is func:
            setattr(imported, name, timed)
    return True
