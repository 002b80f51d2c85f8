"""`xpoint.reports.report_prepare`: reading and preparing shapes where the model is not."""

from __future__ import annotations

import errno

import numpy as np

import xpoint.testing.explanations as se
from xpoint.errors import DataError
from xpoint.explain.preparation import prepare_shapes
from xpoint.reports.report_prepare import Preparation, ShapeFailure, read_one, reason
from xpoint.reports.report_shapes import ShapeSource


def _source(path, index=None):
    return ShapeSource(key="k", label="label", path=path, index=index)


def _recipe(points, **options):
    return Preparation(prepare_shapes, {"config": {"data": {"num_points": points}}}, options)


def test_a_failure_keeps_its_stage_reason_and_errno():
    failure = ShapeFailure.of("reading", OSError(errno.ENOSPC, "No space left on device"))
    assert (failure.stage, failure.errno) == ("reading", errno.ENOSPC)
    assert failure.no_space and str(failure) == f"reading: {failure.reason}"
    assert "No space left" in failure.reason
    assert not ShapeFailure.of("explaining", ValueError("x")).no_space


def test_reason_names_foreign_errors_by_type_and_xpoint_errors_by_message():
    assert reason(ValueError("bad\n  value")) == "ValueError: bad value"
    assert reason(KeyError()) == "KeyError"
    assert reason(DataError("f.npy: not a NumPy file")) == "f.npy: not a NumPy file"


def test_read_one_returns_failures_with_their_stage(tmp_path):
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not numpy")
    got = read_one(_source(bad), _recipe(64))
    assert isinstance(got, ShapeFailure) and got.stage == "reading" and "bad.npy" in got.reason
    good = tmp_path / "good.npy"
    np.save(good, se.mug(100, np.random.default_rng(0))[0])
    got = read_one(_source(good), _recipe(64, top_k=0))  # explaining it would fail
    assert isinstance(got, ShapeFailure) and got.stage == "explaining" and "top_k" in got.reason


def test_a_preparation_prepares_as_prepare_shapes_does(tmp_path):
    path = tmp_path / "mug.npy"
    np.save(path, se.mug(300, np.random.default_rng(3))[0])
    got = read_one(_source(path), _recipe(64, seed=5, top_k=2))
    ckpt = {"config": {"data": {"num_points": 64}}}
    want = prepare_shapes(ckpt, [str(path)], seed=5, top_k=2)[0]
    assert got.key == want.key
    np.testing.assert_array_equal(got.prepared.prep.points, want.prepared.prep.points)
    np.testing.assert_array_equal(got.prepared.prep.indices, want.prepared.prep.indices)
    assert read_one(_source(path), None).points.shape == (300, 3)  # None: the shape as read
