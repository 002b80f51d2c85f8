"""The shape test of familiarity: descriptors, calibration (against a slow oracle), the share
ramp, the record round trip, the lazy fallback for version-1 calibrations, hedging when a shape
fails. Fast: tiny untrained checkpoints, small clouds."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.checkpoint import load_model
from xpoint.explain import familiarity as F
from xpoint.explain import shape_familiarity as S
from xpoint.explain.explanation import explain_shape, explain_shapes
from xpoint.testing import make_tiny_checkpoint


@pytest.fixture(autouse=True)
def _cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XPOINT_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def pn2(tmp_path_factory: pytest.TempPathFactory):
    path = make_tiny_checkpoint(
        tmp_path_factory.mktemp("shape") / "pn2.pt", model={"backbone": "pointnet2_ssg"}
    )
    return load_model(path, "cpu")


def _shapes(s: int, n: int = 128, seed: int = 0) -> np.ndarray:
    """(s, n, 3) unit-sphere normalised boxes of random proportions (surface points)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(s):
        p = rng.uniform(-1, 1, (n, 3))
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
        p *= rng.uniform(0.3, 1.0, 3)
        p -= p.mean(0)
        out.append(p / np.linalg.norm(p, axis=1).max())
    return np.asarray(out, np.float32)


def test_capture_global_gives_pointnet2s_global_feature_and_nothing_elsewhere(pn2) -> None:
    model, _ = pn2
    x = torch.as_tensor(_shapes(3))
    with torch.inference_mode(), S.capture_global(model) as cap:
        model(x)
    assert cap["global"].shape[0] == 3 and cap["global"].ndim == 2
    with torch.inference_mode():
        model(x)  # the hook is gone
    with S.capture_global(torch.nn.Linear(2, 2)) as none:
        pass
    assert none == {}


def _oracle(cal: S.ShapeCalibration, desc: dict[str, torch.Tensor]) -> np.ndarray:
    """The statistic one shape and one bank row at a time."""
    out = []
    for i in range(len(next(iter(desc.values())))):
        per_block = []
        for b in cal.blocks:
            q = (desc[b][i].double() - cal.mean[b].double()) / cal.std[b].double()
            rows = (cal.bank[b].double() - cal.mean[b].double()) / cal.std[b].double()
            d = sorted(float(torch.linalg.norm(q - r)) for r in rows)
            per_block.append(d[cal.k - 1] / cal.scale[b])
        out.append(sum(per_block) / len(per_block))
    return np.asarray(out)


def test_calibration_matches_a_slow_oracle_and_its_quantile(pn2) -> None:
    model, _ = pn2
    shapes = _shapes(12)
    cal = S.calibrate_shapes(model, shapes, "test shapes", batch_size=5)
    assert cal.blocks == ["feature max", "global"] and cal.shapes == 12
    assert cal.groups.tolist() == list(range(12)) * (1 + S.YAW_COPIES)
    # held-out: each bank row against the rows of the other shapes
    inputs, groups = S.bank_inputs(shapes)
    desc = S.shape_descriptors(model, inputs)
    held = []
    for i in range(len(inputs)):
        others = [j for j in range(len(inputs)) if groups[j] != groups[i]]
        sub = copy.copy(cal)
        sub.bank = {b: v[others] for b, v in cal.bank.items()}
        held.append(_oracle(sub, {b: v[i : i + 1] for b, v in desc.items()})[0])
    assert cal.threshold == pytest.approx(np.quantile(held, 1 - S.SHAPE_QUANTILE), rel=1e-5)
    new = {b: v[:4] + 0.1 for b, v in desc.items()}
    np.testing.assert_allclose(cal.statistic(new), _oracle(cal, new), rtol=1e-5)
    assert np.allclose(cal.statistic({b: v[:3] for b, v in desc.items()}), 0.0, atol=1e-3)


def test_bank_inputs_turn_a_spread_subset_with_the_same_yaws() -> None:
    shapes = _shapes(10)
    full, full_groups = S.bank_inputs(shapes)
    part, groups = S.bank_inputs(shapes, turned=4)
    rows = S.turned_rows(10, 4)
    assert rows.tolist() == [0, 3, 6, 9] and S.turned_rows(10).tolist() == list(range(10))
    assert groups.tolist() == list(range(10)) + rows.tolist() * S.YAW_COPIES
    np.testing.assert_array_equal(part[:10], full[:10])
    for c in range(S.YAW_COPIES):  # a shape's turned copies do not depend on `turned`
        np.testing.assert_array_equal(
            part[10 + 4 * c : 14 + 4 * c], full[10 * (c + 1) : 10 * (c + 2)][rows]
        )
    assert full_groups.tolist() == list(range(10)) * (1 + S.YAW_COPIES)
    none, none_groups = S.bank_inputs(shapes, turned=0)
    assert none.shape == (10, 128, 3) and none_groups.tolist() == list(range(10))


