"""Batched prediction and evaluation, and the Table 2 layout."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.affordances import AFFORDANCES
from xpoint.data.h5 import ShapeDataset, write_dataset
from xpoint.evaluate import AnnotatedPoints, evaluate_model, format_table, predict
from xpoint.metrics import affordancenet_metrics
from xpoint.models import build_model
from xpoint.testing import tiny_config


def _split(path: Path, shapes: int = 7, points: int = 96, seed: int = 0) -> Path:
    """Random clouds whose labels are simple functions of position (a few classes present)."""
    rng = np.random.default_rng(seed)
    coords = rng.normal(size=(shapes, points, 3)).astype(np.float32)
    labels = np.zeros((shapes, points, 18), np.float32)
    labels[..., 0] = coords[..., 1] > 0.3  # grasp: binary
    labels[..., 5] = np.clip(coords[..., 0], 0, 1)  # sittable: soft
    labels[:3, :, 16] = coords[:3, :, 2] > 0.8  # cut: only in 3 shapes
    cats = ["Mug", "Chair", "Knife"] * shapes
    return write_dataset(
        path, coords, labels, [f"s{i}" for i in range(shapes)], cats[:shapes], overwrite=True
    )


def _bn_model(task: str = "multiclass", prototypes: bool = True):
    """A PointNet++ (with BatchNorm) whose running statistics are not the defaults."""
    cfg = tiny_config(
        task,
        prototypes,
        model={"backbone": "pointnet2_ssg", "width": 0.25},
        data={"num_points": 96},
    )
    torch.manual_seed(0)
    model = build_model(cfg.model)
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(4, 96, 3) * 0.5)
    return model


@pytest.mark.parametrize("task", ["multiclass", "multilabel"])
def test_batched_prediction_equals_batch_size_one(tmp_path: Path, task: str) -> None:
    dataset = ShapeDataset(_split(tmp_path / "val.h5"))
    model = _bn_model(task)
    s1, t1, e1 = predict(model, dataset, batch_size=1, progress=False)
    s4, t4, e4 = predict(model, dataset, batch_size=4, progress=False)
    assert s1.shape == (7, 96, 18) and s1.dtype == np.float32
    np.testing.assert_allclose(
        s4, s1, rtol=0, atol=1e-5
    )  # rounding; the +8/-4 head scales logits by 8
    assert np.array_equal(t1, t4)
    assert e1["shape_ids"] == [f"s{i}" for i in range(7)] == e4["shape_ids"]
    if task == "multiclass":
        assert e1["probs"].shape == (7, 96, 19)
        np.testing.assert_allclose(e1["probs"].sum(-1), 1.0, atol=1e-5)
        np.testing.assert_allclose(e1["probs"][..., :18], s1, atol=1e-6)
    else:
        assert e1["probs"] is None
    m1 = evaluate_model(model, dataset, batch_size=1, progress=False)
    m4 = evaluate_model(model, dataset, batch_size=4, progress=False)
    for key in ("mAP", "mAUC", "mIoU", "MSE_sum"):
        assert abs(m1[key] - m4[key]) < 1e-6, key
    # the model is left in the mode it came in
    assert model.training


def test_evaluate_model_is_the_benchmark_metric_of_the_predictions(tmp_path: Path) -> None:
    dataset = ShapeDataset(_split(tmp_path / "val.h5"))
    model = _bn_model()
    model.eval()
    scores, targets, _ = predict(model, dataset, batch_size=3, progress=False)
    direct = affordancenet_metrics(scores, targets)
    metrics = evaluate_model(model, dataset, batch_size=3, progress=False)
    assert metrics["mAP"] == direct["mAP"] and metrics["mIoU"] == direct["mIoU"]
    assert metrics["num_samples"] == 7 and metrics["task"] == "multiclass"
    assert set(metrics["no_label"]) >= {"AP", "AUC", "aIoU", "MSE"}
    assert "cut" not in metrics["skipped_classes"] and "lift" in metrics["skipped_classes"]
    assert not model.training

    baseline = _bn_model("multilabel", prototypes=False)
    assert "no_label" not in evaluate_model(baseline, dataset, progress=False)


def _fake_metrics(miou: float, no_label: bool) -> dict:
    per_class = {a: {"AP": 0.5, "AUC": 0.75, "aIoU": miou, "MSE": 0.0125} for a in AFFORDANCES}
    per_class["lift"] = {"AP": math.nan, "AUC": None, "aIoU": math.nan, "MSE": 0.0}
    out = {
        "per_class": per_class,
        "mIoU": miou,
        "mAP": 0.5,
        "mAUC": 0.75,
        "MSE_mean": 0.0118,
        "MSE_sum": 0.2125,
        "num_samples": 12,
        "skipped_classes": ["lift"],
    }
    if no_label:
        out["no_label"] = {"AP": 0.844, "AUC": 0.767, "aIoU": 0.552, "MSE": 0.181}
    return out


def test_format_table_single_model() -> None:
    text = format_table(_fake_metrics(0.186, no_label=True))
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("Affordances"))
    assert header.split()[1:] == ["mIoU", "mAP", "mAUC", "MSE"]
    rows = {line.split("  ")[0].strip(): line for line in lines}
    assert rows["Grasp"].split()[-4:] == ["18.6", "50.0", "75.0", "0.013"]
    assert rows["Wrap grasp"].split()[-4:] == ["18.6", "50.0", "75.0", "0.013"]
    assert rows["Lift"].split()[-4:] == ["-", "-", "-", "0.000"]
    assert rows["No Label"].split()[-4:] == ["55.2", "84.4", "76.7", "0.181"]
    assert rows["Average"].split()[-4:] == ["18.6", "50.0", "75.0", "0.012"]
    assert "Change" not in text and "val" in text and "0.212" in text  # the summed MSE footer
    order = [
        line.split("  ")[0].strip()
        for line in lines
        if line.split("  ")[0].strip() in rows and line[:1].isalpha()
    ]
    assert order.index("No Label") == order.index("Average") - 1
    assert "No Label" not in format_table(_fake_metrics(0.186, no_label=False))


def test_format_table_compare_has_the_signed_change_column() -> None:
    left, right = _fake_metrics(0.186, no_label=True), _fake_metrics(0.215, no_label=True)
    right["per_class"]["display"] = {**right["per_class"]["display"], "aIoU": 0.1464}
    text = format_table(left, right, names=("PointNet++", "Prototypical"))
    lines = text.splitlines()
    assert "PointNet++" in lines[0] and "Prototypical" in lines[0] and "Change in" in lines[0]
    assert lines[1].split()[-1] == "mIoU" and lines[1].split().count("mAP") == 2
    rows = {line.split("  ")[0].strip(): line.split() for line in lines}
    assert rows["Grasp"][-1] == "+2.90"
    assert rows["Display"][-1] == "-3.96"
    assert rows["Lift"][-1] == "-"  # skipped on both sides
    assert rows["Average"][-1] == "+2.90"
    assert len(rows["Grasp"]) == 1 + 4 + 4 + 1
    with pytest.raises(ValueError, match="two headings"):
        format_table(left, right, names=("only one",))


def test_annotated_points_carry_the_sample_scores_to_every_point(tmp_path: Path) -> None:
    path = _split(tmp_path / "val.h5", shapes=4, points=96)
    view = AnnotatedPoints(path, num_points=32, seed=0)
    sampled = ShapeDataset(path, num_points=32, seed=0)
    raw = ShapeDataset(path, normalize=False)
    item = view[1]
    assert item["points"].shape == (32, 3) and item["labels"].shape == (96, 18)
    assert torch.equal(item["points"], sampled[1]["points"])  # the model sees its own sample
    assert torch.equal(item["labels"], torch.as_tensor(raw.read_raw(1)["labels"]))
    # the oracle: for every file point, the nearest of the sampled points, by a plain loop
    pts = raw.read_raw(1)["points"].astype(np.float64)
    from xpoint.data.preprocess import resample_indices

    pick = resample_indices(96, 32, raw.read_raw(1)["points"], np.random.default_rng([0, 1]))
    expected = [int(np.argmin(((pts[pick] - p) ** 2).sum(-1))) for p in pts]
    assert item["nn_index"].tolist() == expected
    model = _bn_model()
    model.eval()
    small, _, _ = predict(model, sampled, batch_size=2, progress=False)
    full, targets, _ = predict(model, view, batch_size=3, progress=False)
    assert full.shape == (4, 96, 18) and targets.shape == (4, 96, 18)
    for s in range(4):
        nn = view[s]["nn_index"].numpy()
        np.testing.assert_allclose(full[s], small[s][nn], rtol=0, atol=1e-5)
    metrics = evaluate_model(model, view, progress=False)
    assert metrics["points_evaluated"] == "annotated" and metrics["num_points"] == 96
    view.close()


def test_both_averages_are_reported() -> None:
    from xpoint.metrics import with_no_label_averages

    metrics = _fake_metrics(0.186, no_label=True)
    out = with_no_label_averages(metrics, metrics["no_label"])
    # 17 defined affordances (lift is skipped) and No Label: the paper's 19-row mean
    assert out["mIoU_19"] == pytest.approx((17 * 0.186 + 0.552) / 18)
    assert out["mAP_19"] == pytest.approx((17 * 0.5 + 0.844) / 18)
    metrics.update(out)
    rows = {line.split("  ")[0].strip(): line for line in format_table(metrics).splitlines()}
    assert rows["Average (19 rows)"].split()[-4:-1] == [
        f"{100 * out['mIoU_19']:.1f}",
        f"{100 * out['mAP_19']:.1f}",
        f"{100 * out['mAUC_19']:.1f}",
    ]
    assert rows["Average"].split()[-4:] == ["18.6", "50.0", "75.0", "0.012"]


def test_evaluate_model_has_the_19_row_means_for_multiclass(tmp_path: Path) -> None:
    dataset = ShapeDataset(_split(tmp_path / "val.h5"))
    metrics = evaluate_model(_bn_model(), dataset, progress=False)
    rows = [v["aIoU"] for v in metrics["per_class"].values()] + [metrics["no_label"]["aIoU"]]
    assert metrics["mIoU_19"] == pytest.approx(np.nanmean(rows))
    assert metrics["points_evaluated"] == "model input"
    assert "mIoU_19" not in evaluate_model(_bn_model("multilabel"), dataset, progress=False)
