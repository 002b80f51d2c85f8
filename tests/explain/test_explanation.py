"""The explanation of one shape: contributions add up to the logits, heatmaps map back onto the
original points through resampling, the JSON schema, familiarity, unprojected models, labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.affordances import AFFORDANCES, NO_LABEL_INDEX
from xpoint.checkpoint import load_model, write_checkpoint_dict
from xpoint.data.h5 import ShapeDataset
from xpoint.data.preprocess import preprocess
from xpoint.explain.explanation import explain_shape, summary_text
from xpoint.explain.projection import apply_projection, project_prototypes
from xpoint.explain.types import SCHEMA, Explanation
from xpoint.io import to_jsonable
from xpoint.testing import make_tiny_checkpoint, toy_split

MODEL_POINTS = 128  # tiny_config's data.num_points


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An unprojected tiny checkpoint, its projected twin and a multilabel one, plus a split."""
    root = tmp_path_factory.mktemp("explain")
    plain = make_tiny_checkpoint(root / "tiny.pt", seed=1)
    split = toy_split(
        root / "train.h5", 8, seed=0, num_points=160, categories=["Mug"], soft_lift=False
    )
    model, ckpt = load_model(plain)
    result = project_prototypes(
        model, ShapeDataset(split, num_points=MODEL_POINTS), top_k=3, progress=False
    )
    projected = write_checkpoint_dict(root / "proj.pt", apply_projection(ckpt, result))
    multilabel = make_tiny_checkpoint(root / "ml.pt", task="multilabel", seed=2)
    return {"plain": plain, "projected": projected, "multilabel": multilabel, "split": split}


def _cloud(m: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(m, 3)) * [1.0, 2.0, 0.5] + [3.0, -1.0, 0.2]


def _reference(model: torch.nn.Module, points: np.ndarray):
    """The model's own per-model-point outputs for `points`, and the preprocessing."""
    prep = preprocess(points, num_points=MODEL_POINTS)
    with torch.no_grad():
        out = model(torch.as_tensor(prep.points)[None])
    return prep, out


@pytest.mark.parametrize("m", [300, 57])  # fewer and more original points than the model's N
@pytest.mark.parametrize("which", ["plain", "projected", "multilabel"])
def test_contributions_add_up_to_the_logits(models: dict[str, Path], m: int, which: str) -> None:
    model, ckpt = load_model(models[which])
    points = _cloud(m)
    expl = explain_shape(model, ckpt, points, top_k=2, min_fraction=0.0)
    prep, out = _reference(model, points)
    logits = out.logits[0].double().numpy()
    near = prep.nearest_sample
    assert expl.data["affordances"], "a random tiny model still predicts something"
    for entry in expl.data["affordances"]:
        c = AFFORDANCES.index(entry["name"])
        covered = (
            (expl.predicted == c)
            if model.task == "multiclass"
            else (expl.probabilities[:, c] >= 0.5)
        )
        assert int(covered.sum()) == entry["points"]
        total = (
            entry["bias"]
            + sum(p["contribution"] for p in entry["prototypes"])
            + entry["other_contribution"]
        )
        assert total == pytest.approx(entry["logit"], rel=1e-6, abs=1e-6)  # float32 model
        # and the logit is the model's, averaged over the covered original points
        assert entry["logit"] == pytest.approx(
            float(logits[near[covered], c].mean()), rel=1e-5, abs=1e-5
        )
        weight = model.head.weight.detach().double().numpy()
        act = out.activations[0].double().numpy()
        for proto in entry["prototypes"]:
            j = proto["prototype"]
            assert proto["weight"] == pytest.approx(weight[c, j])
            assert proto["contribution"] == pytest.approx(
                weight[c, j] * act[near[covered], j].mean(), rel=1e-5, abs=1e-6
            )
        shares = [abs(p["share"]) for p in entry["prototypes"] if p["share"] is not None]
        assert sum(shares) <= 1.0 + 1e-9


@pytest.mark.parametrize("m", [400, 40])
def test_heatmaps_map_back_to_the_original_points(models: dict[str, Path], m: int) -> None:
    model, ckpt = load_model(models["projected"])
    points = _cloud(m, seed=3)
    points[5] = np.nan  # a dropped point gets no value
    expl = explain_shape(model, ckpt, points, min_fraction=0.0)
    prep, out = _reference(model, points)
    act = out.activations[0].numpy()
    assert expl.points.shape == (m, 3) and expl.probabilities.shape == (m, 18)
    assert expl.predicted.shape == (m,) and expl.familiar.shape == (m,)
    assert expl.heatmaps
    finite = np.isfinite(points).all(1)
    for j, heat in expl.heatmaps.items():
        assert heat.shape == (m,)
        assert np.isnan(heat[5])
        # each finite original point carries the activation of its nearest model point ...
        np.testing.assert_allclose(heat[finite], act[prep.nearest_sample[finite], j], rtol=1e-6)
        # ... and a point the model saw carries exactly its own value
        np.testing.assert_allclose(heat[prep.indices], act[:, j], rtol=1e-6)
    # nearest by distance in the original coordinates
    d_all = ((points[finite][:, None] - points[prep.indices][None]) ** 2).sum(-1)
    np.testing.assert_array_equal(
        np.take_along_axis(d_all, prep.nearest_sample[finite][:, None], 1)[:, 0], d_all.min(1)
    )
    assert expl.predicted[5] == NO_LABEL_INDEX and not expl.familiar[5]