def test_by_default_only_turned_shapes_of_a_large_bank_get_copies(pn2) -> None:
    model, _ = pn2
    n = S.TURNED_SHAPES + 88 if S.TURNED_SHAPES is not None else 600
    rng = np.random.default_rng(0)
    shapes = rng.normal(size=(n, 8, 3)).astype(np.float32)
    calls: list[int] = []

    def stub(_model, inputs: np.ndarray) -> dict[str, torch.Tensor]:
        calls.append(len(inputs))
        return {"feature max": torch.as_tensor(inputs.reshape(len(inputs), -1)[:, :6])}

    cal = S.calibrate_shapes(model, shapes, "x", describe=stub)
    rows = S.turned_rows(n, S.TURNED_SHAPES)
    assert cal.turned == len(rows) and calls == [n, len(rows) * S.YAW_COPIES]
    assert cal.groups.tolist() == list(range(n)) + rows.tolist() * S.YAW_COPIES
    assert cal.to_record()["turned"] == len(rows)


def _counting(calls: list[int]):
    def describe(model, inputs: np.ndarray) -> dict[str, torch.Tensor]:
        calls.append(len(inputs))
        return S.shape_descriptors(model, inputs, batch_size=5)

    return describe


def test_kept_descriptors_give_the_calibration_of_running_the_model(pn2) -> None:
    """Descriptors of the shapes as they are from another forward pass (other batches: the same
    up to float rounding): only the turned copies run, and the calibration is the same up to
    that rounding; kept blocks that are not the model's make it run everything."""
    model, _ = pn2
    shapes = _shapes(12)
    plain = S.calibrate_shapes(model, shapes, "x", batch_size=5, turned=6)
    assert plain.turned == 6 and plain.groups.numel() == 12 + 6 * S.YAW_COPIES
    kept = S.shape_descriptors(model, shapes, batch_size=3)
    calls: list[int] = []
    cal = S.calibrate_shapes(
        model, shapes, "x", batch_size=5, turned=6, kept=kept, describe=_counting(calls)
    )
    assert calls == [6 * S.YAW_COPIES]  # only the turned copies ran through the model
    assert cal.turned == 6 and torch.equal(cal.groups, plain.groups)
    assert cal.blocks == plain.blocks == ["feature max", "global"]
    for b in cal.blocks:
        torch.testing.assert_close(cal.bank[b], plain.bank[b], rtol=1e-4, atol=1e-5)
        assert cal.scale[b] == pytest.approx(plain.scale[b], rel=1e-4)
    assert cal.threshold == pytest.approx(plain.threshold, rel=1e-4)
    np.testing.assert_allclose(cal.held_out, plain.held_out, rtol=1e-4)
    calls.clear()
    other = S.calibrate_shapes(
        model, shapes, "x", turned=6, kept={"feature max": kept["feature max"]},
        describe=_counting(calls),
    )  # fmt: skip
    assert calls == [6 * S.YAW_COPIES, 12] and other.blocks == ["feature max", "global"]
    with pytest.raises(ValueError, match="one row per shape"):
        S.calibrate_shapes(model, shapes, "x", kept={b: v[:5] for b, v in kept.items()})


def test_share_ramps_from_ramp_start_to_the_threshold() -> None:
    cal = S.ShapeCalibration({}, {}, {}, {}, torch.zeros(0), threshold=2.0, shapes=0, source="")
    stat = np.array([0.0, 1.6, 1.8, 1.99, 2.0, 9.0])
    np.testing.assert_allclose(cal.share(stat), [0.0, 0.0, 0.5, 0.975, 1.0, 1.0])


def test_unfamiliar_by_share_takes_the_largest_keys_first() -> None:
    key = np.array([[0.1, 0.9, 0.5, 0.7], [1.0, 2.0, 3.0, 4.0]])
    got = S.unfamiliar_by_share(np.array([0.5, 0.0]), key)
    np.testing.assert_array_equal(got, [[False, True, False, True], [False] * 4])
    assert S.unfamiliar_by_share(np.array([1.0, 0.01]), key).sum(1).tolist() == [4, 1]


def test_record_round_trip_loads_weights_only(pn2, tmp_path: Path) -> None:
    model, _ = pn2
    cal = S.calibrate_shapes(model, _shapes(4), "x")
    torch.save(cal.to_record(), tmp_path / "r.pt")
    back = S.ShapeCalibration.from_record(torch.load(tmp_path / "r.pt", weights_only=True))
    assert back.blocks == cal.blocks and back.threshold == cal.threshold
    assert back.turned == cal.turned == 4
    old = {k: v for k, v in cal.to_record().items() if k != "turned"}  # recorded before it
    assert S.ShapeCalibration.from_record(old).turned is None
    desc = S.shape_descriptors(model, _shapes(2, seed=5))
    np.testing.assert_allclose(back.statistic(desc), cal.statistic(desc), rtol=2e-3, atol=1e-3)
    exact = S.ShapeCalibration.from_record(cal.to_record(exact=True))
    np.testing.assert_array_equal(exact.statistic(desc), cal.statistic(desc))


