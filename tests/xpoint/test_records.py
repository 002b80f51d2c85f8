"""Typed records read the stored dicts and write them back unchanged (unknown keys kept)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from xpoint.records import (
    AuditSummary,
    FileRecord,
    ProjectionCase,
    ProjectionRecord,
    PrototypeProjection,
    ThresholdCheck,
)

STORED = {
    "format_version": 1,
    "created": "2026-01-01T00:00:00+00:00",
    "settings": {"top_k": 2, "refit": "cap", "new_setting": 7},
    "projection_set": {"path": "train.h5", "sha256": "ab" * 32, "shapes": 8, "points": 128},
    "source_checkpoint": {"path": "model.pt", "sha256": "cd" * 32},
    "prototypes": [
        {
            "prototype": 0,
            "class_index": 3,
            "class_name": "openable",
            "projected": True,
            "source": {"shape_index": 5, "shape_id": "s5", "category": "Door", "point_index": 9},
            "examples": [{"shape_id": "s5", "activation": 0.9}, {"shape_id": "s2"}],
        }
    ],
    "duplicates": [[0, 1]],
    "future_key": {"anything": [1, 2]},
}


def test_projection_record_round_trip() -> None:
    record = ProjectionRecord.from_dict(STORED)
    assert record.settings.top_k == 2 and record.settings.extra == {"new_setting": 7}
    assert isinstance(record.projection_set, FileRecord) and record.projection_set.shapes == 8
    assert record.validation_set is None
    proto = record.prototypes[0]
    assert isinstance(proto, PrototypeProjection) and isinstance(proto.source, ProjectionCase)
    assert proto.source.category == "Door" and [e.shape_id for e in proto.examples] == ["s5", "s2"]
    assert record.extra == {"future_key": {"anything": [1, 2]}}
    out = record.to_dict()
    assert out == STORED and list(out) == list(STORED)  # what was read, written back
    record.validation_set = FileRecord(path="val.h5")
    assert record.to_dict()["validation_set"]["path"] == "val.h5"  # a field set since is written
    built = FileRecord(path="x.h5").to_dict()  # one built in code writes every field
    assert built == {"path": "x.h5", "sha256": None, "shapes": None, "points": None}


def test_audit_summary() -> None:
    summary = AuditSummary.from_dict(
        {
            "schema": "xpoint.audit",
            "counts": {"prototypes": 4, "dead": 1},
            "means": {"purity": math.nan},
            "thresholds": [{"name": "max_dead", "value": 1, "threshold": 0, "passed": False}],
            "passed": False,
        }
    )
    assert summary.counts["dead"] == 1 and math.isnan(summary.means["purity"])
    assert summary.thresholds == [ThresholdCheck("max_dead", 1, 0, False)]
    assert not summary.passed and summary.schema_version == 1


@pytest.mark.parametrize(
    "cls", [FileRecord, ProjectionCase, PrototypeProjection, ProjectionRecord, AuditSummary]
)
def test_every_field_has_a_docstring(cls: type) -> None:
    """The field docstrings are the schema: each field is described right below it."""
    import ast
    import inspect

    source = inspect.getsource(cls)
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    described = {
        node.target.id
        for node, after in zip(body, body[1:], strict=False)
        if isinstance(node, ast.AnnAssign)
        and isinstance(node.target, ast.Name)
        and isinstance(after, ast.Expr)
        and isinstance(after.value, ast.Constant)
    }
    assert {f.name for f in dataclasses.fields(cls)} == described
