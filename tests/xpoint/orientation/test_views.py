"""Re-orientations and candidate views of the up-axis classifier (xpoint.orientation.views)."""

from __future__ import annotations

import numpy as np
import pytest

from xpoint.data.orient import CANDIDATE_UPS, orient_points
from xpoint.orientation.views import (
    Augmentation,
    candidate_views,
    evaluation_sample,
    hidden_point_removal,
    normalise,
    tilt_yaw,
    to_file_frame,
    training_sample,
)


def _stick(n: int = 400, seed: int = 0) -> np.ndarray:
    """A y-up stick with a heavy foot: its long axis is up."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 1, n)
    return np.c_[rng.normal(0, 0.02, n), 3 * t**2, rng.normal(0, 0.02, n)]


def _long_axis(points: np.ndarray) -> np.ndarray:
    p = points - points.mean(0)
    return np.linalg.eigh(p.T @ p)[1][:, -1]


def test_tilt_yaw_is_a_proper_rotation_tilting_up_by_at_most_the_bound() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        r = tilt_yaw(rng, 10.0)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
        assert np.degrees(np.arccos(np.clip((r @ [0, 1, 0])[1], -1, 1))) <= 10.0 + 1e-9


@pytest.mark.parametrize("up", CANDIDATE_UPS)
def test_the_true_ups_candidate_view_is_the_upright_shape(up: str) -> None:
    pts = _stick()
    file_pts = to_file_frame(pts, up)
    assert np.allclose(orient_points(file_pts, up), pts)
    views = candidate_views(file_pts)
    assert views.shape == (6, len(pts), 3) and views.dtype == np.float32
    np.testing.assert_allclose(views[CANDIDATE_UPS.index(up)], normalise(pts), atol=1e-6)


def test_normalise_centres_and_scales_into_the_unit_sphere() -> None:
    p = normalise(_stick() * 7 + 3)
    assert np.allclose(p.mean(0), 0) and np.isclose(np.linalg.norm(p, axis=1).max(), 1.0)


def test_training_sample_labels_the_upright_view_and_is_seeded() -> None:
    aug = Augmentation(partial=0.5)
    for seed in range(6):
        views, label = training_sample(_stick(), np.random.default_rng(seed), 128, aug)
        again, label2 = training_sample(_stick(), np.random.default_rng(seed), 128, aug)
        assert views.shape == (6, 128, 3) and label == label2 and np.array_equal(views, again)
        axis = _long_axis(views[label])
        assert abs(axis[1]) > np.cos(np.radians(15))  # up to the tilt, scale and jitter


def test_evaluation_sample_puts_the_shape_in_the_file_frame_of_up() -> None:
    up_vec = {"z": 2, "-z": 2, "x": 0, "-x": 0, "y": 1, "-y": 1}
    for up in CANDIDATE_UPS:
        pts = evaluation_sample(_stick(), np.random.default_rng(1), up)
        assert abs(_long_axis(pts)[up_vec[up]]) > np.cos(np.radians(11))


def test_hidden_point_removal_keeps_the_side_facing_the_viewpoint() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(2000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True)
    visible = hidden_point_removal(sphere, np.array([3.0, 0, 0]))
    assert 0.2 < visible.mean() < 0.6
    assert (sphere[visible, 0] > 0).mean() > 0.95
