"""The scan checks without open3d: RANSAC planes, DBSCAN labels and the radius search give
open3d's (and SciPy's) results, tested against them as oracles; an explanation imports no
open3d."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from xpoint.data import scans
from xpoint.data.dbscan import dbscan_labels
from xpoint.data.radius_search import nearest_other_distances, radius_pairs
from xpoint.data.ransac import plane_inliers_ransac
from xpoint.data.synth import generate_shape

o3d = pytest.importorskip("open3d")
spatial = pytest.importorskip("scipy.spatial")

ROOT = Path(__file__).resolve().parents[3]


def _cloud(points: np.ndarray):
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return cloud


def _open3d_plane(points: np.ndarray, tol: float, iterations: int, seed: int) -> np.ndarray:
    """The code before: open3d's RANSAC on one thread."""
    o3d.utility.random.seed(int(seed))
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        _, idx = _cloud(points).segment_plane(tol, 3, iterations)
    finally:
        o3d.utility.set_max_threads(before)
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(idx, dtype=np.int64)] = True
    return mask


def _old_cluster_labels(points: np.ndarray) -> np.ndarray:
    """The code before: SciPy's spacing, open3d's DBSCAN."""
    spacing = float(np.median(spatial.cKDTree(points).query(points, k=2)[0][:, 1]))
    eps = max(scans.CLUSTER_EPS * scans._diagonal(points), 3.0 * spacing)
    return np.asarray(_cloud(points).cluster_dbscan(eps, scans.CLUSTER_MIN_POINTS), dtype=np.int64)


@functools.lru_cache(maxsize=1)
def _clouds() -> list[np.ndarray]:
    """Objects, objects on a table, a three-object scene, a sparse cloud, a grid with exact
    duplicates and collinear triples, a flat scan."""
    rng = np.random.default_rng(0)
    out = []
    for i, cat in enumerate(("Mug", "Knife", "Chair", "Scissors", "Bowl", "Door")):
        pts = np.asarray(generate_shape(cat, i, num_points=2048).points, dtype=np.float64)
        out.append(pts)
        lo, hi = pts.min(0), pts.max(0)
        table = np.c_[
            rng.uniform(lo[0] - 1, hi[0] + 1, 1200),
            lo[1] + rng.normal(0, 0.003, 1200),
            rng.uniform(lo[2] - 1, hi[2] + 1, 1200),
        ]
        out.append(np.r_[pts, table])
    blobs = [rng.normal(size=(400, 3)) * 0.1 + c for c in ([0, 0, 0], [3, 0, 0], [0, 3, 0])]
    out.append(np.concatenate(blobs))
    out.append(rng.uniform(-1, 1, size=(60, 3)))  # sparse: eps from the spacing
    grid = np.stack(np.meshgrid(*[np.linspace(0, 1, 9)] * 3), -1).reshape(-1, 3)
    out.append(np.r_[grid, grid[:100]])
    out.append(np.c_[rng.uniform(size=(900, 2)), rng.normal(0, 1e-3, 900)])
    return out


@pytest.mark.parametrize("k", range(16))
def test_plane_inliers_equal_open3d(k: int) -> None:
    points = _clouds()[k]
    tol = scans.PLANE_TOLERANCE * scans._diagonal(points)
    for iterations, seed in ((1000, 0), (1000, k + 7), (3, k)):
        new = plane_inliers_ransac(points, tol, iterations, seed)
        np.testing.assert_array_equal(new, _open3d_plane(points, tol, iterations, seed))
    assert np.array_equal(scans.plane_inliers(points, seed=k), _open3d_plane(points, tol, 1000, k))


def test_ransac_samples_as_open3d() -> None:
    """A tolerance below every distance but the sample's own: the inliers are open3d's sample
    (its generator, the libstdc++ index draw, repeats drawn again)."""
    points = np.random.default_rng(1).normal(size=(7, 3))  # 7 points: repeats are common
    for seed in range(40):
        np.testing.assert_array_equal(
            plane_inliers_ransac(points, 1e-12, 1, seed), _open3d_plane(points, 1e-12, 1, seed)
        )