def test_json_schema(models: dict[str, Path], tmp_path: Path) -> None:
    model, ckpt = load_model(models["projected"])
    shape = tmp_path / "teapot.npy"
    np.save(shape, _cloud(200).astype(np.float32))
    expl = explain_shape(model, ckpt, shape, min_fraction=0.0)
    data = json.loads(json.dumps(to_jsonable(expl.data)))
    assert data["schema"] == SCHEMA and data["version"] == 2
    for key in ("input", "model", "affordances", "familiarity", "provenance", "summary"):
        assert key in data
    for key in ("path", "name", "format", "original_points", "model_points", "centroid", "scale"):
        assert key in data["input"]
    assert data["input"]["name"] == "teapot" and data["input"]["format"] == "npy"
    assert data["input"]["original_points"] == 200
    assert data["input"]["model_points"] == MODEL_POINTS
    for key in ("path", "sha256", "backbone", "task", "projected"):
        assert key in data["model"]
    assert data["model"]["projected"] is True and len(data["model"]["sha256"]) == 64
    assert data["model"]["eval_mode"] is True
    for entry in data["affordances"]:
        for key in (
            "name",
            "score",
            "points",
            "fraction",
            "unfamiliar_fraction",
            "sentence",
            "prototypes",
        ):
            assert key in entry
        assert entry["sentence"].startswith(
            ("This teapot can ", "xpoint has no training case for most of this teapot")
        )
        for proto in entry["prototypes"]:
            for key in (
                "prototype",
                "activation",
                "contribution",
                "weight",
                "mu",
                "sigma",
                "training_examples",
            ):
                assert key in proto
            for ex in proto["training_examples"]:
                for key in ("shape_id", "category", "activation"):
                    assert key in ex
    assert data["summary"] == summary_text(expl)
    assert "This teapot can" in data["summary"] or "most of this teapot" in data["summary"]


def test_projected_explanation_names_training_objects(models: dict[str, Path]) -> None:
    model, ckpt = load_model(models["projected"])
    expl = explain_shape(model, ckpt, _cloud(150), name="cup", min_fraction=0.0)
    records = {r["prototype"]: r for r in ckpt["projection"]["prototypes"]}
    entry = expl.data["affordances"][0]
    top = entry["prototypes"][0]
    examples = records[top["prototype"]]["examples"]
    if examples:  # the sentence lists the top prototype's cases, in order
        first = examples[0]
        assert f"{first['category']} {first['shape_id']}" in entry["sentence"]
        hedged = entry["sentence"].startswith("xpoint has no training case for most of this cup")
        if hedged:  # random clouds and an untrained model: mostly unfamiliar
            assert "the closest cases are" in entry["sentence"]
        else:
            assert entry["sentence"].startswith("This cup can ")
            assert "like these training objects:" in entry["sentence"]
        ex = expl.examples[top["prototype"]][0]
        assert ex.coords.shape == (MODEL_POINTS, 3) and ex.heatmap.shape == (MODEL_POINTS,)
        assert ex.patch[0] == ex.point_index


def test_unprojected_model_says_it_has_no_training_objects(models: dict[str, Path]) -> None:
    model, ckpt = load_model(models["plain"])
    expl = explain_shape(model, ckpt, _cloud(100), name="thing", min_fraction=0.0)
    assert expl.data["model"]["projected"] is False
    assert expl.data["familiarity"]["threshold_source"] == "default"
    for entry in expl.data["affordances"]:
        assert "no training objects to show" in entry["sentence"]
        assert all(p["training_examples"] == [] for p in entry["prototypes"])
        assert entry["prototypes"], "activations and contributions are still explained"
    assert all(v == [] for v in expl.examples.values())


