"""Compatibility name: `RunningTopK` moved to `xpoint.models.topk`, since training pushes too."""

from xpoint.models.topk import RunningTopK

__all__ = ["RunningTopK"]
