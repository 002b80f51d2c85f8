"""The synthetic affordance benchmark: labels, regions, determinism, sampling, files."""

from __future__ import annotations

import heapq
import json

import numpy as np
import pytest

from xpoint.affordances import AFFORDANCES, CATEGORY_AFFORDANCES
from xpoint.data.synth import (
    CATEGORIES,
    PART_NAMES,
    RECIPES,
    build_mesh,
    generate_shape,
    generate_split,
    split_shape,
    write_benchmark,
)
from xpoint.data.synth import parts as P
from xpoint.data.synth.labels import cosine_ramp, propagate, surface_graph
from xpoint.errors import UsageError

PER_CATEGORY = 6
POINTS = 512


@pytest.fixture(scope="module")
def split() -> dict[str, np.ndarray]:
    """PER_CATEGORY shapes of every category (the per-block shuffle makes it exact)."""
    return generate_split(PER_CATEGORY * len(CATEGORIES), seed=0, split="train", num_points=POINTS)


def _index(name: str) -> int:
    return AFFORDANCES.index(name)


# ----------------------------------------------------------------------------- the split


def test_split_arrays_have_the_documented_shapes_and_dtypes(split):
    s = PER_CATEGORY * len(CATEGORIES)
    assert split["coords"].shape == (s, POINTS, 3) and split["coords"].dtype == np.float32
    assert split["labels"].shape == (s, POINTS, 18) and split["labels"].dtype == np.float32
    assert split["part_id"].shape == (s, POINTS) and split["part_id"].dtype == np.int64
    assert split["shape_id"][7] == "synth-train-000007"
    assert np.isfinite(split["coords"]).all()
    assert split["labels"].min() >= 0.0 and split["labels"].max() <= 1.0


def test_category_mix_is_uniform_per_block(split):
    cats, counts = np.unique(split["category"], return_counts=True)
    assert set(cats) == set(CATEGORIES)
    assert (counts == PER_CATEGORY).all()
    block = split["category"][: len(CATEGORIES)]
    assert sorted(block) == sorted(CATEGORIES)


def test_every_affordance_is_present(split):
    positive = (split["labels"] >= 0.5).any(axis=(0, 1))
    missing = [a for a, p in zip(AFFORDANCES, positive, strict=True) if not p]
    assert not missing


def test_categories_use_exactly_their_table_affordances(split):
    for cat in CATEGORIES:
        rows = split["category"] == cat
        labels = split["labels"][rows]
        used = {a for j, a in enumerate(AFFORDANCES) if labels[..., j].max() > 0}
        strong = {a for j, a in enumerate(AFFORDANCES) if labels[..., j].max() >= 0.5}
        assert used <= set(CATEGORY_AFFORDANCES[cat]), cat
        assert strong == set(CATEGORY_AFFORDANCES[cat]), cat


def test_recipes_claim_the_table_sets_and_only_their_parts():
    assert len(CATEGORIES) >= 12
    for cat in CATEGORIES:
        recipe = RECIPES[cat]
        assert set(recipe.affordances) == set(CATEGORY_AFFORDANCES[cat])
        assert PART_NAMES[cat] == recipe.part_names
        assert len(set(recipe.part_names)) == len(recipe.part_names)
        assert "Parts:" in recipe.description and "Cores:" in recipe.description


def test_part_ids_index_the_category_part_names(split):
    for i, cat in enumerate(split["category"]):
        pid = split["part_id"][i]
        assert pid.min() >= 0 and pid.max() < len(PART_NAMES[cat])


def test_shapes_are_centred_metres_with_y_up(split):
    for i, cat in enumerate(split["category"]):
        p = split["coords"][i]
        centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
        assert np.abs(centre).max() < 1e-5
        assert 0.01 < np.ptp(p, axis=0).max() < 3.0, cat
    for i in np.flatnonzero(split["category"] == "Table"):
        p, lab = split["coords"][i], split["labels"][i]
        top = lab[:, _index("support")] == 1.0
        legs = lab[:, _index("move")] == 1.0
        assert p[top, 1].mean() > p[legs, 1].mean()  # the top is above the legs


