"""`xpoint.lazy.preload`: modules imported on a thread, failures left to the caller."""

from __future__ import annotations

import sys

from xpoint.lazy import preload


def test_preload_imports_on_a_thread_and_leaves_failures_to_the_caller() -> None:
    sys.modules.pop("xpoint.testing.explanations", None)
    preload("no_such_module_anywhere", "xpoint.testing.explanations").join(timeout=60)
    assert "xpoint.testing.explanations" not in sys.modules  # stopped at the failure
    preload("xpoint.testing.explanations").join(timeout=60)
    assert "xpoint.testing.explanations" in sys.modules
