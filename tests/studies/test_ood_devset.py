"""studies/ood_devset.py: the development set's generators make what they say (finite clouds of
the bench's size, perturbations of the ID shapes), and its AUROC is Mann-Whitney's."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dev():
    spec = importlib.util.spec_from_file_location("ood_devset", ROOT / "studies/ood_devset.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["ood_devset"] = module
    spec.loader.exec_module(module)
    return module


def test_every_ood_kind_is_a_finite_cloud_of_the_bench_size(dev) -> None:
    items = dev.ood_inputs(seed=3, per_kind=1)
    kinds = [k for k, _ in items]
    assert kinds[:5] == ["noise", "blob", "sphere", "plane", "clusters"]
    assert kinds[5:] == list(dev.SHAPE_KINDS)
    for kind, pts in items:
        assert pts.shape == (dev.N_RAW, 3) and np.isfinite(pts).all(), kind
        assert np.linalg.svd(pts - pts.mean(0), compute_uv=False)[1] > 1e-3, kind  # not a line


def test_perturbations_keep_the_shape_and_change_what_they_say(dev) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2048, 3))
    out = dict(dev.perturbations(pts, rng))
    assert out["resampled 700"].shape == (700, 3) and out["resampled 1400"].shape == (1400, 3)
    turned = out["yaw + tilt <= 10"]
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), np.linalg.norm(pts, axis=1))
    assert 0.55 * 2048 < len(out["density gradient"]) < 2048
    assert len(out["one side thinned"]) < 0.95 * 2048
    rot = dev.tilt_yaw(np.random.default_rng(1))
    assert np.degrees(np.arccos(np.clip(rot[1, 1], -1, 1))) <= 10.0 + 1e-9


def test_auroc_is_mann_whitney(dev) -> None:
    assert dev.auroc(np.array([0.0, 0.1]), np.array([0.5, 0.9])) == 1.0
    assert dev.auroc(np.array([0.0, 0.5]), np.array([0.5])) == 0.75