# ----------------------------------------------------------------------------- soft labels


@pytest.mark.parametrize("cat", CATEGORIES)
def test_cores_are_one_and_borders_are_soft(cat):
    shape = generate_shape(cat, 11, num_points=1024)
    assert shape.regions and set(shape.regions) == set(CATEGORY_AFFORDANCES[cat])
    soft = 0
    for name, core in shape.regions.items():
        col = shape.labels[:, _index(name)]
        assert (col[core] == 1.0).all(), name
        assert (col[~core] < 1.0).all(), name
        soft += int(((col > 0) & (col < 1)).sum())
    assert soft > 0


def test_soft_scores_fall_off_with_distance_from_the_core():
    shape = generate_shape("Mug", 3, num_points=2048)
    col = shape.labels[:, _index("grasp")]
    core = shape.regions["grasp"]
    from scipy.spatial import cKDTree

    d = cKDTree(shape.points[core]).query(shape.points)[0]
    border = (col > 0) & (col < 1)
    assert border.sum() > 10
    # geodesic >= Euclidean, and the ramp decreases: farther points never score more on average
    near, far = border & (d < np.median(d[border])), border & (d >= np.median(d[border]))
    assert col[near].mean() > col[far].mean()


def test_contain_does_not_leak_through_a_mug_wall():
    for seed in range(4):
        shape = generate_shape("Mug", seed, num_points=2048)
        body = shape.part_id == PART_NAMES["Mug"].index("body")
        axis = shape.points[body][:, [0, 2]].mean(axis=0)
        radial = shape.points[:, [0, 2]] - axis
        radial /= np.linalg.norm(radial, axis=1, keepdims=True) + 1e-12
        outward = np.einsum("ij,ij->i", radial, shape.normals[:, [0, 2]]) > 0.8
        y = shape.points[:, 1]
        mid = (y > np.quantile(y, 0.3)) & (y < np.quantile(y, 0.6))
        outside = body & outward & mid
        assert outside.sum() > 30
        assert shape.labels[outside, _index("contain")].max() == 0.0
        assert shape.labels[outside, _index("wrap_grasp")].min() == 1.0


def test_a_mugs_grasp_is_its_handle():
    handle_id = PART_NAMES["Mug"].index("handle")
    for seed in range(5):
        shape = generate_shape("Mug", seed)
        grasp = shape.labels[:, _index("grasp")]
        strong = grasp >= 0.5
        assert strong.sum() > 20
        assert (shape.part_id[grasp == 1.0] == handle_id).all()
        assert (shape.part_id[strong] == handle_id).mean() >= 0.9
        body = shape.part_id != handle_id
        axis = shape.points[body][:, [0, 2]].mean(axis=0)
        r_body = np.linalg.norm(shape.points[body][:, [0, 2]] - axis, axis=1).max()
        r_grasp = np.linalg.norm(shape.points[strong][:, [0, 2]] - axis, axis=1)
        assert np.median(r_grasp) > r_body
        assert r_grasp.min() > 0.8 * r_body  # never inside the cup


def test_knife_regions_run_handle_edge_tip_along_its_length():
    for seed in range(3):
        shape = generate_shape("Knife", seed)
        x = shape.points[:, 0]
        lab = shape.labels
        grasp, cut, stab = (lab[:, _index(a)] == 1.0 for a in ("grasp", "cut", "stab"))
        assert x[grasp].mean() < x[cut].mean() < x[stab].mean()
        # the edge is the blade's lowest part, the tip its far end
        blade = shape.part_id == PART_NAMES["Knife"].index("blade")
        assert shape.points[cut, 1].mean() < shape.points[blade, 1].mean()
        assert x[stab].min() > np.quantile(x[blade], 0.6)


