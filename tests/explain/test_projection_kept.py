"""`project_prototypes` with kept features (one pass through the backbone) gives exactly the
results of running the model in every pass, for every refit and without the push."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from xpoint.checkpoint import load_model
from xpoint.data.h5 import ShapeDataset
from xpoint.explain import shape_familiarity as S
from xpoint.explain.projection import project_prototypes
from xpoint.models import build_model
from xpoint.models.kept_features import KeptFeatures
from xpoint.models.push import _batches
from xpoint.testing import make_tiny_checkpoint, tiny_config, toy_split


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return toy_split(tmp_path_factory.mktemp("kept") / "train.h5", shapes=10, seed=1)


def _model(task: str = "multiclass", dtype: torch.dtype = torch.float32) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(tiny_config(task).model).to(dtype).eval()


def _same(a: Any, b: Any, where: str = "") -> None:
    """Exactly equal (tensors bit for bit), apart from the record's creation time."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for key in a:
            if key != "created":
                _same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"  # NaN == NaN


@pytest.mark.parametrize(
    "task,options",
    [
        ("multiclass", {}),
        ("multiclass", {"refit": "match"}),
        ("multilabel", {"refit": "owned"}),
        ("multiclass", {"refit": "keep"}),
        ("multiclass", {"push": False}),
    ],
)
def test_kept_features_give_the_same_projection(split: Path, task: str, options: dict) -> None:
    results = []
    for max_kept in (0, 1 << 30):
        model = _model(task)
        calls: list[int] = []
        model.backbone.register_forward_hook(lambda *_, seen=calls: seen.append(1))
        result = project_prototypes(
            model, ShapeDataset(split), top_k=3, batch_size=4, progress=False,
            max_kept_bytes=max_kept, **options,
        )  # fmt: skip
        results.append((result, len(calls)))
    (plain, plain_calls), (kept, kept_calls) = results
    _same(kept.record, plain.record)
    _same(kept.state_dict, plain.state_dict)
    for name in ("top_shape", "top_point", "top_activation"):
        assert torch.equal(getattr(kept, name), getattr(plain, name))
    assert kept.passes == plain.passes
    batches = 3  # 10 shapes in batches of 4 (the familiarity calibration's own forward
    # passes, on a spread of the set, come on top in both runs)
    assert plain_calls - kept_calls == batches * (len(plain.passes) - 1)  # first pass only


def test_replay_equals_the_model_and_a_set_too_large_is_not_kept(split: Path) -> None:
    model = _model(dtype=torch.float64)
    kept = KeptFeatures(ShapeDataset(split))
    first = list(_batches(model, kept, 4, "cpu", "first", False))
    with torch.no_grad():
        model.prototypes.sigma.mul_(0.5)  # the prototypes change between passes, not the backbone
    second = list(_batches(model, kept, 4, "cpu", "second", False))
    plain = list(_batches(model, ShapeDataset(split), 4, "cpu", "plain", False))
    assert (kept.forward_passes, kept.replays) == (1, 1)
    assert len(first) == len(second) == len(plain)
    for (i, labels, out), (pi, plabels, pout) in zip(second, plain):
        assert torch.equal(i, pi) and torch.equal(labels, plabels)
        for t, pt in zip(out, pout):
            assert torch.equal(t, pt)
    other_batch = list(_batches(model, kept, 3, "cpu", "other", False))
    assert kept.forward_passes == 2 and len(other_batch) == 4
    small = KeptFeatures(ShapeDataset(split), max_bytes=1000)
    for _ in range(2):
        list(_batches(model, small, 4, "cpu", "small", False))
    assert (small.forward_passes, small.replays, small.kept) == (2, 0, None)