def _projected(pn2, tmp_path: Path):
    """The tiny PointNet++ model projected onto 10 small shapes: (model, ckpt)."""
    from xpoint.checkpoint import write_checkpoint_dict
    from xpoint.explain.projection import apply_projection, project_prototypes

    model, ckpt = pn2
    model = copy.deepcopy(model)
    rng = np.random.default_rng(0)
    data = [
        {
            "points": torch.as_tensor(p),
            "labels": torch.as_tensor((rng.random((128, 18)) > 0.9).astype(np.float32)),
            "shape_id": f"s{i}",
            "category": "Mug",
        }
        for i, p in enumerate(_shapes(10))
    ]
    result = project_prototypes(model, data, batch_size=4, progress=False, refit="keep")
    path = write_checkpoint_dict(tmp_path / "proj.pt", apply_projection(ckpt, result))
    return load_model(path, "cpu"), result


def test_projection_stores_version_2_and_explanations_state_the_shape_test(
    pn2, tmp_path: Path
) -> None:
    (model, ckpt), result = _projected(pn2, tmp_path)
    stored = result.record["familiarity_calibration"]
    assert stored["version"] == F.CALIBRATION_VERSION == 2
    assert stored["shape"]["shapes"] == 10
    assert stored["shape"]["blocks"] == ["feature max", "global"]
    e = explain_shape(model, ckpt, _shapes(1, seed=9)[0].astype(np.float64), min_fraction=0.0)
    fam = e.data["familiarity"]
    assert fam["shape"]["threshold"] == pytest.approx(stored["shape"]["threshold"])
    assert fam["shape_threshold"] == pytest.approx(stored["shape"]["threshold"])
    assert set(fam["shape"]) >= {"statistic", "threshold", "ramp_start", "share", "failed"}
    assert "shape test" in fam["measure"] and "shape" in fam["failed_points"]
    assert fam["calibration"]["shape"]["bank_shapes"] == 20


def test_a_failing_shape_is_all_unfamiliar_and_hedged(pn2, tmp_path: Path) -> None:
    (model, ckpt), _ = _projected(pn2, tmp_path)
    ckpt = copy.deepcopy(dict(ckpt))
    rec = ckpt["projection"]["familiarity_calibration"]["shape"]
    rec["threshold"] = 1e-9  # every shape fails the shape test
    e = explain_shape(model, ckpt, _shapes(1, seed=3)[0].astype(np.float64), min_fraction=0.0)
    fam = e.familiarity
    assert fam.shape is not None and fam.shape["failed"] and fam.shape["share"] == 1.0
    assert fam.unfamiliar_fraction == 1.0 and fam.mostly_unfamiliar
    assert fam.failed_points["shape"] == fam.unfamiliar_points
    assert all(a.sentence.startswith("xpoint has no training case") for a in e.affordances)
    assert "treat the predictions as guesses" in e.summary
    assert "unlike every training shape (shape statistic" in e.summary


def test_a_version_1_calibration_gets_the_shape_test_lazily(pn2, tmp_path: Path) -> None:
    (model, ckpt), _ = _projected(pn2, tmp_path)
    ckpt = copy.deepcopy(dict(ckpt))
    stored = ckpt["projection"]["familiarity_calibration"]
    del stored["shape"], stored["version"]
    cal = F.calibration_for(model, ckpt)
    assert cal is not None and cal.shape is not None
    assert cal.shape.source == "training shapes recorded by the projection"
    recorded, _ = F.recorded_training_shapes(ckpt, S.MAX_SHAPE_BANK)
    assert cal.shape.shapes == len(recorded) >= 2
    again = F.calibration_for(model, ckpt)  # cached: the same object
    assert again is not None and again.shape is cal.shape
    (e,) = explain_shapes(model, ckpt, [_shapes(1, seed=4)[0].astype(np.float64)])
    assert e.familiarity.shape is not None
    assert math.isfinite(e.familiarity.shape["statistic"])


def test_a_capture_sees_only_its_own_threads_passes(pn2) -> None:
    """A projection runs the model on two threads at once (`projection._Beside`): a capture
    opened on one records none of the other's passes."""
    import threading

    model, _ = pn2
    x = torch.as_tensor(_shapes(3), dtype=torch.float32)

    def elsewhere() -> None:
        with torch.inference_mode():
            model(x)

    with S.capture_global(model) as cap:
        thread = threading.Thread(target=elsewhere)
        thread.start()
        thread.join()
        assert "global" not in cap  # the other thread's pass was not recorded
        with torch.inference_mode():
            model(x[:2])
        assert cap["global"].shape[0] == 2  # this thread's pass was
