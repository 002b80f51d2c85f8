"""The colours of the 19 classes: the figures, pages and viewers of `xpoint.reports` and the
coloured `points.ply` of `xpoint.explain.points_export` use this one palette."""

from __future__ import annotations

AFFORDANCE_COLORS: tuple[str, ...] = (
    "#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4",
    "#f032e6", "#9dc81e", "#469990", "#9a6324", "#000075", "#800000",
    "#808000", "#e6b800", "#b58ce6", "#2ecc8f", "#ff7fa8", "#d9a066",
    "#c4c4c8",
)  # fmt: skip
"""One colour per CLASS_NAMES entry (19): 18 distinct affordance colours, then grey (No Label)."""

__all__ = ["AFFORDANCE_COLORS"]
