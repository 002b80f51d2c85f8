"""The up-axis model file: saved atomically, read with weights_only, every field checked, and a bad
file is one CheckpointError line naming it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from xpoint.errors import CheckpointError
from xpoint.orientation.model_file import build_up_model_dict, read_up_model, save_up_model
from xpoint.orientation.net import UpScorer


def _tiny(path: Path, seed: int = 0) -> tuple[UpScorer, Path]:
    torch.manual_seed(seed)
    net = UpScorer((8, 16), 8)
    record = {"config": {"n_points": 64}, "uncertain_below": 0.5, "seconds": 0.1}
    return net, save_up_model(path, net, record)


def test_round_trip_gives_the_same_scores_and_loads_weights_only(tmp_path: Path) -> None:
    net, path = _tiny(tmp_path / "up.pt")
    data = torch.load(path, map_location="cpu", weights_only=True)
    assert data["format"] == "xpoint.up_model" and data["format_version"] == 2
    loaded, meta = read_up_model(path)
    x = torch.randn(2, 6, 64, 3)
    assert torch.equal(loaded(x), net.eval()(x))
    assert meta["config"] == {
        "widths": [8, 16],
        "hidden": 8,
        "n_points": 64,
        "edge_k": 0,
        "edge_width": 0,
    }
    assert meta["uncertain_below"] == 0.5 and "state_dict" not in meta


def test_edge_conv_model_round_trips(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = UpScorer((8, 16), 8, edge_k=6, edge_width=4)
    path = save_up_model(
        tmp_path / "up.pt", net, {"config": {"n_points": 64}, "uncertain_below": 0.5}
    )
    loaded, meta = read_up_model(path)
    assert (loaded.edge_k, loaded.edge_width) == (6, 4)
    assert meta["config"]["edge_k"] == 6 and meta["config"]["edge_width"] == 4
    x = torch.randn(2, 6, 64, 3)
    assert torch.equal(loaded(x), net.eval()(x))


def test_format_1_file_without_edge_fields_loads_as_a_plain_pointnet(tmp_path: Path) -> None:
    net, path = _tiny(tmp_path / "up.pt")
    data = torch.load(path, map_location="cpu", weights_only=True)
    data["format_version"] = 1
    for key in ("edge_k", "edge_width"):
        del data["config"][key]
    torch.save(data, path)
    loaded, _ = read_up_model(path)
    assert loaded.edge_k == 0
    x = torch.randn(2, 6, 64, 3)
    assert torch.equal(loaded(x), net.eval()(x))


def test_scorer_is_batch_independent_and_scores_each_view() -> None:
    net = UpScorer((8, 16), 8).eval()
    x = torch.randn(3, 6, 50, 3)
    out = net(x)
    assert out.shape == (3, 6)
    assert torch.allclose(net(x[1:2]), out[1:2], atol=1e-6)


def _rewrite(path: Path, **changes) -> Path:
    data = torch.load(path, map_location="cpu", weights_only=True)
    data.update(changes)
    torch.save(data, path)
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "xpoint.checkpoint"}, "its format is not 'xpoint.up_model'"),
        ({"format_version": 9}, "up-axis model format 9 is newer"),
        ({"format_version": "1"}, "invalid format_version"),
        ({"candidate_ups": ["y", "z"]}, "candidate_ups must be"),
        ({"config": {"widths": [8, 10**6], "hidden": 8, "n_points": 64}}, "layer widths"),
        ({"config": {"widths": [8, 16], "hidden": 8, "n_points": 3}}, "n_points"),
        ({"config": {"widths": [8, 32], "hidden": 8, "n_points": 64}}, "do not fit its config"),
        ({"uncertain_below": 2.0}, "uncertain_below must be"),
        ({"config": {"widths": [8, 16], "hidden": 8, "n_points": 64, "edge_k": 999}}, "edge_k"),
        (
            {"config": {"widths": [8, 16], "hidden": 8, "n_points": 64, "edge_k": 4}},
            "edge_width",
        ),
        (
            {
                "config": {
                    "widths": [8, 16],
                    "hidden": 8,
                    "n_points": 64,
                    "edge_k": 4,
                    "edge_width": 4,
                }
            },
            "do not fit its config",
        ),
        ({"state_dict": {"a": 1}}, "state_dict must map names to tensors"),
    ],
)
def test_bad_fields_are_one_line_naming_the_file(
    tmp_path: Path, change: dict, message: str
) -> None:
    _, path = _tiny(tmp_path / "up.pt")
    _rewrite(path, **change)
    with pytest.raises(CheckpointError) as err:
        read_up_model(path)
    text = str(err.value)
    assert text.startswith(str(path)) and message in text and "\n" not in text


def test_nan_weights_truncated_and_missing_files_are_refused(tmp_path: Path) -> None:
    net, path = _tiny(tmp_path / "up.pt")
    data = build_up_model_dict(net, {"config": {"n_points": 64}, "uncertain_below": 0.5})
    data["state_dict"]["score_mlp.0.bias"][0] = float("nan")
    torch.save(data, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="NaN or Inf"):
        read_up_model(tmp_path / "nan.pt")
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="cut.pt: refuses to load"):
        read_up_model(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="no such file"):
        read_up_model(tmp_path / "missing.pt")


def test_a_pickled_object_is_refused_before_it_runs(tmp_path: Path) -> None:
    import pickle

    class Boom:
        def __reduce__(self):
            return (print, ("ran",))

    (tmp_path / "evil.pt").write_bytes(pickle.dumps({"format": Boom()}, protocol=2))
    with pytest.raises(CheckpointError, match="evil.pt: refuses to load"):
        read_up_model(tmp_path / "evil.pt")
