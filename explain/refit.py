"""Compatibility name: the refits moved to `xpoint.models.refit`, since training pushes too."""

from xpoint.models.refit import *  # noqa: F403
from xpoint.models.refit import __all__, _log_density_and_grad  # noqa: F401