def test_familiarity(models: dict[str, Path]) -> None:
    """Three calibrated point tests (surface, feature, non-flat prototype) and the shape test,
    checked against a reference computed here from the calibration and one plain forward
    pass."""
    from xpoint.explain import familiarity as F

    model, ckpt = load_model(models["projected"])
    points = _cloud(120)
    cal = F.calibration_for(model, ckpt)
    # stored by the projection: training shapes spread over the projection set
    assert cal is not None and cal.source.endswith("shapes spread over the projection set")
    expl = explain_shape(model, ckpt, points, min_fraction=0.0)
    fam = expl.data["familiarity"]
    assert fam["threshold"] == pytest.approx(cal.similarity_threshold)
    assert fam["threshold_source"] == "calibration"
    assert fam["surface_threshold"] == pytest.approx(cal.surface_threshold)
    prep, out = _reference(model, points)
    x = torch.as_tensor(prep.points).unsqueeze(0)
    surface = F.surface_statistic(x)[0].numpy()
    feature = F.feature_statistic(x, out.features, cal.bank)[0].numpy()
    logq = F.best_log_similarity(
        model.prototypes, out.log_density, F.flat_prototypes(model.prototypes)
    )
    assert cal.shape is not None  # the projection calibrated the shape test too
    from xpoint.explain import shape_familiarity as S

    stat = cal.shape.statistic(S.descriptors(out.features))
    marked = S.unfamiliar_by_share(cal.shape.share(stat), feature[None])[0]
    assert fam["shape"]["statistic"] == pytest.approx(float(stat[0]))
    assert fam["shape"]["threshold"] == pytest.approx(cal.shape.threshold)
    assert fam["failed_points"]["shape"] == int(marked[prep.nearest_sample].sum())
    ok = (
        (surface <= cal.surface_threshold)
        & (feature <= cal.feature_threshold)
        & (logq[0].numpy() >= np.log(cal.similarity_threshold))
        & ~marked
    )
    np.testing.assert_array_equal(expl.familiar, ok[prep.nearest_sample])
    assert fam["unfamiliar_points"] == int((~expl.familiar).sum())
    for entry in expl.data["affordances"]:
        c = AFFORDANCES.index(entry["name"])
        covered = expl.predicted == c
        assert entry["unfamiliar_fraction"] == pytest.approx((~expl.familiar[covered]).mean())
    lenient = explain_shape(model, ckpt, points, familiarity=0.0)
    assert lenient.data["familiarity"]["failed_points"]["prototype"] == 0
    assert lenient.data["familiarity"]["threshold_source"] == "argument"
    strict = explain_shape(model, ckpt, points, familiarity=1.0)
    assert strict.data["familiarity"]["unfamiliar_fraction"] > 0.9


def test_min_fraction_filters_small_affordances(tmp_path: Path) -> None:
    # an untrained model that predicts several affordances on this cloud (with the recipe's
    # add-on layer and mu = 1 an untrained tiny model predicts one class everywhere)
    varied = make_tiny_checkpoint(
        tmp_path / "varied.pt", seed=0, model={"add_on": False, "learn_mu": True}
    )
    model, ckpt = load_model(varied)
    points = _cloud(200)
    all_of_them = explain_shape(model, ckpt, points, min_fraction=0.0)
    fractions = sorted(e["fraction"] for e in all_of_them.data["affordances"])
    assert len(fractions) >= 2
    cut = fractions[0]
    fewer = explain_shape(model, ckpt, points, min_fraction=cut)
    assert all(e["fraction"] > cut for e in fewer.data["affordances"])
    assert len(fewer.data["affordances"]) == len(all_of_them.data["affordances"]) - fractions.count(
        cut
    )


def test_h5_shape_carries_its_labels(models: dict[str, Path]) -> None:
    model, ckpt = load_model(models["projected"])
    expl = explain_shape(model, ckpt, f"{models['split']}#2", min_fraction=0.0)
    assert isinstance(expl, Explanation)
    assert expl.labels is not None and expl.labels.shape == (160, 18)
    assert expl.data["input"]["shape_id"] == "toy0_002" and expl.data["input"]["name"] == "mug"
    assert expl.data["input"]["index"] == 2 and expl.data["input"]["has_labels"] is True
    for entry in expl.data["affordances"]:
        assert "iou" in entry and "ground_truth_points" in entry


def test_runs_in_eval_mode_and_leaves_the_model_as_it_was(models: dict[str, Path]) -> None:
    model, ckpt = load_model(models["plain"])
    points = _cloud(128)
    ref = explain_shape(model, ckpt, points)
    model.train()
    again = explain_shape(model, ckpt, points, device="auto")  # "auto" resolves like elsewhere
    assert model.training  # the caller's mode is given back
    assert next(model.parameters()).device.type == "cpu"
    np.testing.assert_allclose(ref.probabilities, again.probabilities, atol=1e-5)  # CUDA if auto


