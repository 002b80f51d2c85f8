"""The one JSON sanitiser: strict JSON out of metrics, audits and report data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from xpoint.metrics import to_json
from xpoint.reports.viewer import nan_to_none


def test_json_safe_gives_strict_json() -> None:
    data = {
        1: np.float32(0.5),
        "nan": math.nan,
        "inf": np.float64(np.inf),
        "arr": np.array([[1, 2], [3, 4]], dtype=np.int64),
        "flag": np.bool_(True),
        "path": Path("a/b.h5"),
        "nested": ({"x": -math.inf},),
    }
    out = to_json(data)
    assert out == {
        "1": 0.5,
        "nan": None,
        "inf": None,
        "arr": [[1, 2], [3, 4]],
        "flag": True,
        "path": "a/b.h5",
        "nested": [{"x": None}],
    }
    json.dumps(out, allow_nan=False)  # strict JSON accepts it
    assert nan_to_none(data) == out  # the same function everywhere
