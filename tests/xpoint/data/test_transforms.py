"""Augmentation invariants, unit-sphere normalisation and the No Label rule."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

from xpoint.affordances import NO_LABEL_INDEX
from xpoint.config import AugmentConfig
from xpoint.data.transforms import (
    Augmentation,
    multiclass_targets,
    normalize_unit_sphere,
    quaternion_to_matrix,
    random_jitter,
    random_rotation,
    random_shuffle,
    rotate,
    rotation_about_up,
)


def _cloud(seed: int = 0, n: int = 200) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)) * [1.0, 2.0, 0.5] + [3, -1, 2]


def _sample(seed: int = 0, n: int = 200) -> dict:
    rng = np.random.default_rng(seed + 100)
    return {
        "points": _cloud(seed, n),
        "labels": rng.uniform(size=(n, 18)),
        "part_id": rng.integers(0, 5, size=n),
        "index": 7,
        "shape_id": "s",
        "category": "Mug",
    }


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_normalize_unit_sphere(kind: str) -> None:
    x = _cloud()
    inp = torch.as_tensor(x) if kind == "torch" else x
    out, centroid, scale = normalize_unit_sphere(inp)
    out, centroid, scale = (np.asarray(v) for v in (out, centroid, scale))
    np.testing.assert_allclose(centroid, x.mean(0))
    norms = np.linalg.norm(x - x.mean(0), axis=1)
    assert float(scale) == pytest.approx(norms.max())
    np.testing.assert_allclose(np.linalg.norm(out, axis=1).max(), 1.0)
    np.testing.assert_allclose(out.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(out * scale + centroid, x)


def test_normalize_batched_and_degenerate() -> None:
    x = np.stack([_cloud(0), _cloud(1)])
    out, centroid, scale = normalize_unit_sphere(x)
    assert out.shape == x.shape and centroid.shape == (2, 3) and scale.shape == (2,)
    np.testing.assert_allclose(out[1], normalize_unit_sphere(x[1])[0])
    same = np.ones((5, 3))
    out, _, scale = normalize_unit_sphere(same)
    assert float(scale) == 1.0 and np.all(out == 0)


@pytest.mark.parametrize("mode", ["up", "so3"])
def test_random_rotations_are_proper_and_preserve_norms(mode: str) -> None:
    rng = np.random.default_rng(0)
    x = _cloud()
    for _ in range(20):
        r = random_rotation(rng, mode)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        y = rotate(x, r)
        np.testing.assert_allclose(y, (r @ x.T).T)
        np.testing.assert_allclose(np.linalg.norm(y, axis=1), np.linalg.norm(x, axis=1))
        if mode == "up":
            np.testing.assert_allclose(y[:, 1], x[:, 1])  # up axis (y) is unchanged
    with pytest.raises(ValueError):
        random_rotation(rng, "z")  # type: ignore[arg-type]


def test_rotation_about_up_matches_euler_y() -> None:
    theta = 0.7
    c, s = np.cos(theta), np.sin(theta)
    np.testing.assert_allclose(rotation_about_up(theta), [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    # a quarter turn takes +z to +x, as euler2mat(0, pi/2, 0) does
    np.testing.assert_allclose(rotation_about_up(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_so3_rotations_look_uniform() -> None:
    """Uniform SO(3): the rotated +z axis is uniform on the sphere (mean 0, E[z^2] = 1/3)."""
    rng = np.random.default_rng(1)
    axes = np.stack([random_rotation(rng, "so3")[:, 2] for _ in range(4000)])
    assert np.abs(axes.mean(0)).max() < 0.05
    np.testing.assert_allclose((axes**2).mean(0), 1 / 3, atol=0.03)


def test_quaternion_identity_and_half_turn() -> None:
    np.testing.assert_allclose(quaternion_to_matrix(np.array([2.0, 0, 0, 0])), np.eye(3))
    np.testing.assert_allclose(
        quaternion_to_matrix(np.array([0, 0, 1.0, 0])), np.diag([-1.0, 1, -1]), atol=1e-12
    )


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_jitter_is_bounded_and_seeded(kind: str) -> None:
    x = _cloud().astype(np.float32)
    inp = torch.as_tensor(x) if kind == "torch" else x
    y = random_jitter(inp, np.random.default_rng(3), amount=0.05)
    assert type(y) is type(inp) and y.dtype == inp.dtype
    d = np.asarray(y) - x
    assert np.abs(d).max() <= 0.05 + 1e-6 and np.abs(d).max() > 0.04
    assert abs(float(d.mean())) < 0.01
    y2 = random_jitter(inp, np.random.default_rng(3), amount=0.05)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(y2))


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_shuffle_moves_labels_with_points(kind: str) -> None:
    sample = _sample()
    if kind == "torch":
        sample = {
            k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in sample.items()
        }
    out = random_shuffle(sample, np.random.default_rng(0))

    def rows(s: dict) -> Counter:
        return Counter(
            tuple(
                np.asarray(s["points"][i]).tolist()
                + np.asarray(s["labels"][i]).tolist()
                + [int(s["part_id"][i])]
            )
            for i in range(len(s["points"]))
        )

    assert rows(out) == rows(sample)
    assert not np.array_equal(np.asarray(out["points"]), np.asarray(sample["points"]))
    assert out["shape_id"] == "s" and out["index"] == 7


def test_augmentation_order_and_determinism() -> None:
    sample = _sample()
    aug = Augmentation(AugmentConfig(jitter=0.05, shuffle=True, rotation="so3"))
    a = aug(sample, np.random.default_rng([1, 2, 3]))
    b = aug(sample, np.random.default_rng([1, 2, 3]))
    c = aug(sample, np.random.default_rng([1, 2, 4]))
    for key in ("points", "labels", "part_id"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["points"], c["points"])
    assert np.linalg.norm(a["points"], axis=1).max() == pytest.approx(1.0)
    np.testing.assert_array_equal(sample["points"], _sample()["points"])  # input untouched
    # the same steps by hand, in the documented order
    rng = np.random.default_rng([1, 2, 3])
    x = rotate(sample["points"], random_rotation(rng, "so3"))
    x = random_jitter(x, rng, 0.05)
    shuffled = random_shuffle({**sample, "points": x}, rng)
    np.testing.assert_allclose(a["points"], normalize_unit_sphere(shuffled["points"])[0])
    np.testing.assert_array_equal(a["labels"], shuffled["labels"])


def test_augmentation_none_only_normalises_and_works_on_torch() -> None:
    sample = _sample()
    aug = Augmentation(AugmentConfig(jitter=0.0, shuffle=False, rotation="none"))
    out = aug(sample, np.random.default_rng(0))
    np.testing.assert_allclose(out["points"], normalize_unit_sphere(sample["points"])[0])
    t = {k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in sample.items()}
    out_t = Augmentation()(t, np.random.default_rng(0))
    out_n = Augmentation()(sample, np.random.default_rng(0))
    assert isinstance(out_t["points"], torch.Tensor)
    np.testing.assert_allclose(out_t["points"].numpy(), out_n["points"], atol=1e-12)
    np.testing.assert_array_equal(out_t["labels"].numpy(), out_n["labels"])
    with pytest.raises(ValueError):
        Augmentation(AugmentConfig(rotation="x"))  # type: ignore[arg-type]


def test_no_label_rule() -> None:
    labels = np.zeros((6, 18))
    labels[0, 3] = 0.9  # clear winner
    labels[1, [2, 7]] = 0.8  # tie -> lowest index
    labels[2, 5] = 0.5  # exactly 0.5 reaches the threshold
    labels[3, :] = 0.49  # all below -> No Label
    labels[4, [1, 9]] = [0.6, 0.95]  # highest, not first above 0.5
    labels[5, 17] = np.nextafter(0.5, 0)  # just below -> No Label
    expected = np.array([3, 2, 5, NO_LABEL_INDEX, 9, NO_LABEL_INDEX])
    got = multiclass_targets(labels)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, expected)
    got_t = multiclass_targets(torch.as_tensor(labels, dtype=torch.float64))
    assert got_t.dtype == torch.int64
    np.testing.assert_array_equal(got_t.numpy(), expected)
    batched = multiclass_targets(np.stack([labels, labels[::-1]]))
    np.testing.assert_array_equal(batched, np.stack([expected, expected[::-1]]))
    with pytest.raises(ValueError):
        multiclass_targets(np.zeros((3, 19)))


def test_no_label_rule_against_a_loop() -> None:
    rng = np.random.default_rng(0)
    labels = np.round(rng.uniform(size=(500, 18)) * 4) / 6  # many ties, values up to 0.67
    expected = []
    for row in labels:
        best = max(range(18), key=lambda j: (row[j], -j))
        expected.append(best if row[best] >= 0.5 else NO_LABEL_INDEX)
    np.testing.assert_array_equal(multiclass_targets(labels), expected)
    np.testing.assert_array_equal(multiclass_targets(torch.as_tensor(labels)).numpy(), expected)