def test_chair_sits_on_an_upward_face_and_moves_on_its_legs():
    for seed in range(4):
        shape = generate_shape("Chair", seed)
        sit = shape.regions["sittable"]
        assert (shape.normals[sit, 1] > 0.99).all()
        move = shape.regions["move"]
        assert shape.points[move, 1].mean() < shape.points[sit, 1].mean()


# ----------------------------------------------------------------------------- propagation


def _reference_scores(points, normals, core, width, k, min_cos, part, tag, faces, cross_min_cos):
    """Slow, obvious version of `propagate`: brute-force kNN, the edge rules, a heap Dijkstra."""
    n = len(points)
    d2 = ((points[:, None] - points[None]) ** 2).sum(-1)
    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for i in range(n):
        order = [j for j in np.argsort(d2[i], kind="stable") if j != i][:k]
        for j in order:
            cos = float(normals[i] @ normals[j])
            if part[i] == part[j]:
                ok = cos >= min_cos and (tag[i] == tag[j] or bool(set(faces[i]) & set(faces[j])))
            else:
                ok = cos >= min_cos and cos >= cross_min_cos
            if ok:
                w = max(float(np.sqrt(d2[i, j])), 1e-12)
                adj[i].append((j, w))
                adj[j].append((i, w))  # undirected
    dist = np.full(n, np.inf)
    heap = [(0.0, int(i)) for i in np.flatnonzero(core)]
    for _, i in heap:
        dist[i] = 0.0
    heapq.heapify(heap)
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        for j, w in adj[i]:
            if d + w < dist[j]:
                dist[j] = d + w
                heapq.heappush(heap, (d + w, j))
    x = np.clip(dist / width, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * x))


@pytest.mark.parametrize("with_parts", [False, True])
def test_propagate_matches_a_brute_force_reference(with_parts):
    rng = np.random.default_rng(5)
    n = 90
    pts = rng.random((n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    core = pts[:, 0] < 0.2
    if with_parts:
        part, tag = rng.integers(0, 2, n), rng.integers(0, 3, n)
        faces = rng.integers(0, 40, (n, 3))
        kw = {"part": part, "tag": tag, "face_vertices": faces, "cross_min_cos": 0.1}
    else:
        part, tag, faces = np.zeros(n), np.zeros(n), np.zeros((n, 3))
        kw = {}
    got = propagate(pts, nrm, {"grasp": core}, width=0.5, k=6, min_cos=-0.3, **kw)
    want = _reference_scores(
        pts, nrm, core, 0.5, 6, -0.3, part, tag, faces, 0.1 if with_parts else -1.0
    )
    np.testing.assert_allclose(got[:, _index("grasp")], want, atol=1e-6)
    assert got[:, [j for j in range(18) if j != _index("grasp")]].max() == 0.0
    assert 0 < ((want > 0) & (want < 1)).sum()


def test_surface_graph_cuts_edges_between_opposite_normals():
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.001, 0.0], [1.0, 0.0, 0.0]])
    nrm = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    g = surface_graph(pts, nrm, k=1).toarray()
    assert np.isinf(g[0, 1]) and np.isinf(g[1, 0])