def test_the_calibration_takes_the_kept_features_of_same_size_batches(tmp_path: Path) -> None:
    """16 shapes in batches of 4: the point calibration's chunks (4 shapes each) all come from
    kept batches of 4, so the backbone runs in the first pass only (and for the shape test),
    and the record (calibration included) is the one of running the model for every chunk."""
    data = toy_split(tmp_path / "sixteen.h5", shapes=16, seed=2)
    results = []
    for max_kept in (0, 1 << 30):
        model = _model()
        calls: list[int] = []
        model.backbone.register_forward_hook(lambda *_, seen=calls: seen.append(1))
        result = project_prototypes(
            model, ShapeDataset(data), top_k=3, batch_size=4, progress=False,
            max_kept_bytes=max_kept,
        )  # fmt: skip
        results.append((result, len(calls)))
    (plain, plain_calls), (kept, kept_calls) = results
    _same(kept.record, plain.record)
    assert kept.record["familiarity_calibration"]["shapes"] == 8
    # the shape test runs the backbone on the turned copies only (chunks of 4): the first pass
    # kept the shapes' descriptors (whatever max_kept_bytes)
    turned = len(S.turned_rows(16, S.TURNED_SHAPES)) * S.YAW_COPIES
    shape_calls = -(-turned // 4)
    assert kept.record["familiarity_calibration"]["shape"]["shapes"] == 16
    assert kept.record["familiarity_calibration"]["shape"]["turned"] == turned // S.YAW_COPIES
    assert kept_calls == 4 + shape_calls  # the first pass; plain: 3 passes + 4 point chunks
    assert plain_calls == 4 * len(plain.passes) + 4 + shape_calls


def test_features_of_only_from_batches_of_the_asked_size(split: Path) -> None:
    model = _model()
    kept = KeptFeatures(ShapeDataset(split))
    assert kept.features_of([0, 1]) is None  # nothing kept yet
    first = list(_batches(model, kept, 4, "cpu", "first", False))  # batches 4, 4, 2
    got = kept.features_of([5, 1, 2, 7])
    assert got is not None
    assert torch.equal(got[0], first[1][2].features[1]) and torch.equal(
        got[1], first[0][2].features[1]
    )
    assert kept.features_of([8, 9]) is not None  # the last batch had 2 shapes
    assert kept.features_of([0, 9]) is None and kept.features_of([0, 1, 2]) is None


@pytest.mark.parametrize("backbone", ["pointnet2_ssg", "pointnet2_msg", "dgcnn", "ptv3"])
def test_a_shape_gets_the_same_features_in_any_batch_of_the_same_size(backbone: str) -> None:
    """What `KeptFeatures.features_of` relies on: the same bits for a shape whatever the other
    shapes of a batch of that size, and wherever it sits in it (not so across batch sizes), with
    one intra-op thread. (With two threads it holds only up to float rounding on this machine:
    the three point-based backbones differ by 1.5e-8 at most, so the test pins one thread
    rather than depend on the thread count earlier tests left.)"""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _same_features_in_any_batch(backbone)
    finally:
        torch.set_num_threads(threads)


def _same_features_in_any_batch(backbone: str) -> None:
    torch.manual_seed(0)
    model = build_model(tiny_config(model={"backbone": backbone}).model).eval()
    x = torch.rand(12, 128, 3) * 2 - 1
    with torch.inference_mode():
        a = model(x[:6]).features
        b = model(torch.cat([x[8:12], x[2:4]])).features
    assert torch.equal(a[2:4], b[4:6])


def test_partial_replays_equal_the_model_and_cosines_follow_the_anchors(split: Path) -> None:
    """A "cosine" replay gives the model's cosines; a later "prototypes" replay reuses them
    while the anchors stay (mu, sigma may change), and computes them again once they move."""
    model = _model()
    kept = KeptFeatures(ShapeDataset(split))
    list(_batches(model, kept, 4, "cpu", "first", False))
    cos = list(_batches(model, kept, 4, "cpu", "refit", False, outputs="cosine"))
    assert kept._cosine is not None and all(o.log_density is None for _, _, o in cos)
    with torch.no_grad():
        model.prototypes.sigma_param.add_(0.3)  # a refit: the anchors stay
    after = list(_batches(model, kept, 4, "cpu", "after", False, outputs="prototypes"))
    plain = list(_batches(model, ShapeDataset(split), 4, "cpu", "plain", False))
    for (_, _, c), (_, _, o), (_, _, p) in zip(cos, after, plain):
        assert o.cosine is c.cosine  # reused, not computed again
        assert o.logits is None
        for name in ("cosine", "log_density", "activations", "features"):
            assert torch.equal(getattr(o, name), getattr(p, name)), name
    with torch.no_grad():
        model.prototypes.set_anchor(0, torch.ones(model.prototypes.dim))
    moved = list(_batches(model, kept, 4, "cpu", "moved", False, outputs="prototypes"))
    plain = list(_batches(model, ShapeDataset(split), 4, "cpu", "plain", False))
    for (_, _, o), (_, _, p), (_, _, c) in zip(moved, plain, cos):
        assert torch.equal(o.cosine, p.cosine) and not torch.equal(o.cosine, c.cosine)
    tight = KeptFeatures(ShapeDataset(split), max_bytes=1 << 30)
    list(_batches(model, tight, 4, "cpu", "first", False))
    tight.max_bytes = sum(t.numel() * t.element_size() for b in tight.kept for t in b)
    list(_batches(model, tight, 4, "cpu", "refit", False, outputs="cosine"))
    assert tight._cosine is None  # the cosines would not fit beside the features


def test_the_first_pass_keeps_the_shape_descriptors_and_the_shape_test_takes_them(
    split: Path,
) -> None:
    """`watch_descriptors` in the first pass: each shape's descriptors as a forward pass of its
    batch gives them (kept whatever max_bytes, not captured again); the shape test calibrated on
    them runs the model on the turned copies only and equals, bit for bit (the same batches),
    the calibration that runs it on everything (as under torchrun, where no rank holds all)."""
    torch.manual_seed(0)
    model = build_model(tiny_config(model={"backbone": "pointnet2_ssg"}).model).eval()
    points = torch.stack([ShapeDataset(split)[i]["points"] for i in range(10)]).float()
    assert KeptFeatures(ShapeDataset(split)).descriptors_of([0]) is None  # no watch
    kept = KeptFeatures(ShapeDataset(split), max_bytes=0, watch=S.watch_descriptors)
    assert kept.descriptors_of([0]) is None  # nothing yet
    for _ in range(2):  # not kept: the model runs in both passes, the descriptors come once
        list(_batches(model, kept, 4, "cpu", "pass", False))
    assert kept.kept is None and kept.forward_passes == 2
    assert not model.backbone.sa3._forward_hooks  # the watch is gone
    got = kept.descriptors_of([5, 1])
    assert got is not None and sorted(got) == ["feature max", "global"]
    for row, (lo, at) in enumerate([(4, 1), (0, 1)]):  # in the batches 0-3 and 4-7
        want = S.shape_descriptors(model, points[lo : lo + 4].numpy(), batch_size=4)
        for b in got:
            assert torch.equal(got[b][row], want[b][at]), b
    assert kept.descriptors_of([0, 10]) is None and kept.descriptors_of([]) is None

    calls: list[int] = []
    model.backbone.register_forward_hook(lambda *_, seen=calls: seen.append(1))
    cal = S.calibrate_shapes_on_dataset(model, kept, batch_size=4)
    turned = len(S.turned_rows(10, S.TURNED_SHAPES)) * S.YAW_COPIES
    assert cal is not None and len(calls) == -(-turned // 4)
    plain = S.calibrate_shapes_on_dataset(model, ShapeDataset(split), batch_size=4)
    assert plain is not None and len(calls) == 2 * -(-turned // 4) + -(-10 // 4)
    assert cal.blocks == plain.blocks and torch.equal(cal.groups, plain.groups)
    for b in cal.blocks:
        assert torch.equal(cal.bank[b], plain.bank[b]) and cal.scale[b] == plain.scale[b]
    assert cal.threshold == plain.threshold and cal.held_out == plain.held_out


def test_turned_copies_run_in_the_first_pass_give_the_same_projection(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The shape test's copies run while the first pass waits for its reader
    (`TurnedCopies`): the same record as running them in the calibration, and the
    calibration reads no shape again."""
    import xpoint.explain.projection as projection

    data = toy_split(tmp_path / "twenty.h5", shapes=20, seed=3)
    results = []
    for side in (True, False):
        if not side:
            monkeypatch.setattr(projection, "_side", lambda *_: None)
        model = _model()
        reads: list[int] = []
        dataset = ShapeDataset(data)
        real = dataset.__getitem__
        monkeypatch.setattr(
            ShapeDataset,
            "__getitem__",
            lambda self, i, seen=reads, read=real: (seen.append(i), read(i))[1],
        )
        result = project_prototypes(model, dataset, top_k=3, batch_size=4, progress=False)
        monkeypatch.undo()
        results.append((result, len(reads)))
    (fast, fast_reads), (plain, plain_reads) = results
    _same(fast.record, plain.record)
    _same(fast.state_dict, plain.state_dict)
    assert fast.record["familiarity_calibration"]["shape"]["turned"] > 0
    bank = len(S.spread(20))
    assert plain_reads - fast_reads == bank  # the shape test's bank is not read again


def test_turned_copies_equal_the_calibrations_own_copies() -> None:
    torch.manual_seed(0)
    model = _model()
    shapes = torch.rand(10, 64, 3) * 2 - 1
    side = S.TurnedCopies(10, batch_size=4, turned=6)
    assert not side.step(model)  # nothing read yet
    side.offer(torch.arange(0, 4), shapes[0:4])
    assert not side.step(model)  # the first chunk (bank rows 0, 2, 4, 5: spread(10, 6)) waits
    side.offer(torch.arange(4, 8), shapes[4:8])
    assert side.step(model) and not side.complete()
    side.offer(torch.arange(8, 10), shapes[8:10])
    assert side.complete()
    copies = side.copies(model)
    inputs, groups = S.bank_inputs(shapes.numpy(), 0, 6)
    own = S.shape_descriptors(model, inputs[10:], batch_size=4)
    assert copies is not None and set(copies) == set(own)
    for block in own:
        assert torch.equal(copies[block], own[block])
    assert (side.shapes() == shapes.numpy()).all()
    assert S.turned_rows(10, 6).tolist() == groups[10:].tolist() == side.rows.tolist()


def _read_all(side: S.TurnedCopies, shapes: torch.Tensor) -> None:
    side.offer(torch.arange(len(shapes)), shapes)
    assert side.complete()


def test_turned_copies_run_on_a_thread_equal_those_run_here(tmp_path: Path) -> None:
    """A projection runs the copies pass 1 left on a thread (`projection._Beside`) while it
    runs the model too (the refit): the same descriptors bit for bit, and the caller's own
    captures of the global feature do not see the thread's passes (nor the thread the
    caller's)."""
    import threading

    model, _ = load_model(
        make_tiny_checkpoint(tmp_path / "pn2.pt", model={"backbone": "pointnet2_ssg"}), "cpu"
    )  # a backbone with a global feature (`GLOBAL_MODULE`)
    shapes = torch.rand(10, 128, 3) * 2 - 1
    here = S.TurnedCopies(10, batch_size=4, turned=6)
    _read_all(here, shapes)
    expected = here.copies(model)
    there = S.TurnedCopies(10, batch_size=4, turned=6)
    _read_all(there, shapes)
    thread = threading.Thread(target=there.copies, args=(model,))
    thread.start()
    with S.capture_global(model) as cap:
        for _ in range(5):  # the caller's own passes, while the thread runs
            with torch.inference_mode():
                model(shapes[:3])
            assert cap["global"].shape[0] == 3  # this pass's, never a chunk of 4 copies
    thread.join()
    got = there.copies(model)  # every chunk ran on the thread: nothing runs again
    assert expected is not None and got is not None and set(got) == set(expected)
    for block in expected:
        assert torch.equal(got[block], expected[block])


def test_an_error_beside_the_refit_is_raised_by_join(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import xpoint.explain.projection as projection

    data = KeptFeatures(ShapeDataset(toy_split(tmp_path / "six.h5", shapes=6, seed=1)))

    def broken(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("out of memory beside the refit")

    monkeypatch.setattr(projection, "start_calibration", broken)
    beside = projection._Beside(_model(), data, batch_size=4, fits=False)
    with pytest.raises(RuntimeError, match="out of memory beside the refit"):
        beside.join()