@pytest.fixture
def one_thread():
    """Tiny tensors train faster on one thread than on two contended ones; restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
def test_a_synthetic_mug_is_grasped_by_its_handle(tmp_path: Path, one_thread: None) -> None:
    """Train a tiny model briefly on synthetic mugs, project it, explain a new mug."""
    from xpoint.checkpoint import build_checkpoint
    from xpoint.data.synth import generate_shape, generate_split
    from xpoint.data.transforms import normalize_unit_sphere
    from xpoint.losses import total_loss
    from xpoint.models import build_model
    from xpoint.testing import tiny_config

    data = generate_split(24, seed=0, split="train", num_points=128, categories=["Mug"])
    xyz = torch.tensor(
        np.stack([normalize_unit_sphere(p)[0] for p in data["coords"]]), dtype=torch.float32
    )
    labels = torch.tensor(data["labels"], dtype=torch.float32)
    cfg = tiny_config(data={"num_points": 128}, model={"width": 1.0, "feature_dim": 32})
    torch.manual_seed(0)
    model = build_model(cfg.model)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    draw = torch.Generator().manual_seed(0)
    for _ in range(100):
        idx = torch.randint(0, len(xyz), (8,), generator=draw)
        loss = total_loss(model(xyz[idx]), labels[idx], model, cfg.loss)["loss"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    model.eval()
    train = [
        {
            "points": xyz[i],
            "labels": labels[i],
            "shape_id": str(data["shape_id"][i]),
            "category": str(data["category"][i]),
        }
        for i in range(len(xyz))
    ]
    result = project_prototypes(model, train, top_k=3, progress=False)
    ckpt = apply_projection(build_checkpoint(model, cfg), result)

    mug = generate_shape("Mug", 12345, num_points=2048)  # a mug the model has not seen
    path = tmp_path / "new_mug.xyz"
    np.savetxt(path, mug.points)
    expl = explain_shape(model, ckpt, path, min_fraction=0.005)
    grasp = next((a for a in expl.data["affordances"] if a["name"] == "grasp"), None)
    assert grasp is not None, [a["name"] for a in expl.data["affordances"]]
    handle = mug.part_id == 1
    covered = expl.predicted == AFFORDANCES.index("grasp")
    assert handle[covered].mean() >= 0.8, "grasp is predicted on the handle"
    assert covered[handle].mean() >= 0.5, "and covers most of it"
    top = grasp["prototypes"][0]
    assert top["class"] == "grasp" and handle[top["peak_point"]]
    assert grasp["sentence"].startswith("This new_mug can grasp like these training objects: Mug")
    assert all(ex["category"] == "Mug" for ex in top["training_examples"])


def test_the_shipped_model_grasps_a_synthetic_mug_by_its_handle() -> None:
    from xpoint.data.synth import generate_shape

    path = Path(__file__).resolve().parents[2] / "examples" / "models" / "xpointnet_pn2_synth.pt"
    model, ckpt = load_model(path)
    mug = generate_shape("Mug", 9001, num_points=2048)  # examples/make_shapes.py's mug
    expl = explain_shape(model, ckpt, mug.points, name="mug")
    grasp = next(a for a in expl.data["affordances"] if a["name"] == "grasp")
    handle = mug.part_id == 1
    covered = expl.predicted == AFFORDANCES.index("grasp")
    assert handle[covered].mean() >= 0.9 and covered[handle].mean() >= 0.5
    assert handle[grasp["prototypes"][0]["peak_point"]]
    assert grasp["sentence"].startswith("This mug can grasp like these training objects: ")
    assert grasp["prototypes"][0]["training_examples"], "the shipped model is projected"


def _without_times(doc: object) -> object:
    if isinstance(doc, dict):
        return {k: _without_times(v) for k, v in doc.items() if k not in ("timing_s", "created")}
    if isinstance(doc, list):
        return [_without_times(v) for v in doc]
    return doc


def test_prepared_shapes_explain_as_the_shapes_do(models: dict[str, Path]) -> None:
    from xpoint.explain.explanation import explain_shapes, prepare_shapes

    model, ckpt = load_model(models["projected"])
    shapes = [_cloud(300, seed=3), _cloud(90, seed=4), f"{models['split']}#2"]
    opts = {"top_k": 2, "seed": 5, "up": "auto"}
    want = [e.to_json() for e in explain_shapes(model, ckpt, shapes, **opts)]
    prepared = prepare_shapes(ckpt, shapes, **opts)
    got = [e.to_json() for e in explain_shapes(model, ckpt, prepared, **opts)]
    assert json.dumps(_without_times(got)) == json.dumps(_without_times(want))
    # prepared with other settings: prepared again, as the shapes would be
    other = prepare_shapes(ckpt, shapes, seed=6)
    again = [e.to_json() for e in explain_shapes(model, ckpt, other, **opts)]
    assert json.dumps(_without_times(again)) == json.dumps(_without_times(want))
