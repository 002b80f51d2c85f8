"""The categories the synthetic generator knows: one recipe per 3D-AffordanceNet category.

Each recipe (see `RECIPES[name].description`) builds an object from parts, varies proportions,
part counts and part poses per shape, and labels exactly the affordances of the benchmark's
table (`xpoint.affordances.CATEGORY_AFFORDANCES`). Part ids index the recipe's `part_names`.

| module          | categories                                                   |
|-----------------|--------------------------------------------------------------|
| `containers.py` | Mug, Bowl, Vase, Bottle, TrashCan, Bag                       |
| `handheld.py`   | Knife, Scissors, Hat, Earphone, Faucet                       |
| `furniture.py`  | Chair, Table, Bed, Door                                      |
| `cabinets.py`   | StorageFurniture, Refrigerator, Microwave, Dishwasher        |
| `devices.py`    | Keyboard, Laptop, Display, Clock                             |
"""

from __future__ import annotations

from collections.abc import Sequence

from xpoint.affordances import CATEGORY_AFFORDANCES
from xpoint.data.synth import cabinets, containers, devices, furniture, handheld  # noqa: F401
from xpoint.data.synth.recipe import RECIPES, Recipe
from xpoint.errors import UsageError

CATEGORIES: tuple[str, ...] = tuple(c for c in CATEGORY_AFFORDANCES if c in RECIPES)
"""The categories with a recipe, in the benchmark table's (alphabetical) order."""

PART_NAMES: dict[str, tuple[str, ...]] = {c: RECIPES[c].part_names for c in CATEGORIES}
"""category -> part names; a point's `part_id` indexes its category's tuple."""


def get_recipe(category: str) -> Recipe:
    """The recipe of `category` (exact name, e.g. "Mug"); UsageError listing the known ones."""
    try:
        return RECIPES[category]
    except KeyError:
        raise UsageError(
            f"unknown synthetic category {category!r}; known: {', '.join(CATEGORIES)}"
        ) from None


def resolve_categories(categories: Sequence[str] | None) -> tuple[str, ...]:
    """Validate a category selection (None = all); keeps the given order, drops duplicates."""
    if categories is None:
        return CATEGORIES
    out: list[str] = []
    lookup = {c.lower(): c for c in CATEGORIES}
    for name in categories:
        canon = lookup.get(str(name).strip().lower())
        if canon is None:
            raise UsageError(f"unknown synthetic category {name!r}; known: {', '.join(CATEGORIES)}")
        if canon not in out:
            out.append(canon)
    if not out:
        raise UsageError("no categories selected")
    return tuple(out)
