"""`python -m xpoint` is the `xpoint` console script."""

from xpoint.cli import console

console()
