"""Preprocessing a user's cloud and mapping per-point results back onto it."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from xpoint.data.preprocess import (
    farthest_point_indices,
    nearest_indices,
    preprocess,
    resample_indices,
    statistical_inliers,
)
from xpoint.errors import DataError


def _fps_reference(points: np.ndarray, k: int) -> list[int]:
    """Obviously correct FPS: recompute every distance to the picked set each step."""
    picked = [0]
    while len(picked) < k:
        best, best_d = None, -1.0
        for i in range(len(points)):
            d = min(float(np.sum((points[i] - points[j]) ** 2)) for j in picked)
            if d > best_d:
                best, best_d = i, d
        picked.append(best)
    return picked


def test_fps_matches_reference() -> None:
    pts = np.random.default_rng(0).uniform(size=(60, 3))
    assert farthest_point_indices(pts, 15).tolist() == _fps_reference(pts, 15)
    with pytest.raises(ValueError):
        farthest_point_indices(pts, 61)


def test_fps_spreads_points() -> None:
    pts = np.concatenate(
        [np.zeros((50, 3)) + [0, 0, 0.01] * np.arange(50)[:, None], [[10.0, 0, 0]]]
    )
    idx = farthest_point_indices(pts, 2)
    assert idx.tolist() == [0, 50]


def test_resample_up_keeps_every_point() -> None:
    idx = resample_indices(10, 25, None, np.random.default_rng(0))
    assert idx.shape == (25,) and set(idx.tolist()) == set(range(10))
    assert idx[:10].tolist() == list(range(10))


def _messy_cloud(seed: int = 0, m: int = 3000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(m, 3)) * [2.0, 1.0, 0.5] + [10, 20, 30]
    x[[5, 17, 400]] = np.nan
    x[[9]] = [np.inf, 0, 0]
    return x


def test_preprocess_down_and_the_map_back() -> None:
    x = _messy_cloud()
    prep = preprocess(x, 512)
    m = x.shape[0]
    assert prep.points.shape == (512, 3) and prep.points.dtype == np.float32
    assert prep.indices.shape == (512,) and len(set(prep.indices.tolist())) == 512
    finite = np.isfinite(x).all(1)
    np.testing.assert_array_equal(prep.finite, finite)
    np.testing.assert_array_equal(prep.kept, finite)
    assert finite[prep.indices].all()
    # indices point into the ORIGINAL array (non-finite rows included in the numbering)
    restored = prep.points.astype(np.float64) * prep.scale + prep.centroid
    np.testing.assert_allclose(restored, x[prep.indices], rtol=1e-6, atol=1e-5)
    assert np.linalg.norm(prep.points, axis=1).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(prep.points.mean(0), 0, atol=1e-6)
    # first sampled point is the first finite point (FPS starts at index 0 of the finite cloud)
    assert prep.indices[0] == 0
    # nearest-neighbour map against brute force
    sampled = x[prep.indices]
    for j in np.flatnonzero(finite)[::37]:
        d = np.linalg.norm(sampled - x[j], axis=1)
        assert d[prep.nearest_sample[j]] == pytest.approx(d.min(), abs=1e-12)
    assert (prep.nearest_sample[~finite] == -1).all()
    # a sampled point maps to itself exactly
    np.testing.assert_array_equal(prep.nearest_sample[prep.indices], np.arange(512))
    values = np.arange(512 * 2, dtype=np.float32).reshape(512, 2)
    back = prep.to_original(values)
    assert back.shape == (m, 2) and back.dtype == np.float32
    np.testing.assert_array_equal(back[prep.indices], values)
    assert np.isnan(back[~finite]).all()
    np.testing.assert_array_equal(back[finite], values[prep.nearest_sample[finite]])
    ints = prep.to_original(torch.arange(512), fill=-1)
    assert ints.dtype == np.int64 and (ints[~finite] == -1).all()
    with pytest.raises(ValueError, match="512 rows"):
        prep.to_original(np.zeros(10))


def test_preprocess_up_with_duplicates_maps_to_first_copy() -> None:
    x = np.random.default_rng(1).normal(size=(100, 3))
    x[50] = x[10]  # two original points share coordinates
    prep = preprocess(x, 300, seed=4)
    assert prep.points.shape == (300, 3)
    assert prep.indices[:100].tolist() == list(range(100))
    np.testing.assert_array_equal(prep.nearest_sample[:100], np.arange(100))  # both map to self
    again = preprocess(x, 300, seed=4)
    np.testing.assert_array_equal(again.indices, prep.indices)
    assert not np.array_equal(preprocess(x, 300, seed=5).indices, prep.indices)


def test_outlier_removal_drops_far_points_but_still_maps_them() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1000, 3))
    x[[3, 700]] = [[40.0, 0, 0], [0, -55.0, 0]]
    inl = statistical_inliers(x)
    assert not inl[[3, 700]].any() and inl.mean() > 0.95
    prep = preprocess(x, 256, remove_outliers=True)
    assert not prep.kept[[3, 700]].any() and prep.finite.all()
    assert 3 not in prep.indices and 700 not in prep.indices
    assert (prep.nearest_sample[[3, 700]] >= 0).all()  # finite, so they get a value
    assert prep.scale < 10  # the outliers did not set the scale
    plain = preprocess(x, 256)
    assert plain.scale > 40


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((10, 2)), r"\(M, 3\)"),
        (np.zeros(30), r"\(M, 3\)"),
        (np.full((100, 3), np.nan), "only 0 of 100 points have finite coordinates"),
        (np.array([["a", "b", "c"]] * 20), "real numbers"),
        (np.ones((5, 3)), "at least 16"),
    ],
)
def test_refusals_name_the_file(points, message) -> None:
    with pytest.raises(DataError, match=message) as err:
        preprocess(points, 64, path="scan.ply")
    assert str(err.value).startswith("scan.ply: ")


@pytest.mark.parametrize("m, n", [(3000, 512), (700, 2048), (1, 1), (5000, 3)])
def test_nearest_indices_equal_scipy_kdtree(m: int, n: int) -> None:
    spatial = pytest.importorskip("scipy.spatial")
    rng = np.random.default_rng(m + n)
    queries = rng.normal(size=(m, 3)) * [3.0, 1.0, 0.2]
    points = rng.normal(size=(n, 3)) * [3.0, 1.0, 0.2]
    expected = spatial.cKDTree(points).query(queries, k=1)[1]
    np.testing.assert_array_equal(nearest_indices(queries, points), expected)


def test_nearest_indices_in_blocks_and_ties_to_the_lower_index(monkeypatch) -> None:
    pre = sys.modules[nearest_indices.__module__]  # xpoint.data.preprocess is also a function
    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    queries = np.array([[0.9, 0, 0], [0.5, 0, 0], [-5.0, 0, 0], [2.0, 0, 0]])
    monkeypatch.setattr(pre, "_KNN_CHUNK_ELEMENTS", 4)  # one query per block
    np.testing.assert_array_equal(pre.nearest_indices(queries, points), [1, 0, 3, 1])


def test_preprocess_map_back_equals_the_kdtree_map() -> None:
    spatial = pytest.importorskip("scipy.spatial")
    x = _messy_cloud(3, m=4000)
    prep = preprocess(x, num_points=512)
    finite = np.isfinite(x).all(axis=1)
    nn = spatial.cKDTree(x[prep.indices]).query(x[finite], k=1)[1]
    np.testing.assert_array_equal(prep.nearest_sample[finite], nn)


def test_scene_checks_give_the_same_plane_every_run() -> None:
    """The RANSAC plane is the same every run: open3d's on several threads, whose iterations
    share one random generator, changed from run to run (on these shapes 4 and 2 different
    inlier counts in 8 runs); it ran on one thread, and now runs in NumPy (`xpoint.data.ransac`)."""
    from xpoint.data.scans import plane_inliers
    from xpoint.data.synth import generate_shape

    for category in ("Knife", "Scissors"):
        points = np.asarray(generate_shape(category, 2, num_points=2048).points, dtype=np.float64)
        masks = [plane_inliers(points, seed=0) for _ in range(8)]
        assert all(np.array_equal(masks[0], m) for m in masks[1:]), category
