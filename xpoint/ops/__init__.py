"""Point-cloud ops: sampling, neighbourhoods, gathers and interpolation (pure PyTorch).

The fast, batched versions live in `xpoint.ops.sampling` (its `__all__` is this package's);
`xpoint.ops.reference` holds slow, obviously correct loop versions used as test oracles.
"""

from xpoint.ops import sampling
from xpoint.ops.sampling import *  # noqa: F403  (the names of sampling.__all__)

__all__ = list(sampling.__all__)
