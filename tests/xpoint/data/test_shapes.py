"""`load_shape` on every supported format, made in tmp_path, and every refusal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from xpoint.data.h5 import write_dataset
from xpoint.data.shapes import SUPPORTED_EXTENSIONS, OpenSplits, load_shape, split_h5_index
from xpoint.errors import DataError


@pytest.fixture
def cloud() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(300, 3))


# --- NumPy ---------------------------------------------------------------------------------------


def test_npy_xyz_and_wider(tmp_path: Path, cloud: np.ndarray) -> None:
    np.save(tmp_path / "a.npy", cloud)
    shape = load_shape(tmp_path / "a.npy")
    np.testing.assert_array_equal(shape.points, cloud)
    assert shape.format == "npy" and not shape.is_mesh and shape.labels is None
    wide = np.concatenate([cloud, np.ones((300, 4))], axis=1).astype(np.float32)
    np.save(tmp_path / "b.npy", wide)
    got = load_shape(tmp_path / "b.npy").points
    assert got.dtype == np.float32 and got.shape == (300, 3)
    np.testing.assert_array_equal(got, wide[:, :3])


@pytest.mark.parametrize("key", ["points", "coords", "xyz", "anything"])
def test_npz_keys(tmp_path: Path, cloud: np.ndarray, key: str) -> None:
    np.savez(tmp_path / "a.npz", **{key: cloud})
    np.testing.assert_array_equal(load_shape(tmp_path / "a.npz").points, cloud)


def test_npz_with_labels_and_parts(tmp_path: Path, cloud: np.ndarray) -> None:
    labels = np.random.default_rng(1).uniform(size=(300, 18)).astype(np.float32)
    np.savez_compressed(
        tmp_path / "a.npz", xyz=cloud, labels=labels, part_id=np.arange(300) % 4, extra=np.zeros(2)
    )
    shape = load_shape(tmp_path / "a.npz")
    np.testing.assert_array_equal(shape.labels, labels)
    assert shape.part_id is not None and shape.part_id.dtype == np.int64
    np.savez(tmp_path / "b.npz", xyz=cloud, labels=labels[:, :5])
    with pytest.raises(DataError, match="'labels' has shape"):
        load_shape(tmp_path / "b.npz")


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: np.save(p, np.zeros((10, 2))), r"shape \(10, 2\)"),
        (lambda p: np.save(p, np.zeros(30)), r"shape \(30,\)"),
        (lambda p: np.save(p, np.zeros((0, 3))), "holds no points"),
        (lambda p: np.save(p, np.array([[1j, 2, 3]])), "dtype complex"),
        (lambda p: np.save(p, np.array([["a", "b", "c"]])), "dtype <U1"),
        (
            lambda p: np.save(p, np.array([{"x": 1}], dtype=object), allow_pickle=True),
            "pickled .*never loaded",
        ),
        (lambda p: p.write_text("1 2 3\n4 5 6\n"), "not a valid .npy file"),
        (lambda p: p.write_bytes(__import__("pickle").dumps([1, 2])), "holds a Python pickle"),
        (lambda p: p.write_bytes(b"\x93NUMPY\x01\x00garbage"), "not a valid .npy array"),
        (
            lambda p: (
                np.savez(p.with_suffix(".tmp.npz"), a=np.zeros((3, 3)))
                or p.with_suffix(".tmp.npz").rename(p)
            ),
            "is a .npz archive",
        ),
    ],
)
def test_npy_refusals(tmp_path: Path, make, message: str) -> None:
    path = tmp_path / "bad.npy"
    make(path)
    with pytest.raises(DataError, match=message) as err:
        load_shape(path)
    assert str(path) in str(err.value)


def test_npz_refusals(tmp_path: Path, cloud: np.ndarray) -> None:
    np.savez(tmp_path / "two.npz", a=cloud, b=cloud)
    with pytest.raises(DataError, match="no array named points, coords, xyz"):
        load_shape(tmp_path / "two.npz")
    np.savez(tmp_path / "obj.npz", points=np.array([None, 1], dtype=object))
    with pytest.raises(DataError, match="pickled"):
        load_shape(tmp_path / "obj.npz")
    np.save(tmp_path / "arr.npy", cloud)
    (tmp_path / "arr.npy").rename(tmp_path / "arr.npz")
    with pytest.raises(DataError, match="is a .npy array"):
        load_shape(tmp_path / "arr.npz")


# --- text ----------------------------------------------------------------------------------------


def test_text_formats(tmp_path: Path, cloud: np.ndarray) -> None:
    rows = "\n".join(" ".join(f"{v:.17g}" for v in r) for r in cloud)
    (tmp_path / "a.xyz").write_text(rows + "\n")
    np.testing.assert_array_equal(load_shape(tmp_path / "a.xyz").points, cloud)
    csv = "x,y,z,r\n" + "\n".join(",".join(f"{v:.17g}" for v in r) + ",255" for r in cloud)
    (tmp_path / "a.txt").write_text(csv)
    np.testing.assert_array_equal(load_shape(tmp_path / "a.txt").points, cloud)
    pts = "# scanner v2\nPOINTS 300\n\n" + rows.replace("\n", "  # c\n", 3) + "\n\n"
    (tmp_path / "a.pts").write_text(pts)
    shape = load_shape(tmp_path / "a.pts")
    assert shape.format == "pts"
    np.testing.assert_array_equal(shape.points, cloud)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 2 3\n4 5 six\n", "line 2: not numeric"),
        ("1 2\n3 4\n", "line 1: 2 columns; need at least 3"),
        ("1 2 3\n4 5 6 7\n", "line 2: 4 columns, earlier rows 3"),
        ("header only\n", "no numeric rows"),
        ("", "no numeric rows"),
    ],
)
def test_text_refusals(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "bad.txt").write_text(text)
    with pytest.raises(DataError, match=message):
        load_shape(tmp_path / "bad.txt")


def test_binary_in_a_text_extension(tmp_path: Path) -> None:
    (tmp_path / "bin.xyz").write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(DataError, match="not a text file"):
        load_shape(tmp_path / "bin.xyz")


# --- open3d clouds -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("ext", "ascii"), [(".ply", True), (".ply", False), (".pcd", True), (".pcd", False)]
)
def test_open3d_point_clouds(tmp_path: Path, cloud: np.ndarray, ext: str, ascii: bool) -> None:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    path = tmp_path / f"scan{ext}"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii)
    shape = load_shape(path)
    assert shape.format == ext[1:] and not shape.is_mesh
    np.testing.assert_allclose(shape.points, cloud, atol=1e-5 if ascii else 0)


def test_bad_ply_and_pcd(tmp_path: Path) -> None:
    (tmp_path / "a.ply").write_text("hello\n")
    with pytest.raises(DataError, match="not a PLY file"):
        load_shape(tmp_path / "a.ply")
    (tmp_path / "b.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    with pytest.raises(DataError, match="no end_header"):
        load_shape(tmp_path / "b.ply")
    (tmp_path / "c.pcd").write_text("garbage\n")
    with pytest.raises(DataError, match="open3d read no points"):
        load_shape(tmp_path / "c.pcd")


# --- trimesh meshes ------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl", ".glb", ".ply"])
def test_meshes_are_sampled_on_the_surface(tmp_path: Path, ext: str) -> None:
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 4.0, 6.0))
    path = tmp_path / f"box{ext}"
    box.export(path)
    shape = load_shape(path, mesh_samples=3000, seed=1)
    assert shape.is_mesh and shape.points.shape == (3000, 3) and shape.format == ext[1:]
    assert shape.faces is not None and shape.face_index is not None
    half = np.array([1.0, 2.0, 3.0])
    ratio = np.abs(shape.points) / half
    assert ratio.max() <= 1 + 1e-6
    np.testing.assert_allclose(ratio.max(axis=1), 1.0, atol=1e-5)  # every point on a face
    # area weighting: the faces normal to x (area 4*6 each) get 24/88 of the points
    on_x = np.isclose(np.abs(shape.points[:, 0]), 1.0, atol=1e-5).mean()
    assert on_x == pytest.approx(2 * 24 / 88, abs=0.04)
    again = load_shape(path, mesh_samples=3000, seed=1)
    np.testing.assert_array_equal(again.points, shape.points)
    other = load_shape(path, mesh_samples=3000, seed=2)
    assert not np.array_equal(other.points, shape.points)


def test_area_weighting_between_two_triangles(tmp_path: Path) -> None:
    import trimesh

    vertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 2, 0]]
    mesh = trimesh.Trimesh(vertices, [[0, 1, 2], [3, 4, 5]], process=False)  # areas 0.5 and 3
    mesh.export(tmp_path / "two.obj")
    shape = load_shape(tmp_path / "two.obj", mesh_samples=7000, seed=0)
    share = float((shape.face_index == 1).mean())
    assert share == pytest.approx(3 / 3.5, abs=0.02)


def test_vertex_only_obj_is_a_cloud_and_faceless_mesh_refused(
    tmp_path: Path, cloud: np.ndarray
) -> None:
    (tmp_path / "v.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in cloud))
    shape = load_shape(tmp_path / "v.obj")
    assert not shape.is_mesh
    np.testing.assert_allclose(shape.points, cloud, atol=1e-6)
    (tmp_path / "e.off").write_text("OFF\n0 0 0\n")
    with pytest.raises(DataError, match="e.off"):
        load_shape(tmp_path / "e.off")
    (tmp_path / "junk.glb").write_bytes(b"\x00\x01junk" * 10)
    with pytest.raises(DataError, match="junk.glb"):
        load_shape(tmp_path / "junk.glb")


# --- h5 ------------------------------------------------------------------------------------------


def test_h5_by_index_and_hash_syntax(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    coords = rng.normal(size=(4, 64, 3))
    labels = rng.uniform(size=(4, 64, 18))
    path = write_dataset(
        tmp_path / "val.h5",
        coords,
        labels,
        list("abcd"),
        ["Mug", "Bag", "Hat", "Bed"],
        part_id=np.ones((4, 64), dtype=int),
    )
    first = load_shape(path)
    assert first.shape_id == "a" and first.category == "Mug"
    np.testing.assert_allclose(first.points, coords[0], rtol=1e-6)
    third = load_shape(f"{path}#2")
    assert (third.shape_id, third.category) == ("c", "Hat")
    np.testing.assert_allclose(third.labels, labels[2], rtol=1e-6)
    assert third.part_id is not None and (third.part_id == 1).all()
    assert load_shape(path, index=-1).shape_id == "d"
    assert split_h5_index(f"{path}#12") == (path, 12)
    assert split_h5_index("x.npy#3") == (Path("x.npy#3"), None)
    with pytest.raises(DataError, match="index 4 out of range"):
        load_shape(path, index=4)
    with pytest.raises(DataError, match="selects #2"):
        load_shape(f"{path}#2", index=1)


def test_open_splits_check_each_file_once_and_read_the_same(tmp_path: Path, monkeypatch) -> None:
    import xpoint.data.h5 as h5

    rng = np.random.default_rng(1)
    paths = [
        write_dataset(tmp_path / f"{name}.h5", rng.normal(size=(3, 32, 3)),
                      rng.uniform(size=(3, 32, 18)), list("abc"), ["Mug", "Bag", "Hat"])
        for name in ("val", "test")
    ]  # fmt: skip
    opened: list[Path] = []
    real = h5.open_checked
    monkeypatch.setattr(h5, "open_checked", lambda p: opened.append(Path(p)) or real(p))
    with OpenSplits() as splits:
        for path in paths * 2:
            for i in (0, 2, -1):
                kept = load_shape(path, index=i, splits=splits, up="z")
                alone = load_shape(path, index=i, up="z")
                assert (kept.shape_id, kept.category) == (alone.shape_id, alone.category)
                np.testing.assert_array_equal(kept.points, alone.points)
                np.testing.assert_array_equal(kept.labels, alone.labels)
        with pytest.raises(DataError, match="index 3 out of range"):
            load_shape(paths[0], index=3, splits=splits)
        files = list(splits._files.values())
    assert opened.count(paths[0]) == opened.count(paths[1]) == 1 + 6  # once kept, 6 alone
    assert len(files) == 2 and not any(f.id.valid for f in files)  # closed by the block


# --- general refusals ----------------------------------------------------------------------------


def test_general_refusals(tmp_path: Path, cloud: np.ndarray) -> None:
    with pytest.raises(DataError, match="no such file"):
        load_shape(tmp_path / "none.npy")
    (tmp_path / "a.vtk").write_text("x")
    with pytest.raises(DataError, match="unsupported extension '.vtk'; supported: .npy") as err:
        load_shape(tmp_path / "a.vtk")
    assert all(ext in str(err.value) for ext in SUPPORTED_EXTENSIONS)
    with pytest.raises(DataError, match="is a folder"):
        load_shape(tmp_path)
    np.save(tmp_path / "a.npy", cloud)
    with pytest.raises(DataError, match="only selects a shape of an .h5"):
        load_shape(tmp_path / "a.npy", index=1)
    (tmp_path / "x.h5").write_text("no")
    with pytest.raises(DataError, match="not an HDF5 file"):
        load_shape(tmp_path / "x.h5")
