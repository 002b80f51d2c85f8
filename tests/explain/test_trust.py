"""Explanations a person can trust: orientation, calibrated familiarity (flat prototypes do not
count), evidence against, "looks most like", batching, typed records, per-point files, scans,
many shapes per process, help texts. Fast: the tiny untrained checkpoint, small clouds."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.checkpoint import load_model
from xpoint.cli import main
from xpoint.data.orient import CANDIDATE_UPS, check_up, choose_up, orient_points, rotation_to_y_up
from xpoint.data.scans import clean_scan, scene_warnings
from xpoint.explain import familiarity as fam
from xpoint.explain.explanation import explain_shape, explain_shapes, summary_text
from xpoint.explain.types import SCHEMA_VERSION, Explanation
from xpoint.testing import make_tiny_checkpoint


@pytest.fixture(autouse=True)
def _cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XPOINT_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def ckpt_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("trust") / "tiny.pt")


@pytest.fixture(scope="module")
def loaded(ckpt_path: Path):
    return load_model(ckpt_path, "cpu")


def _mug(m: int = 300, seed: int = 0) -> np.ndarray:
    """A y-up cylinder wall with a bottom disc (a cup), surface points."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 2 * np.pi, m)
    h = rng.uniform(0, 1.2, m)
    wall = np.c_[np.cos(t), h, np.sin(t)]
    r = np.sqrt(rng.uniform(0, 1, m // 3))
    s = rng.uniform(0, 2 * np.pi, m // 3)
    return np.r_[wall, np.c_[r * np.cos(s), np.zeros_like(r), r * np.sin(s)]]


# ---------------------------------------------------------------------------- orientation


@pytest.mark.parametrize("up", CANDIDATE_UPS)
def test_every_up_maps_to_plus_y_by_a_proper_rotation(up: str) -> None:
    from xpoint.data.orient import up_vector

    rot = rotation_to_y_up(up)
    assert np.allclose(rot @ up_vector(up), [0, 1, 0])
    assert np.isclose(np.linalg.det(rot), 1.0) and np.allclose(rot @ rot.T, np.eye(3))


def test_z_up_matches_the_realworld_manifest_convention() -> None:
    assert np.allclose(rotation_to_y_up("z"), [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert np.allclose(orient_points(np.array([[0.0, 0.0, 2.0]]), "z"), [[0, 2, 0]])


def test_choose_up_margin_ties_and_bad_values() -> None:
    assert choose_up({"z": 0.5, "y": 0.5, "x": 0.1}) == ("y", 0.0, True)
    best, margin, uncertain = choose_up({"z": 0.9, "y": 0.5})
    assert best == "z" and margin == pytest.approx(0.4) and not uncertain
    with pytest.raises(ValueError, match="up must be one of"):
        check_up("up")


def test_up_rotates_before_the_model(loaded) -> None:
    model, ckpt = loaded
    pts = _mug()
    z_up = pts @ rotation_to_y_up("z")  # the same cup stored z-up
    a = explain_shape(model, ckpt, pts, up="y")
    b = explain_shape(model, ckpt, z_up, up="z")
    np.testing.assert_array_equal(a.predicted, b.predicted)
    assert b.data["input"]["up"] == "z" and b.data["orientation"]["requested"] == "z"
    assert "z axis is up" in b.summary


def test_auto_scores_six_candidates_and_says_how_sure(loaded) -> None:
    model, ckpt = loaded
    e = explain_shape(model, ckpt, _mug(), up="auto")
    o = e.data["orientation"]
    assert set(o["scores"]) == set(CANDIDATE_UPS) and o["up"] in CANDIDATE_UPS
    assert o["margin"] >= 0 and isinstance(o["uncertain"], bool)
    assert "--up auto" in e.summary
    if o["uncertain"]:
        assert "uncertain" in e.summary


# ---------------------------------------------------------------------------- familiarity


def test_surface_statistic_separates_noise_from_a_surface() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(1, 256, 3))
    sphere = torch.as_tensor(v / np.linalg.norm(v, axis=-1, keepdims=True))
    noise = torch.as_tensor(rng.uniform(-1, 1, (1, 256, 3)))
    assert fam.surface_statistic(sphere).median() < 0.5 * fam.surface_statistic(noise).median()


def test_flat_prototypes_are_no_evidence_of_familiarity(loaded) -> None:
    model, _ = loaded
    protos = model.prototypes
    log_density = torch.zeros(1, 4, protos.num_prototypes, dtype=torch.float64)
    flat = np.zeros(protos.num_prototypes, dtype=bool)
    flat[0] = True
    with torch.no_grad():
        peak = protos.log_density(protos.mu.clamp(-1, 1)).double()
    log_density[..., 0] = peak[0]  # prototype 0 at its peak everywhere, the others far below
    log_density[..., 1:] = peak[1:] - 50.0
    best = fam.best_log_similarity(protos, log_density, flat)
    assert torch.all(best <= -49.0)  # the flat prototype did not make the points familiar
    assert torch.all(fam.best_log_similarity(protos, log_density, ~flat) == 0.0)


def test_calibrate_sets_thresholds_from_held_out_training_shapes(loaded) -> None:
    model, ckpt = loaded
    from xpoint.data.preprocess import preprocess

    shapes = np.stack([preprocess(_mug(seed=s), num_points=128).points for s in range(6)])
    cal = fam.calibrate(model, shapes, "test shapes")
    assert cal.shapes == 3 and cal.points == 3 * 128 and cal.bank.shape[1] == model.feature_dim
    assert np.isfinite(cal.surface_threshold) and np.isfinite(cal.feature_threshold)
    again = fam.FamiliarityCalibration.from_record(cal.to_record())
    assert again.surface_threshold == cal.surface_threshold
    x = torch.as_tensor(shapes[:2])
    with torch.inference_mode():
        out = model(x)
    scores = fam.compute_scores(model, x, out, cal)
    familiar, fails, record = fam.familiar_points(scores, cal, ckpt)
    assert familiar.shape == (2, 128) and set(fails) == {"surface", "feature", "prototype"}
    assert record["calibration"]["source"] == "test shapes"
    noise = torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, (1, 128, 3)), dtype=x.dtype)
    with torch.inference_mode():
        out_n = model(noise)
    f_noise, _, _ = fam.familiar_points(fam.compute_scores(model, noise, out_n, cal), cal, ckpt)
    assert f_noise.mean() < familiar.mean()


def test_calibrate_on_dataset_spreads_over_the_set_and_is_what_a_projection_stores(
    loaded,
) -> None:
    from xpoint.data.preprocess import preprocess
    from xpoint.explain.projection import project_prototypes

    model, ckpt = loaded
    model = copy.deepcopy(model)  # projected below: the fixture's model is shared
    rng = np.random.default_rng(0)
    data = [
        {
            "points": torch.as_tensor(preprocess(_mug(seed=s), num_points=128).points),
            "labels": torch.as_tensor((rng.random((128, 18)) > 0.9).astype(np.float32)),
            "shape_id": f"s{s}",
            "category": "Mug",
        }
        for s in range(10)
    ]
    cal = fam.calibrate_on_dataset(model, data, shapes=6)
    assert cal is not None and cal.shapes == 3 and cal.source.startswith("6 shapes spread")
    # the same shapes (evenly spread: 0, 2, 4, 5, 7, 9; alternately bank and held out)
    picked = [0, 4, 7, 2, 5, 9]
    same = fam.calibrate(model, np.stack([data[i]["points"].numpy() for i in picked]), "x")
    assert same.feature_threshold == cal.feature_threshold
    assert fam.calibrate_on_dataset(model, data[:1]) is None
    result = project_prototypes(model, data, batch_size=4, progress=False, refit="keep")
    stored = result.record["familiarity_calibration"]
    ckpt2 = {**ckpt, "projection": result.record}
    got = fam.calibration_for(model, ckpt2)
    assert got is not None and got.feature_threshold == stored["feature_threshold"]


def test_hedged_sentences_and_banner_when_mostly_unfamiliar(loaded, tmp_path: Path) -> None:
    from xpoint.reports.explanation_page import render_explanation_html

    model, ckpt = loaded
    e = explain_shape(model, ckpt, _mug(), familiarity=1.0, min_fraction=0.0)
    assert e.familiarity.mostly_unfamiliar and e.data["familiarity"]["unfamiliar_fraction"] > 0.5
    assert all(a.sentence.startswith("xpoint has no training case") for a in e.affordances)
    assert "treat the predictions as guesses" in e.summary
    html = render_explanation_html(e)
    assert 'id="unfamiliar-warning"' in html and "no training case for most" in html


# ---------------------------------------------------------------------------- evidence


def test_logit_is_bias_plus_evidence_for_and_against(loaded) -> None:
    model, ckpt = loaded
    e = explain_shape(model, ckpt, _mug(), min_fraction=0.0, top_k=2)
    assert e.affordances
    for a in e.affordances:
        assert a.logit == pytest.approx(a.bias + a.evidence_for + a.evidence_against, abs=1e-4)
        assert a.logit == pytest.approx(
            a.bias + sum(p.contribution for p in a.prototypes) + a.other_contribution, abs=1e-4
        )
        assert all(p.contribution < 0 for p in a.against)
        contribs = [p.contribution for p in a.against]
        assert contribs == sorted(contribs)
    assert "against" in e.summary and "= bias" in e.summary
    doc = e.data["affordances"][0]
    assert {"against", "evidence_for", "evidence_against", "looks_like"} <= set(doc)


def test_looks_like_spreads_positive_evidence_over_training_categories() -> None:
    from xpoint.explain.explanation import _looks_like
    from xpoint.explain.types import PrototypeEvidence, TrainingCase

    def proto(*cats: str) -> PrototypeEvidence:
        cases = [TrainingCase(f"s{i}", c, 1.0, 0, 1) for i, c in enumerate(cats)]
        return PrototypeEvidence(0, "grasp", 1, 1, 1, 0, 1, 1, 1, 1, 1, True, None, cases)

    guesses = _looks_like(
        [(3.0, proto("Mug", "Mug", "Bottle")), (1.0, proto("Bottle")), (-5.0, proto("Bed"))]
    )
    assert [(g.category, round(g.share, 3)) for g in guesses] == [("Bottle", 0.5), ("Mug", 0.5)]


# ---------------------------------------------------------------------------- batching, records


def test_batched_explanations_equal_one_at_a_time(loaded) -> None:
    model, ckpt = loaded
    shapes = [_mug(seed=s) for s in range(3)]
    batched = explain_shapes(model, ckpt, shapes, batch_size=2)
    for s, b in zip(shapes, batched):
        one = explain_shape(model, ckpt, s)
        np.testing.assert_array_equal(one.predicted, b.predicted)
        np.testing.assert_allclose(one.probabilities, b.probabilities, atol=1e-5)
        assert [a.name for a in one.affordances] == [a.name for a in b.affordances]


def test_records_round_trip_through_the_json(loaded) -> None:
    model, ckpt = loaded
    e = explain_shape(model, ckpt, _mug(), min_fraction=0.0)
    assert e.data["version"] == SCHEMA_VERSION == 2
    again = Explanation(data=json.loads(json.dumps(e.data)), points=e.points)
    assert again.to_json() == json.loads(json.dumps(e.data))
    assert summary_text(again) == e.summary


# ---------------------------------------------------------------------------- scans


def _table_scene(rng: np.random.Generator) -> np.ndarray:
    table = np.c_[rng.uniform(-1, 1, 3000), np.zeros(3000), rng.uniform(-1, 1, 3000)]
    cup = _mug(600) * 0.2 + [0.3, 0.4, 0.2]
    box = rng.uniform(-0.1, 0.1, (800, 3)) + [-0.5, 0.6, -0.4]
    return np.r_[table, cup, box]


def test_remove_plane_and_largest_cluster_cut_the_object_out() -> None:
    rng = np.random.default_rng(0)
    scene = _table_scene(rng)
    assert any("scene" in w for w in scene_warnings(scene))
    res = clean_scan(scene, remove_plane=True, largest_cluster=True)
    assert res.removed["plane"] >= 2900
    kept = np.flatnonzero(res.keep)
    assert res.removed["clusters"] > 0 and len(kept) < 1300
    assert scene_warnings(_mug(800)) == []


# ---------------------------------------------------------------------------- CLI


def test_cli_many_shapes_save_points_and_provenance(
    ckpt_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "shapes"
    folder.mkdir()
    np.save(folder / "a.npy", _mug(seed=1))
    np.save(folder / "b.npy", _mug(seed=2))
    (folder / "notes.md").write_text("not a shape")
    np.save(tmp_path / "c.npy", _mug(seed=3) @ rotation_to_y_up("z"))
    argv = ["explain", str(ckpt_path), str(folder), "c.npy", "--save-points", "--no-png", "-q"]
    assert main(argv + ["--up", "z"]) == 0
    for stem in ("a", "b", "c"):
        out = tmp_path / f"{stem}.explanation"
        assert sorted(p.name for p in out.iterdir()) == [
            "explanation.html", "explanation.json", "points.npz", "points.ply",
        ]  # fmt: skip
    data = json.loads((tmp_path / "c.explanation" / "explanation.json").read_text())
    assert "--save-points" in data["provenance"]["command"]
    assert data["points_files"]["npz"] == "points.npz"
    z = np.load(tmp_path / "c.explanation" / "points.npz")
    m = len(_mug(seed=3))
    assert z["probabilities"].shape == (m, 18) and z["predicted"].shape == (m,)
    assert z["familiar"].dtype == bool and z["top_prototype"].shape == (m,)
    np.testing.assert_allclose(z["points"], _mug(seed=3) @ rotation_to_y_up("z"), atol=1e-9)
    ply = (tmp_path / "c.explanation" / "points.ply").read_text().splitlines()
    assert f"element vertex {m}" in ply and len(ply) == ply.index("end_header") + 1 + m
    assert capsys.readouterr().out.count("explanation: ") == 3


def test_cli_scan_options_report_what_they_removed(ckpt_path: Path, tmp_path: Path, capsys) -> None:
    np.save(tmp_path / "scene.npy", _table_scene(np.random.default_rng(0)))
    argv = ["explain", str(ckpt_path), str(tmp_path / "scene.npy"), "--json", "-q"]
    assert main(argv + ["--remove-plane", "--largest-cluster", "--remove-outliers"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["input"]["removed"]) == {"plane", "clusters", "outliers"}
    assert main(argv) == 0
    assert any("scene" in w for w in json.loads(capsys.readouterr().out)["input"]["warnings"])


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--up", "sideways"], "invalid choice"),
        (["--sample-points", "5"], "--sample-points must be >= 16"),
        (["--familiarity", "2"], "--familiarity must be in [0, 1]"),
        (["--batch-size", "0"], "--batch-size must be >= 1"),
    ],
)
def test_cli_bad_new_options_are_one_line_usage_errors(
    ckpt_path: Path, tmp_path: Path, capsys, flags: list[str], message: str
) -> None:
    np.save(tmp_path / "a.npy", _mug())
    code = main(["explain", str(ckpt_path), str(tmp_path / "a.npy"), "--json", *flags])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and "Traceback" not in err


def test_cli_empty_folder_is_one_line_error(ckpt_path: Path, tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["explain", str(ckpt_path), str(tmp_path / "empty"), "--json"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no supported shape files" in err[0]


def test_help_shows_defaults_and_the_example_model(capsys) -> None:
    assert main(["explain", "--help"]) == 0
    text = capsys.readouterr().out
    assert "(default: y)" in text and "(default: 10000)" in text and "unfamiliar" in text
    assert main(["--help"]) == 0
    assert "examples/models/xpointnet_pn2_synth.pt" in capsys.readouterr().out


def test_load_shape_turns_the_file_to_y_up(tmp_path: Path) -> None:
    from xpoint.data.shapes import load_shape

    np.save(tmp_path / "z.npy", np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(
        load_shape(tmp_path / "z.npy", up="z").points, [[0, 2, 0], [1, 0, 0]]
    )
    with pytest.raises(ValueError, match="up must be one of"):
        load_shape(tmp_path / "z.npy", up="auto")