def test_cosine_ramp_values():
    d = np.array([0.0, 0.5, 1.0, 2.0, np.inf])
    np.testing.assert_allclose(cosine_ramp(d, 1.0), [1.0, 0.5, 0.0, 0.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        cosine_ramp(d, 0.0)


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_split_and_different_seed_differs():
    a = generate_split(6, seed=3, num_points=256)
    b = generate_split(6, seed=3, num_points=256)
    c = generate_split(6, seed=4, num_points=256)
    for key in ("coords", "labels", "part_id", "shape_id", "category"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["coords"], c["coords"])
    val = generate_split(6, seed=3, split="val", num_points=256)
    assert not np.array_equal(a["coords"], val["coords"])


def test_a_shape_does_not_depend_on_how_many_are_made():
    short = generate_split(3, seed=7, num_points=200)
    long = generate_split(30, seed=7, num_points=200)
    for key in ("coords", "labels", "part_id", "category"):
        np.testing.assert_array_equal(short[key], long[key][:3])
    one = split_shape(7, "train", 27, num_points=200)
    np.testing.assert_array_equal(one.points, long["coords"][27])
    np.testing.assert_array_equal(one.labels, long["labels"][27])
    assert one.shape_id == long["shape_id"][27]


def test_generate_shape_takes_a_seed_or_a_generator():
    a = generate_shape("Bottle", 5, num_points=300)
    b = generate_shape("Bottle", np.random.default_rng(5), num_points=300)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.shape_id == "synth-Bottle" and a.part_names == PART_NAMES["Bottle"]


@pytest.mark.slow
def test_two_workers_give_the_same_split():
    one = generate_split(12, seed=2, num_points=128, workers=1)
    two = generate_split(12, seed=2, num_points=128, workers=2)
    for key in ("coords", "labels", "part_id", "shape_id", "category"):
        np.testing.assert_array_equal(one[key], two[key])


# ----------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("n", [1, 37, 2048])
def test_exact_point_counts(n):
    shape = generate_shape("Chair", 1, num_points=n)
    assert shape.points.shape == (n, 3) and shape.labels.shape == (n, 18)
    assert shape.part_id.shape == (n,) and shape.normals.shape == (n, 3)


def test_sampling_is_area_weighted_and_on_the_surface():
    small = P.box("a", (1.0, 1.0, 1.0))
    big = P.box("b", (2.0, 2.0, 2.0), center=(5.0, 0.0, 0.0))
    s = P.sample_parts([small, big], 20000, np.random.default_rng(0), density_jitter=0.0)
    frac = (s.part == 1).mean()
    assert abs(frac - 0.8) < 0.015  # areas 6 : 24
    on_small = s.points[s.part == 0]
    assert np.allclose(np.abs(on_small).max(axis=1), 0.5)
    assert s.area == pytest.approx(30.0)
    dense = P.box("a", (1.0, 1.0, 1.0), density=4.0)
    s2 = P.sample_parts([dense, big], 20000, np.random.default_rng(0), density_jitter=0.0)
    assert abs((s2.part == 0).mean() - 0.5) < 0.015


def test_density_jitter_varies_between_shapes():
    parts = [P.box("a", (1.0, 1.0, 1.0)), P.box("b", (1.0, 1.0, 1.0), center=(3.0, 0, 0))]
    fracs = [
        (P.sample_parts(parts, 4000, np.random.default_rng(i)).part == 0).mean() for i in range(6)
    ]
    assert np.ptp(fracs) > 0.05


@pytest.mark.parametrize(
    "make",
    [
        lambda: P.box("x", (1.0, 2.0, 3.0), rot=P.rotation("x", 0.4)),
        lambda: P.cylinder("x", (1.0, 0.5), 2.0),
        lambda: P.ellipsoid("x", (1.0, 2.0, 0.5)),
        lambda: P.lathe("x", np.array([[0.0, 0.0], [1.0, 0.0], [0.8, 1.0], [0.0, 1.0]]), [0, 1, 2]),
        lambda: P.lathe(
            "x", np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), [0, 1, 2], square=True
        ),
        lambda: P.sweep(
            "x", np.stack([np.linspace(0, 1, 5), np.zeros(5), np.zeros(5)], 1), 0.2, caps=True
        ),
    ],
)
def test_sampled_normals_point_out_of_convex_parts(make):
    part = make()
    s = P.sample_parts([part], 3000, np.random.default_rng(1), density_jitter=0.0)
    centre = part.vertices.mean(axis=0)
    out = np.einsum("ij,ij->i", s.points - centre, s.normals)
    assert (out > -1e-9).mean() > 0.995


def test_reflection_keeps_normals_outward():
    part = P.transform(P.box("x", (1.0, 2.0, 3.0)), np.diag([-1.0, 1.0, 1.0]))
    s = P.sample_parts([part], 2000, np.random.default_rng(2), density_jitter=0.0)
    assert (np.einsum("ij,ij->i", s.points, s.normals) > 0).all()


def test_build_mesh_is_a_trimesh_of_all_parts():
    mesh = build_mesh("Laptop", 0)
    assert len(mesh.faces) > 100 and mesh.area > 0.05
    assert mesh.vertices[:, 1].max() > 0.15  # the lid stands up


# ----------------------------------------------------------------------------- validation, files


def test_bad_arguments_are_refused():
    with pytest.raises(UsageError, match="Spaceship"):
        generate_shape("Spaceship", 0)
    with pytest.raises(UsageError):
        generate_shape("Mug", 0, num_points=0)
    with pytest.raises(UsageError, match="Lamp"):
        generate_split(2, seed=0, categories=["Mug", "Lamp"])
    sub = generate_split(4, seed=0, num_points=64, categories=["mug", "Knife"])
    assert set(sub["category"]) == {"Mug", "Knife"}


def test_write_benchmark_writes_readable_files_and_refuses_overwrite(tmp_path):
    pytest.importorskip("h5py")
    from xpoint.data.h5 import open_checked, read_provenance, read_split
    from xpoint.data.pickles import read_samples

    out = tmp_path / "synth"
    summary = write_benchmark(
        out,
        n_train=5,
        n_val=3,
        num_points=128,
        seed=9,
        pickle=True,
        categories=["Mug", "Chair", "Door"],
    )
    json.dumps(summary)
    assert summary["splits"]["train"]["shapes"] == 5
    assert sum(summary["splits"]["val"]["categories"].values()) == 3
    train = read_split(out / "train.h5")
    want = generate_split(
        5, seed=9, split="train", num_points=128, categories=["Mug", "Chair", "Door"]
    )
    np.testing.assert_array_equal(train["coords"], want["coords"])
    np.testing.assert_array_equal(train["labels"], want["labels"])
    np.testing.assert_array_equal(train["part_id"], want["part_id"])
    assert train["shape_id"] == list(want["shape_id"])
    with open_checked(out / "val.h5") as f:
        prov = read_provenance(f)
    assert prov["source"] == "synthetic" and prov["seed"] == 9 and prov["split"] == "val"
    assert prov["generator"] == "xpoint.data.synth"
    assert prov["categories"] == ["Mug", "Chair", "Door"]
    pkl = read_samples(out / "full_shape_val_data.pkl")
    val = read_split(out / "val.h5")
    np.testing.assert_array_equal(pkl["coords"], val["coords"])
    np.testing.assert_allclose(pkl["labels"], val["labels"])
    before = (out / "train.h5").stat().st_mtime_ns
    with pytest.raises(UsageError, match="train.h5"):
        write_benchmark(out, n_train=5, n_val=3, num_points=128, seed=9)
    assert (out / "train.h5").stat().st_mtime_ns == before
    write_benchmark(out, n_train=2, n_val=1, num_points=64, seed=1, overwrite=True)
    assert read_split(out / "train.h5")["coords"].shape == (2, 64, 3)


def test_an_empty_split_is_not_written(tmp_path):
    pytest.importorskip("h5py")
    summary = write_benchmark(tmp_path / "only_train", n_train=2, n_val=0, num_points=32)
    assert (tmp_path / "only_train" / "train.h5").exists()
    assert not (tmp_path / "only_train" / "val.h5").exists()
    assert list(summary["splits"]) == ["train"]
    empty = generate_split(0, seed=0, num_points=32)
    assert empty["coords"].shape == (0, 32, 3) and empty["labels"].shape == (0, 32, 18)