@pytest.mark.parametrize("k", range(16))
def test_cluster_labels_equal_open3d(k: int) -> None:
    points = _clouds()[k]
    np.testing.assert_array_equal(scans.cluster_labels(points), _old_cluster_labels(points))
    for share in (0.01, 0.02):
        eps = share * scans._diagonal(points)
        for min_points in (1, 4):
            expected = np.asarray(_cloud(points).cluster_dbscan(eps, min_points), dtype=np.int64)
            np.testing.assert_array_equal(dbscan_labels(points, eps, min_points), expected)


def test_radius_pairs_and_nearest_equal_scipy() -> None:
    rng = np.random.default_rng(2)
    points = np.r_[rng.normal(size=(500, 3)), rng.uniform(-30, 30, size=(20, 3))]
    points = np.r_[points, points[:5]]  # duplicates: distance 0
    i, j, d2 = radius_pairs(points, 0.4)
    tree = spatial.cKDTree(points)
    expected = sorted((a, b) for a, nb in enumerate(tree.query_ball_point(points, 0.4)) for b in nb)
    assert list(zip(i.tolist(), j.tolist())) == expected
    np.testing.assert_array_equal(d2, ((points[i] - points[j]) ** 2).sum(axis=1))
    near = nearest_other_distances(points, (i, j, d2))  # the far points by brute force
    np.testing.assert_array_equal(near, tree.query(points, k=2)[0][:, 1])


def test_scene_warnings_and_clean_scan_equal_the_open3d_code(monkeypatch) -> None:
    clouds = _clouds()
    new = [scans.scene_warnings(p, seed=3) for p in clouds]
    cleaned = [
        scans.clean_scan(p, remove_plane=True, largest_cluster=True).keep for p in clouds[:4]
    ]
    monkeypatch.setattr(scans, "cluster_labels", _old_cluster_labels)
    monkeypatch.setattr(
        scans,
        "plane_inliers",
        lambda p, seed=0: _open3d_plane(p, scans.PLANE_TOLERANCE * scans._diagonal(p), 1000, seed),
    )
    assert new == [scans.scene_warnings(p, seed=3) for p in clouds]
    assert any(new)  # the table, the scene and the flat scan warn
    for keep, p in zip(cleaned, clouds[:4]):
        np.testing.assert_array_equal(
            keep, scans.clean_scan(p, remove_plane=True, largest_cluster=True).keep
        )


def test_explaining_an_npy_shape_imports_no_open3d_or_scipy_spatial(tmp_path: Path) -> None:
    from xpoint.testing import make_tiny_checkpoint

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    shape = tmp_path / "mug.npy"
    np.save(shape, np.asarray(generate_shape("Mug", 0, num_points=600).points))
    code = (
        "import sys; from xpoint.cli import main; "
        f"rc = main(['explain', {str(ckpt)!r}, {str(shape)!r}, '--json', '-q']); "
        "print('MODULES', 'open3d' in sys.modules, 'scipy.spatial' in sys.modules); "
        "sys.exit(rc)"
    )
    env = {"PYTHONPATH": str(ROOT), "XPOINT_CACHE": str(tmp_path / "cache"), "PATH": "/usr/bin"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "MODULES False False" in proc.stdout


def test_dense_clouds_cluster_in_open3d_with_the_same_labels(monkeypatch) -> None:
    points = _clouds()[1]  # a mug on a table
    numpy_labels = scans.cluster_labels(points)
    monkeypatch.setattr(scans, "MAX_CANDIDATE_PAIRS", 1000)
    np.testing.assert_array_equal(scans.cluster_labels(points), numpy_labels)


def test_radius_pairs_by_table_and_by_search_are_the_same(monkeypatch) -> None:
    from xpoint.data import radius_search

    points = _clouds()[1]
    by_table = radius_pairs(points, 0.05)
    monkeypatch.setattr(radius_search, "_TABLE_CELLS", 0)
    by_search = radius_pairs(points, 0.05)
    assert all(np.array_equal(a, b) for a, b in zip(by_table, by_search))
