"""`audit_model` end to end: a hand-built model with known answers, constructed duplicates and
dead prototypes on the real model, batch independence, and issue 5 section 3 (a corrupted
prototype's purity drops on a trained tiny model)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import nn

from xpoint.affordances import CLASS_NAMES
from xpoint.explain.audit import TABLE_COLUMNS, AuditThresholds, audit_model


class _Out(NamedTuple):
    logits: torch.Tensor
    activations: torch.Tensor | None


class _Prototypes(nn.Module):
    def __init__(
        self, anchors: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, owners: torch.Tensor
    ) -> None:
        super().__init__()
        self.anchors, self.mu, self.sigma = anchors, mu, sigma
        self.register_buffer("prototype_class", owners)


class _Head(nn.Module):
    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias)


class LineModel(nn.Module):
    """A multi-class model whose activations are known functions of each point's x:

    0 grasp:    exp(5 x)                     -> support at the largest x (all grasp)
    1 grasp:    3 exp(-1000 x^2)             -> support around x = 0 (half grasp)
    2 no_label: exp(-5 x)                    -> support at the smallest x (all No Label)
    3 contain:  1e-4, a copy of 0's anchor   -> never wins, duplicate of 0; no contain in the
                                                 data, so not called dead (win share NaN)
    4 grasp:    exp(-1e6 (x - 1)^2)          -> fires on the single point x = 1 (the paper's
                                                 "cut" case), zero elsewhere
    """

    task = "multiclass"
    class_names = CLASS_NAMES

    def __init__(self) -> None:
        super().__init__()
        anchors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0], [0.6, 0.8, 0]])
        mu = torch.tensor([0.95, 0.5, 0.95, 0.95, 0.95])
        sigma = torch.tensor([0.1, 0.1, 0.1, 0.1, 0.1])
        self.prototypes = _Prototypes(anchors, mu, sigma, torch.tensor([0, 0, 18, 1, 0]))
        weight = torch.zeros(19, 5)
        weight[0, 0], weight[0, 1], weight[18, 2], weight[1, 3] = 2.0, 2.0, 2.0, 1.0
        weight[0, 4] = 2.0
        self.head = _Head(weight, torch.zeros(19))

    def forward(self, xyz: torch.Tensor) -> _Out:
        x = xyz[..., 0]
        act = torch.stack(
            [
                torch.exp(5 * x),
                3 * torch.exp(-1000 * x * x),
                torch.exp(-5 * x),
                torch.full_like(x, 1e-4),
                torch.exp(-1e6 * (x - 1) ** 2),
            ],
            dim=-1,
        )
        return _Out(act @ self.head.weight.T + self.head.bias, act)

    def affordance_probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        return logits.softmax(-1)[..., :18]


def line_shapes(count: int = 6, n: int = 200, seed: int = 0) -> list[dict]:
    """Shapes whose x is linspace(-1, 1, n) in a shuffled order, z = 0; grasp where x > 0."""
    rng = np.random.default_rng(seed)
    shapes = []
    for i in range(count):
        x = np.linspace(-1, 1, n)[rng.permutation(n)]
        pts = np.stack([x, rng.uniform(-0.5, 0.5, n), np.zeros(n)], -1).astype(np.float32)
        labels = np.zeros((n, 18), np.float32)
        labels[:, 0] = (x > 0).astype(np.float32)
        part = np.where(x > 0, 1, 2)
        shapes.append(
            {
                "points": torch.as_tensor(pts),
                "labels": torch.as_tensor(labels),
                "part_id": torch.as_tensor(part),
                "index": i,
                "shape_id": f"line_{i}",
                "category": "Line",
            }
        )
    return shapes


@pytest.fixture(scope="module")
def line_audit():
    return audit_model(
        LineModel(),
        line_shapes(),
        top_k=4,
        batch_size=4,
        faithfulness_shapes=3,
        thresholds=AuditThresholds(min_purity=0.5, max_dead=0, max_duplicates=1),
    )


def test_table_has_the_documented_columns(line_audit) -> None:
    table = line_audit.table
    assert list(table.columns) == list(TABLE_COLUMNS)
    assert {"prototype", "affordance", "purity"} <= set(table.columns)
    assert table["prototype"].tolist() == [0, 1, 2, 3, 4]
    assert table["affordance"].tolist() == ["grasp", "grasp", "no_label", "contain", "grasp"]


def test_purity_of_known_supports(line_audit) -> None:
    t = line_audit.table
    assert t.loc[0, "purity"] == 1.0 and t.loc[0, "best_affordance"] == "grasp"
    assert t.loc[1, "purity"] == 0.5  # k = 10: the 5 nearest points on each side of x = 0
    assert t.loc[2, "purity"] == 1.0 and t.loc[2, "best_affordance"] == "no_label"
    assert math.isnan(t.loc[3, "purity"])  # the data has no contain point: undefined
    assert t.loc[3, "best_affordance"] != "contain" and not t.loc[3, "label_aligned"]
    assert t.loc[0, "part_purity"] == 1.0 and t.loc[1, "part_purity"] == 0.5
    assert t.loc[0, "top_shapes"] == 4


def test_consistency_dead_duplicates_and_kinds(line_audit) -> None:
    t = line_audit.table
    assert t.loc[0, "consistency"] == 1.0 and t.loc[0, "consistent"]
    assert t.loc[1, "consistency"] == 1.0  # half in counts: the indicator needs >= 1/2
    assert math.isnan(t.loc[3, "consistency"])  # no shape has contain
    assert t["dead"].tolist() == [False, False, False, False, True]
    assert t.loc[3, "wins"] == 0 and math.isnan(t.loc[3, "win_share"])
    assert t.loc[4, "win_share"] < 0.01 and t["wins"].sum() == 6 * 200
    assert t["duplicate_of"].tolist() == [-1, -1, -1, 0, -1]
    assert t["kind"].tolist() == ["cap", "ring", "cap", "cap", "cap"]
    s = line_audit.summary
    assert s["counts"]["dead"] == 1 and s["counts"]["redundant"] == 1
    assert s["duplicates"]["clusters"] == [[0, 3]]


def test_a_prototype_that_fires_on_one_point_is_flagged(line_audit) -> None:
    t = line_audit.table
    assert t.loc[4, "effective_support"] == pytest.approx(1.0)
    assert t["few_points"].tolist() == [False, False, False, False, True]
    assert t.loc[0, "effective_support"] > 10
    assert line_audit.summary["counts"]["few_points"] == 1


def test_stability_is_exact_under_resampling_for_a_pointwise_model(line_audit) -> None:
    t = line_audit.table
    # activations depend on each point's x only, so a subset keeps the ranking exactly
    assert t.loc[[0, 1, 2], "stability_resample"].tolist() == [1.0, 1.0, 1.0]
    # rotation about y scales x by cos(10 deg) (z = 0): the order of x is kept
    assert t.loc[[0, 2], "stability_rotation"].tolist() == [1.0, 1.0]
    assert 0.0 < t.loc[0, "stability_jitter"] <= 1.0
    assert t.loc[0, "indicator_stability_jitter"] == 1.0


def test_specificity_and_suppression(line_audit) -> None:
    t = line_audit.table
    assert t["specificity"].tolist() == [1.0] * 5
    assert t["weight_argmax_ok"].tolist() == [True] * 5
    # prototype 0 carries grasp on the right half: zeroing it hurts grasp
    assert t.loc[0, "suppression_drop_class_aIoU"] > 0
    assert t.loc[3, "suppression_drop_mIoU"] == pytest.approx(0.0, abs=1e-6)
    assert math.isnan(t.loc[2, "suppression_drop_class_aIoU"])  # No Label has no aIoU row


def test_faithfulness_and_thresholds_in_the_summary(line_audit) -> None:
    s = line_audit.summary
    faith = s["faithfulness"]
    assert faith["overall"]["pairs"] == 3  # grasp predicted on each of the 3 shapes
    assert set(faith["per_affordance"]) == {"grasp"}
    assert len(faith["overall"]["deletion"]["evidence"]) == 10
    assert faith["overall"]["deletion"]["area"] > 0  # evidence follows the probability
    checks = {t["name"]: t for t in s["thresholds"]}
    purity4 = line_audit.table.loc[4, "purity"]  # its support beyond the one point is arbitrary
    assert checks["min_purity"]["passed"]  # contain's purity is undefined: left out
    assert checks["min_purity"]["value"] == pytest.approx((2.5 + purity4) / 4)
    assert not checks["max_dead"]["passed"] and checks["max_duplicates"]["passed"]
    assert not line_audit.passed
    assert s["options"]["support_size"] == 10 and s["data"]["shapes"] == 6


def test_results_do_not_depend_on_the_batch_size(line_audit) -> None:
    other = audit_model(
        LineModel(),
        line_shapes(),
        top_k=4,
        batch_size=1,
        faithfulness_shapes=3,
        thresholds=AuditThresholds(min_purity=0.5, max_dead=0, max_duplicates=1),
    )
    a = line_audit.table.drop(columns=[])
    b = other.table
    for col in TABLE_COLUMNS:
        x, y = a[col].tolist(), b[col].tolist()
        assert [str(v) for v in x] == [str(v) for v in y], col
    assert other.summary["faithfulness"] == line_audit.summary["faithfulness"]


def test_writes_csv_and_json(line_audit, tmp_path: Path) -> None:
    import pandas as pd

    line_audit.write_csv(tmp_path / "audit.csv")
    line_audit.write_json(tmp_path / "audit.json")
    csv = pd.read_csv(tmp_path / "audit.csv")
    np.testing.assert_array_equal(csv["purity"].to_numpy(), line_audit.table["purity"].to_numpy())
    assert list(csv.columns) == list(TABLE_COLUMNS)
    doc = json.loads((tmp_path / "audit.json").read_text())
    assert doc["schema"] == "xpoint.audit" and len(doc["prototypes"]) == 5
    assert doc["prototypes"][3]["consistency"] is None  # NaN -> null, valid JSON


def test_disabled_parts_are_absent() -> None:
    res = audit_model(
        LineModel(), line_shapes(2), stability=False, faithfulness=False, suppression=False
    )
    assert res.summary["faithfulness"] is None and res.summary["suppression"] is None
    assert res.table["stability_jitter"].isna().all()
    assert res.summary["thresholds"] == [] and res.passed


def test_refuses_a_model_without_prototypes_and_unlabelled_data() -> None:
    from xpoint.errors import DataError, UsageError

    model = LineModel()
    model.prototypes = None
    with pytest.raises(UsageError, match="no prototypes"):
        audit_model(model, line_shapes(1))
    shapes = line_shapes(1)
    shapes[0]["labels"] = None
    with pytest.raises(DataError, match="labels"):
        audit_model(LineModel(), shapes)


# --- the real model --------------------------------------------------------------------------


def _tiny_model(task: str = "multiclass", seed: int = 0):
    from xpoint.models import build_model
    from xpoint.testing import tiny_config

    torch.manual_seed(seed)
    return build_model(tiny_config(task).model)


def test_constructed_duplicates_on_the_real_model() -> None:
    model = _tiny_model()
    protos = model.prototypes
    with torch.no_grad():
        protos.set_anchor(5, protos.anchors[2].clone())
        protos.set_mu_sigma(5, float(protos.mu[2]), float(protos.sigma[2]))
        protos.set_anchor(7, protos.anchors[2].clone())
        protos.set_mu_sigma(7, float(protos.mu[2]) - 0.3, float(protos.sigma[2]))  # other ring
    res = audit_model(
        model,
        line_shapes(2, n=128),
        stability=False,
        faithfulness=False,
        suppression=False,
        ckpt={
            "projection": {
                "prototypes": [
                    {"prototype": 10, "shape_id": "a", "point_index": 3},
                    {"prototype": 11, "shape_id": "a", "point_index": 3},
                ]
            }
        },
    )
    dup = res.table["duplicate_of"].tolist()
    assert dup[5] == 2 and dup[7] == -1 and dup[11] == 10
    assert [2, 5] in res.summary["duplicates"]["anchor_pairs"]
    assert res.summary["duplicates"]["source_pairs"] == [[10, 11]]


def test_dead_prototype_on_the_real_model() -> None:
    model = _tiny_model("multilabel")
    protos = model.prototypes
    # a prototype whose density sits at cosine -1 (mu = -1) with a tiny sigma never wins
    protos.set_mu_sigma(4, -1.0, protos.sigma_min + 1e-3)
    with torch.no_grad():  # assigned to grasp, the class the line shapes have
        model.head.weight[:, 4] = 0.0
        model.head.weight[0, 4] = 1.0
    res = audit_model(
        model, line_shapes(3, n=128), stability=False, faithfulness=False, suppression=False
    )
    assert res.table.loc[4, "affordance"] == "grasp"
    assert res.table.loc[4, "dead"] and res.table.loc[4, "wins"] == 0
    assert res.table.loc[4, "win_share"] == 0.0
    assert res.table["wins"].sum() == 3 * 128
    assert res.table["shared"].all()  # multilabel: shared prototypes, class = weight argmax


@pytest.mark.slow
def test_corrupted_prototype_loses_purity_on_a_trained_tiny_model(tmp_path: Path) -> None:
    """Issue 5 section 3: train a tiny model on synthetic shapes (mugs and tables, 6 epochs,
    about 15 s), move its purest prototype's anchor onto the feature of a point of another
    affordance, and that prototype's purity drops."""
    from xpoint.checkpoint import load_model
    from xpoint.data.h5 import ShapeDataset
    from xpoint.testing import make_synthetic_split, tiny_config
    from xpoint.train import train

    torch.manual_seed(0)
    data = make_synthetic_split(
        tmp_path, n_train=16, n_val=8, num_points=128, seed=0, categories=["Mug", "Table"]
    )
    cfg = tiny_config(train={"epochs": 6})
    summary = train(cfg, data, tmp_path / "run", device="cpu", progress=False)
    model, _ = load_model(summary["checkpoints"]["best"], device="cpu")
    dataset = ShapeDataset(data / "train.h5", num_points=128)
    kw = {"top_k": 5, "stability": False, "faithfulness": False, "suppression": False}
    before = audit_model(model, dataset, **kw).table
    # the prototype to corrupt: the purest affordance prototype; the target: the point of another
    # affordance (not No Label) in the training shapes least like its anchor (the first such
    # point found could sit beside its own affordance, where the numerics of a CPU decide)
    candidates = before[before["affordance"] != "no_label"].sort_values("purity", ascending=False)
    j = int(candidates.iloc[0]["prototype"])
    own = int(candidates.iloc[0]["class"])
    anchor = torch.nn.functional.normalize(model.prototypes.anchors[j].detach(), dim=0)
    target, best = None, float("inf")
    for i in range(len(dataset)):
        sample = dataset[i]
        lab = sample["labels"].numpy()
        others = np.nonzero((lab.max(1) >= 0.5) & (lab.argmax(1) != own))[0]
        if others.size:
            with torch.no_grad():
                feats = model(sample["points"][None]).features[0][torch.as_tensor(others)]
            cos = torch.nn.functional.normalize(feats, dim=1) @ anchor
            if float(cos.min()) < best:
                best, target = float(cos.min()), feats[int(cos.argmin())]
    assert target is not None
    model.prototypes.set_anchor(j, target)
    model.prototypes.set_mu_sigma(j, 0.99, model.prototypes.sigma_min + 0.02)
    after = audit_model(model, dataset, **kw).table
    assert before.loc[j, "purity"] > 0.5  # the trained prototype looks at its own affordance
    assert after.loc[j, "purity"] < before.loc[j, "purity"] - 0.3
    assert after.loc[j, "best_affordance"] != before.loc[j, "affordance"]
    others = before.index != j  # the other prototypes are untouched
    np.testing.assert_array_equal(
        after.loc[others, "purity"].to_numpy(), before.loc[others, "purity"].to_numpy()
    )
