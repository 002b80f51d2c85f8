"""Prototype health: the definitions, against loops, and independent of how many shapes."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.utils.data import ConcatDataset

from xpoint.data.h5 import ShapeDataset
from xpoint.data.transforms import multiclass_targets
from xpoint.health import DEAD_SHARE, anchor_duplicate_clusters, prototype_health
from xpoint.models import build_model
from xpoint.testing import make_synthetic_split, tiny_config


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):
    data = make_synthetic_split(tmp_path_factory.mktemp("h"), n_train=4, n_val=6, num_points=96)
    cfg = tiny_config()
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    return model, ShapeDataset(data / "val.h5", num_points=64)


def test_dead_matches_a_loop_and_does_not_grow_with_the_shapes(setup) -> None:
    model, dataset = setup
    health = prototype_health(model, dataset, batch_size=4)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
    with torch.no_grad():
        act = model(batch["points"]).activations
    target = multiclass_targets(batch["labels"])
    winner = act.argmax(-1)
    cls = model.prototypes.prototype_class
    dead = []
    for j in range(len(cls)):
        points = int((target == cls[j]).sum())
        if points == 0:
            continue
        wins = int(((winner == j) & (target == cls[j])).sum())
        if wins / points < DEAD_SHARE:
            dead.append(j)
    assert health["dead"] == dead
    twice = prototype_health(model, ConcatDataset([dataset, dataset]), batch_size=4)
    assert twice["dead"] == health["dead"]  # a share, not a count
    assert health["counts"]["prototypes"] == len(cls)
    assert 0.0 <= health["purity"] <= 1.0


def test_flat_and_duplicates(setup) -> None:
    model, dataset = setup
    protos = model.prototypes
    saved = {k: v.clone() for k, v in protos.state_dict().items()}
    try:
        protos.set_mu_sigma(0, 1.0, 1.0)
        protos.set_anchor(1, protos.anchors[0].detach())  # 0 and 1 share class 0 (P_a = 2)
        health = prototype_health(model, dataset, batch_size=4)
        assert 0 in health["flat"]
        assert [0, 1] in health["duplicates"] and health["redundant"] >= 1
    finally:
        protos.load_state_dict(saved)


def test_anchor_clusters_merge_same_source_groups() -> None:
    anchors = torch.eye(4)
    cls = torch.tensor([0, 0, 1, 1])
    assert anchor_duplicate_clusters(anchors, cls) == []
    assert anchor_duplicate_clusters(anchors, cls, same_source=[[2, 3]]) == [[2, 3]]
    close = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0], [1, 0.01], [0, 1], [1, 0]]), dim=1
    )
    # 3 points the way 0 does but is another class: not a duplicate
    assert anchor_duplicate_clusters(close, cls) == [[0, 1]]


def test_health_needs_no_gradient_and_restores_mode(setup, tmp_path: Path) -> None:
    model, dataset = setup
    model.train()
    prototype_health(model, dataset)
    assert model.training
    model.eval()
