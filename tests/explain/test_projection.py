"""Prototype projection: exact streaming top-k, candidates, batch-size independence, bounded state,
the push and the truncated-normal refit, the checkpoint record and `xpoint project`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.checkpoint import load_checkpoint, load_model, write_checkpoint_dict
from xpoint.cli import main
from xpoint.data.h5 import ShapeDataset
from xpoint.data.transforms import multiclass_targets
from xpoint.explain.projection import apply_projection, candidate_mask, project_prototypes
from xpoint.explain.refit import MATCH_BINS, fit_truncated_normal, truncated_normal_nll
from xpoint.models import build_model
from xpoint.testing import make_tiny_checkpoint, tiny_config, toy_split

N = 64
K = 3


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return toy_split(tmp_path_factory.mktemp("proj") / "train.h5", shapes=8, seed=0)


def tiny_model(task: str = "multiclass", seed: int = 0, **model: object) -> torch.nn.Module:
    cfg = tiny_config(task, model=dict(model)) if model else tiny_config(task)
    torch.manual_seed(seed)
    return build_model(cfg.model).double().eval()


def brute_force_topk(model: torch.nn.Module, dataset: ShapeDataset, k: int) -> tuple:
    """The reference: every shape alone, first best candidate point per shape, shapes sorted by
    (log density desc, index asc)."""
    protos = model.prototypes
    per_shape = []
    for i in range(len(dataset)):
        sample = dataset[i]
        with torch.no_grad():
            out = model(sample["points"].double()[None])
        mask = candidate_mask(sample["labels"].double()[None], protos.prototype_class, model.task)
        logd = out.log_density.masked_fill(~mask, -math.inf)[0]  # (N, P)
        best, arg = logd.max(0)
        per_shape.append((best.numpy(), arg.numpy()))
    p = protos.num_prototypes
    shapes = np.full((p, k), -1)
    points = np.full((p, k), -1)
    values = np.full((p, k), -np.inf)
    for j in range(p):
        ranked = sorted(
            (-per_shape[i][0][j], i) for i in range(len(dataset)) if np.isfinite(per_shape[i][0][j])
        )
        for r, (neg, i) in enumerate(ranked[:k]):
            shapes[j, r], points[j, r], values[j, r] = i, per_shape[i][1][j], -neg
    return shapes, points, values


@pytest.mark.parametrize("push", [False, True])
def test_topk_is_exact_against_brute_force(split: Path, push: bool) -> None:
    data = ShapeDataset(split)
    model = tiny_model()
    result = project_prototypes(model, data, top_k=K, batch_size=4, push=push, progress=False)
    # after projection the model is the projected one: the top-k must be its exact top-k
    shapes, points, values = brute_force_topk(model, data, K)
    np.testing.assert_array_equal(result.top_shape.numpy(), shapes)
    np.testing.assert_array_equal(result.top_point.numpy(), points)
    np.testing.assert_allclose(result.top_activation.numpy(), np.exp(values), rtol=1e-9)
    for j, rec in enumerate(result.record["prototypes"]):
        kept = [ex["shape_index"] for ex in rec["examples"]]
        assert kept == [s for s in shapes[j] if s >= 0]
        assert len(set(kept)) == len(kept), "top-k shapes must be distinct"


def test_only_points_of_the_prototype_class_are_candidates(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model()
    result = project_prototypes(model, data, top_k=K, batch_size=5, refit="keep", progress=False)
    cls = model.prototypes.prototype_class
    for rec in result.record["prototypes"]:
        c = rec["class_index"]
        cases = list(rec["examples"]) + ([rec["source"]] if rec["source"] else [])
        for case in cases:
            labels = data[case["shape_index"]]["labels"]
            assert int(multiclass_targets(labels)[case["point_index"]]) == c
        # lift (scores 0.4 < 0.5) and every class absent from the split get no cases
        if c not in (0, 1, 7, 18):
            assert rec["source"] is None and rec["examples"] == [] and not rec["projected"]
    assert set(result.record["unprojected"]) == {
        j for j in range(len(cls)) if int(cls[j]) not in (0, 1, 7, 18)
    }


def test_shared_prototypes_take_every_point(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model("multilabel")
    assert bool((model.prototypes.prototype_class < 0).all())
    result = project_prototypes(model, data, top_k=K, batch_size=3, refit="class", progress=False)
    shapes, points, _ = brute_force_topk(model, data, K)
    np.testing.assert_array_equal(result.top_shape.numpy(), shapes)
    np.testing.assert_array_equal(result.top_point.numpy(), points)
    assert (result.top_shape >= 0).all(), "with every point a candidate no slot stays empty"


def test_multilabel_class_specific_uses_scores_at_least_half() -> None:
    labels = torch.zeros(1, 4, 18)
    labels[0, 0, 3] = 0.5
    labels[0, 1, 3] = 0.49
    labels[0, 2, 5] = 1.0
    cls = torch.tensor([3, 5, -1])
    mask = candidate_mask(labels, cls, "multilabel")
    assert mask[0, :, 0].tolist() == [True, False, False, False]
    assert mask[0, :, 1].tolist() == [False, False, True, False]
    assert mask[0, :, 2].all()


def test_result_does_not_depend_on_batch_size(split: Path) -> None:
    data = ShapeDataset(split)
    results, models = [], []
    for batch_size in (1, 3, 8):
        model = tiny_model(seed=3)
        results.append(
            project_prototypes(model, data, top_k=K, batch_size=batch_size, progress=False)
        )
        models.append(model)
    for other, model in zip(results[1:], models[1:]):
        torch.testing.assert_close(other.top_shape, results[0].top_shape, rtol=0, atol=0)
        torch.testing.assert_close(other.top_point, results[0].top_point, rtol=0, atol=0)
        torch.testing.assert_close(model.prototypes.anchors, models[0].prototypes.anchors)
        # (mu, sigma) are fitted to a histogram of float cosines: a last-bit difference of the
        # batched features can move a point across a bin edge (width 1e-3), so equal to ~1e-4
        torch.testing.assert_close(model.prototypes.mu, models[0].prototypes.mu, rtol=0, atol=1e-4)
        torch.testing.assert_close(
            model.prototypes.sigma, models[0].prototypes.sigma, rtol=0, atol=1e-4
        )


def test_state_is_bounded_by_prototypes_and_k_not_by_the_set(tmp_path: Path) -> None:
    small = ShapeDataset(toy_split(tmp_path / "small.h5", shapes=4, seed=1))
    large = ShapeDataset(toy_split(tmp_path / "large.h5", shapes=24, seed=2))
    a = project_prototypes(tiny_model(), small, top_k=K, batch_size=4, progress=False)
    b = project_prototypes(tiny_model(), large, top_k=K, batch_size=4, progress=False)
    assert a.state_bytes == b.state_bytes > 0
    p = tiny_model().prototypes.num_prototypes
    # at most: K heatmaps of N float32 per prototype, the refit's histogram (counts and the
    # two-part sums: 3 MATCH_BINS + 2 float64 per prototype), O(P (K + D)) bookkeeping and the
    # fixed familiarity histogram; never S * N * D features
    assert b.state_bytes <= max(p * K * N * 4 + p * 1024 + 6000 * 8, p * (3 * MATCH_BINS + 2) * 8)
    for rec in b.record["prototypes"]:
        assert len(rec["examples"]) <= K
        for ex in rec["examples"]:
            assert ex["coords"].shape == (N, 3) and ex["coords"].dtype == torch.float16
            assert ex["heatmap"].shape == (N,) and ex["heatmap"].dtype == torch.float16


def test_push_puts_each_anchor_on_its_source_feature(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model()
    before = model.prototypes.anchors.detach().clone()
    result = project_prototypes(model, data, top_k=K, batch_size=4, refit="keep", progress=False)
    after = model.prototypes.anchors.detach()
    for rec in result.record["prototypes"]:
        j = rec["prototype"]
        if not rec["projected"]:
            torch.testing.assert_close(after[j], before[j])
            continue
        src = rec["source"]
        with torch.no_grad():
            out = model(data[src["shape_index"]]["points"].double()[None])
        feature = torch.nn.functional.normalize(out.features[0, src["point_index"]], dim=0)
        torch.testing.assert_close(after[j], feature)
        assert out.cosine[0, src["point_index"], j] == pytest.approx(1.0, abs=1e-9)
        # the source is the max-cosine candidate of the OLD anchor
        assert src["cosine_before"] == pytest.approx(float(before[j] @ feature), abs=1e-9)
        assert rec["activation_after"] == pytest.approx(
            float(out.activations[0, src["point_index"], j]), rel=1e-9
        )
        assert src["patch"][0] == src["point_index"]


def test_owned_refit_partitions_the_candidates(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model()
    result = project_prototypes(model, data, top_k=K, batch_size=4, refit="owned", progress=False)
    cls = model.prototypes.prototype_class
    labels = torch.stack([data[i]["labels"] for i in range(len(data))])
    targets = multiclass_targets(labels)
    for c in (0, 1, 7, 18):
        fitted = sum(
            rec["fit"]["points"] for rec in result.record["prototypes"] if rec["class_index"] == c
        )
        assert fitted == int((targets == c).sum())
    for rec in result.record["prototypes"]:
        assert rec["sigma_after"] >= model.prototypes.sigma_min - 1e-9
        assert -1.0 <= rec["mu_after"] <= 1.0
        if rec["fit"] is None or rec["fit"]["points"] < 2:  # nothing to fit: kept
            assert rec["mu_after"] == pytest.approx(rec["mu_before"], abs=1e-6)
    assert int(cls.numel()) == len(result.record["prototypes"])


def test_keep_refit_keeps_mu_and_sigma(split: Path) -> None:
    model = tiny_model()
    mu, sigma = model.prototypes.mu.detach().clone(), model.prototypes.sigma.detach().clone()
    project_prototypes(model, ShapeDataset(split), top_k=K, refit="keep", progress=False)
    torch.testing.assert_close(model.prototypes.mu, mu)
    torch.testing.assert_close(model.prototypes.sigma, sigma)


@pytest.mark.parametrize("mu,sigma", [(0.7, 0.15), (-0.2, 0.4), (0.95, 0.05)])
def test_truncated_normal_fit_recovers_parameters(mu: float, sigma: float) -> None:
    from scipy.stats import truncnorm

    a, b = (-1 - mu) / sigma, (1 - mu) / sigma
    s = truncnorm.rvs(a, b, loc=mu, scale=sigma, size=40000, random_state=np.random.default_rng(7))
    n, s1, s2 = float(s.size), float(s.sum()), float((s * s).sum())
    fit_mu, fit_sigma = fit_truncated_normal(n, s1, s2, sigma_min=0.01)
    assert fit_mu == pytest.approx(mu, abs=0.02)
    assert fit_sigma == pytest.approx(sigma, rel=0.05)
    # it is the maximum: no better than the truth would be a failure of the optimiser
    assert (
        truncated_normal_nll(fit_mu, fit_sigma, n, s1, s2)
        <= truncated_normal_nll(mu, sigma, n, s1, s2) + 1e-9
    )
    # and the NLL from sufficient statistics equals scipy's on the samples
    ref = -truncnorm.logpdf(s, a, b, loc=mu, scale=sigma).mean()
    assert truncated_normal_nll(mu, sigma, n, s1, s2) == pytest.approx(ref, rel=1e-9)


def test_fit_floors_sigma_and_handles_degenerate_samples() -> None:
    assert fit_truncated_normal(1.0, 0.3, 0.09, sigma_min=0.05) == (0.3, 0.05)
    mu, sigma = fit_truncated_normal(5.0, 5.0, 5.0, sigma_min=0.05)  # all s = 1
    assert (mu, sigma) == (1.0, 0.05)
    s = np.full(100, 0.999) + np.linspace(0, 1e-3, 100)
    mu, sigma = fit_truncated_normal(100.0, float(s.sum()), float((s * s).sum()), sigma_min=0.05)
    assert sigma == pytest.approx(0.05) and mu <= 1.0


def test_prototypes_sharing_a_source_are_flagged(split: Path) -> None:
    model = tiny_model()
    with torch.no_grad():  # prototypes 0 and 1 (both grasp) point the same way
        model.prototypes.anchor_param[1] = model.prototypes.anchor_param[0]
    result = project_prototypes(model, ShapeDataset(split), top_k=K, refit="keep", progress=False)
    assert [0, 1] in result.duplicates
    recs = result.record["prototypes"]
    assert (recs[0]["source"]["shape_index"], recs[0]["source"]["point_index"]) == (
        recs[1]["source"]["shape_index"],
        recs[1]["source"]["point_index"],
    )


def test_head_finetuning_touches_only_the_head(split: Path) -> None:
    model = tiny_model()
    result = project_prototypes(model, ShapeDataset(split), top_k=K, refit="keep", progress=False)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model2 = tiny_model()
    result2 = project_prototypes(
        model2, ShapeDataset(split), top_k=K, finetune_head_epochs=2, refit="keep", progress=False
    )
    assert len(result2.record["head_losses"]) == 2
    for name, tensor in model2.state_dict().items():
        if name.startswith("head."):
            continue
        torch.testing.assert_close(tensor, state[name], msg=f"{name} changed")
    assert not torch.allclose(model2.head.weight, state["head.weight"])
    # fine-tuning does not change the cases (activations do not depend on the head)
    torch.testing.assert_close(result2.top_shape, result.top_shape, rtol=0, atol=0)


def test_checkpoint_round_trip_weights_only(tmp_path: Path, split: Path) -> None:
    ckpt_path = make_tiny_checkpoint(tmp_path / "tiny.pt")
    model, ckpt = load_model(ckpt_path)
    val = ShapeDataset(
        toy_split(tmp_path / "val.h5", shapes=4, seed=5),
        num_points=ckpt["config"]["data"]["num_points"],
    )
    data = ShapeDataset(split, num_points=ckpt["config"]["data"]["num_points"])
    result = project_prototypes(
        model, data, top_k=2, val_dataset=val, finetune_head_epochs=1, progress=False
    )
    out = write_checkpoint_dict(tmp_path / "proj.pt", apply_projection(ckpt, result))
    raw = torch.load(out, map_location="cpu", weights_only=True)
    assert raw["projection"]["format_version"] == 1
    assert set(raw["projection"]["metrics"]) == {"before", "after", "finetuned"}
    for stage in ("before", "after", "finetuned"):
        assert 0.0 <= raw["projection"]["metrics"][stage]["mAP"] <= 1.0
    reloaded, ck2 = load_model(out)
    torch.testing.assert_close(reloaded.prototypes.anchors, model.prototypes.anchors.float())
    rec = load_checkpoint(out)["projection"]["prototypes"][0]
    for key in (
        "prototype",
        "class_name",
        "source",
        "activation_before",
        "activation_after",
        "mu_before",
        "mu_after",
        "sigma_before",
        "sigma_after",
        "examples",
    ):
        assert key in rec


def test_project_command(tmp_path: Path, split: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    val = toy_split(tmp_path / "val.h5", shapes=3, seed=9)
    out = tmp_path / "proj.pt"
    argv = [
        "project",
        str(ckpt),
        "--data",
        str(split),
        "--out",
        str(out),
        "--top-k",
        "2",
        "--val",
        str(val),
        "-q",
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "duplicates:" in text and "validation before" in text and "validation after" in text
    assert "grasp" in text and str(out) in text
    projection = load_checkpoint(out)["projection"]
    assert projection["settings"]["top_k"] == 2
    assert len(projection["projection_set"]["sha256"]) == 64
    assert main(argv) == 2  # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0


def test_project_refuses_a_baseline(
    tmp_path: Path, split: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = make_tiny_checkpoint(tmp_path / "base.pt", prototypes=False)
    out = tmp_path / "proj.pt"
    assert main(["project", str(ckpt), "--data", str(split), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no prototypes" in err[0]
    assert not out.exists()


def test_match_refit_reproduces_the_old_activations_better_than_keeping(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model(seed=4)
    old = tiny_model(seed=4)  # an untouched twin: the activations before the push
    result = project_prototypes(model, data, top_k=K, refit="match", progress=False)
    xyz = torch.stack([data[i]["points"] for i in range(len(data))]).double()
    with torch.no_grad():
        before = old(xyz).activations
        out = model(xyz)
        # the pushed anchors with the old (mu, sigma): what "keep" would give
        old.prototypes.anchor_param.copy_(model.prototypes.anchor_param)
        kept = old(xyz).activations
    for rec in result.record["prototypes"]:
        j = rec["prototype"]
        if not rec["projected"]:
            continue
        fit = rec["fit"]
        assert fit["points"] == xyz.shape[0] * xyz.shape[1]
        rmse_keep = float(((kept[..., j] - before[..., j]) ** 2).mean().sqrt())
        rmse_fit = float(((out.activations[..., j] - before[..., j]) ** 2).mean().sqrt())
        # the histogram's numbers agree with the brute-force ones (bins of width 1e-3)
        assert fit["rmse_activation_keep"] == pytest.approx(rmse_keep, rel=0.05, abs=1e-3)
        assert fit["rmse_activation"] == pytest.approx(rmse_fit, rel=0.05, abs=1e-3)
        assert rmse_fit <= rmse_keep + 1e-3
    improved = [
        r
        for r in result.record["prototypes"]
        if r["projected"] and r["fit"]["rmse_activation"] < 0.9 * r["fit"]["rmse_activation_keep"]
    ]
    assert improved, "on a random model the push moves anchors far enough to need a refit"


@pytest.mark.parametrize("truncated", [True, False])
@pytest.mark.parametrize("mu,sigma", [(0.9, 0.05), (-0.3, 0.7), (1.0, 0.05), (0.2, 3.0)])
def test_refit_density_is_the_layers_and_its_gradient_is_right(
    mu: float, sigma: float, truncated: bool
) -> None:
    from xpoint.explain.refit import _log_density_and_grad, activation_density
    from xpoint.models.prototypes import truncated_normal_log_pdf, untruncated_log_kernel

    x = np.linspace(-1.0, 1.0, 41)
    t = (
        torch.tensor(x),
        torch.tensor(mu, dtype=torch.float64),
        torch.tensor(sigma, dtype=torch.float64),
    )
    ref = (truncated_normal_log_pdf(*t) if truncated else untruncated_log_kernel(*t)).exp()
    np.testing.assert_allclose(activation_density(x, mu, sigma, truncated), ref.numpy(), rtol=1e-12)
    _, d_mu, d_sigma = _log_density_and_grad(x, mu, sigma, truncated)
    h = 1e-6
    num_mu = (
        _log_density_and_grad(x, mu + h, sigma, truncated)[0]
        - _log_density_and_grad(x, mu - h, sigma, truncated)[0]
    ) / (2 * h)
    num_sigma = (
        _log_density_and_grad(x, mu, sigma + h, truncated)[0]
        - _log_density_and_grad(x, mu, sigma - h, truncated)[0]
    ) / (2 * h)
    np.testing.assert_allclose(d_mu, num_mu, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d_sigma, num_sigma, rtol=1e-5, atol=1e-4)


def test_project_command_bad_inputs(
    tmp_path: Path, split: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "proj.pt"
    cases = [
        (["--data", str(tmp_path / "nope.h5")], "nope.h5"),
        (["--data", str(split), "--top-k", "0"], "--top-k"),
        (["--data", str(split), "--finetune-epochs", "-1"], "--finetune-epochs"),
    ]
    for extra, word in cases:
        code = main(["project", str(ckpt), "--out", str(out), "-q", *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert code in (1, 2) and len(err) == 1 and word in err[0], (extra, err)
        assert not out.exists()
    (tmp_path / "notes.txt").write_text("not a model")
    assert (
        main(
            ["project", str(tmp_path / "notes.txt"), "--data", str(split), "--out", str(out), "-q"]
        )
        == 1
    )
    assert "notes.txt" in capsys.readouterr().err
    folder = split.parent  # a folder stands for its train.h5
    assert main(["project", str(ckpt), "--data", str(folder), "--out", str(out), "-q"]) == 0
    assert load_checkpoint(out)["projection"]["projection_set"]["shapes"] == 8


def test_project_command_re_measures_a_recorded_self_check(
    tmp_path: Path, split: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from xpoint.self_check import record_self_check

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    spec = {
        "generator": "xpoint.data.synth.generate_split",
        "shapes": 2,
        "seed": 77,
        "split": "val",
        "num_points": 128,
        "categories": ["Mug"],
    }
    before = record_self_check(ckpt, spec=spec)
    out = tmp_path / "proj.pt"
    assert main(["project", str(ckpt), "--data", str(split), "--out", str(out), "-q"]) == 0
    assert "self-check after projection: mIoU" in capsys.readouterr().out
    metrics = load_checkpoint(out)["metrics"]
    assert metrics["before_projection"]["self_check"]["metrics"] == before["metrics"]
    assert metrics["self_check"]["spec"] == spec
    # it is the projected model's own: measuring again gives the same numbers
    again = record_self_check(out, out=tmp_path / "again.pt")
    assert again["metrics"] == metrics["self_check"]["metrics"]


def test_cap_refit_makes_each_source_its_prototypes_most_activating_point(split: Path) -> None:
    data = ShapeDataset(split)
    model = tiny_model(seed=5)
    result = project_prototypes(model, data, top_k=K, progress=False)  # the default: cap
    assert result.record["settings"]["refit"] == "cap"
    xyz = torch.stack([data[i]["points"] for i in range(len(data))]).double()
    with torch.no_grad():
        act = model(xyz).activations  # (S, N, P)
    from xpoint.explain.refit import SIGMA_MAX

    for rec in result.record["prototypes"]:
        if not rec["projected"]:
            continue
        j = rec["prototype"]
        assert rec["mu_after"] == pytest.approx(1.0, abs=1e-5)
        assert model.prototypes.sigma_min <= rec["sigma_after"] <= SIGMA_MAX + 1e-6
        # s = 1 at the source and the density falls with s: nothing in the set beats it
        assert rec["activation_after"] == pytest.approx(float(act[..., j].max()), rel=1e-6)
        assert all(
            ex["activation"] <= rec["activation_after"] * (1 + 1e-9) for ex in rec["examples"]
        )
        assert rec["fit"]["rmse_activation"] >= 0.0  # recorded (a cap may fit worse than keep)
