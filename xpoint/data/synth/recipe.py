"""The recipe registry and the region predicates recipes use to place affordance cores.

A recipe builds one object of its category from a random generator: a list of `Part`s (several
parts may share a name: all legs are "leg"), each saying where its affordance cores lie. The
recipe's `part_names` fix the part ids (index in that tuple), the same for every shape of the
category, so a chair without armrests simply has no "arm" points.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from xpoint.affordances import CATEGORY_AFFORDANCES
from xpoint.data.synth.parts import Part, PartPoints, Region

Builder = Callable[[np.random.Generator], list[Part]]


@dataclass(frozen=True)
class Recipe:
    """How to build one category.

    Attributes:
        category: the 3D-AffordanceNet category name (`semantic class`).
        part_names: part id -> name; a part's id is its name's index here.
        affordances: the affordances the recipe labels (the benchmark table's set).
        build: rng -> parts, in metres, y up, not yet centred.
    """

    category: str
    part_names: tuple[str, ...]
    affordances: tuple[str, ...]
    build: Builder

    @property
    def description(self) -> str:
        """The builder's docstring: what the recipe varies and where each affordance lies."""
        return (self.build.__doc__ or "").strip()


RECIPES: dict[str, Recipe] = {}
"""category -> Recipe, filled by `register` when the recipe modules are imported."""


def register(category: str, part_names: Sequence[str]) -> Callable[[Builder], Builder]:
    """Decorator: register `build` as the recipe of `category` with these part names.

    The recipe labels exactly the affordances of `CATEGORY_AFFORDANCES[category]`.
    """
    if category not in CATEGORY_AFFORDANCES:
        raise ValueError(f"{category!r} is not a 3D-AffordanceNet category")

    def deco(build: Builder) -> Builder:
        if category in RECIPES:
            raise ValueError(f"recipe for {category!r} registered twice")
        RECIPES[category] = Recipe(
            category, tuple(part_names), CATEGORY_AFFORDANCES[category], build
        )
        return build

    return deco


# ----------------------------------------------------------------------------- predicates
# Small combinators so recipes read like the sentence they encode:
#   {"contain": tags(INNER, INNER_BOTTOM), "pourable": either(tags(RIM), local_range(1, y0))}


def tags(*wanted: int) -> Region:
    """Points on faces with one of these tags."""
    arr = np.asarray(wanted)
    return lambda p: np.isin(p.tag, arr)


def local_range(axis: int, lo: float = -np.inf, hi: float = np.inf) -> Region:
    """Points whose local coordinate `axis` lies in [lo, hi]."""
    return lambda p: (p.local[:, axis] >= lo) & (p.local[:, axis] <= hi)


def world_box(lo: Sequence[float], hi: Sequence[float], tol: float = 1e-6) -> Region:
    """Points inside the axis-aligned world box [lo, hi] (widened by `tol`), e.g. a cavity."""
    lo_a = np.asarray(lo, dtype=np.float64) - tol
    hi_a = np.asarray(hi, dtype=np.float64) + tol
    return lambda p: np.all((p.points >= lo_a) & (p.points <= hi_a), axis=1)


def facing(direction: Sequence[float], min_cos: float = 0.7) -> Region:
    """Points whose outward normal is within acos(min_cos) of the world `direction`."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    return lambda p: p.normals @ d >= min_cos


def both(*preds: Region) -> Region:
    """All of the predicates (None counts as true)."""
    return lambda p: np.logical_and.reduce([_eval(f, p) for f in preds])


def either(*preds: Region) -> Region:
    """Any of the predicates (None counts as true)."""
    return lambda p: np.logical_or.reduce([_eval(f, p) for f in preds])


def _eval(pred: Region, p: PartPoints) -> np.ndarray:
    return np.ones(len(p.tag), dtype=bool) if pred is None else np.asarray(pred(p), dtype=bool)


def evaluate(pred: Region, p: PartPoints) -> np.ndarray:
    """Evaluate a region predicate on a part's points: (n,) bool (None is the whole part)."""
    return _eval(pred, p)


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One float uniform in [lo, hi)."""
    return float(rng.uniform(lo, hi))


def chance(rng: np.random.Generator, p: float) -> bool:
    """True with probability p."""
    return bool(rng.random() < p)
