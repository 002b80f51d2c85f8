"""Make `hostile_corpus.py` importable by the security tests (pytest runs in importlib mode,
which does not put test folders on sys.path)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
