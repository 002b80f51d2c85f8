"""Resource bounds (YAML, special files, text size, checkpoint configs, non-finite weights) and
clean outputs (symlinks, stale temporaries, `--out .`, re-running a killed training)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import hostile_corpus as hc
import numpy as np
import pytest

from xpoint.errors import CheckpointError, DataError, UsageError
from xpoint.io import (
    atomic_dir,
    atomic_path,
    check_output_dir,
    clean_stale_temps,
    ensure_inside,
    holds_only,
    write_text,
)

# --- YAML ---------------------------------------------------------------------------------------


def test_yaml_bomb_is_refused_at_once(tmp_path) -> None:
    from xpoint.config import load_yaml

    path = hc.write_yaml_bomb(tmp_path / "bomb.yaml")
    start = time.perf_counter()
    with pytest.raises(
        UsageError, match=r"bomb.yaml: not valid YAML \(line 2, column \d+: aliases"
    ):
        load_yaml(path)
    assert time.perf_counter() - start < 1.0


def test_deep_yaml_and_huge_values_give_short_lines(tmp_path) -> None:
    from xpoint.config import load_yaml, resolve_config

    with pytest.raises(UsageError, match="nested deeper than 64 levels") as info:
        load_yaml(hc.write_yaml_deep(tmp_path / "deep.yaml"))
    assert "\n" not in str(info.value)
    with pytest.raises(UsageError):
        resolve_config(config_file=hc.write_yaml_huge_value(tmp_path / "huge.yaml"))


def test_yaml_size_and_special_files(tmp_path) -> None:
    from xpoint.config import load_yaml
    from xpoint.safe_yaml import MAX_YAML_BYTES

    big = tmp_path / "big.yaml"
    big.write_text("# " + "x" * MAX_YAML_BYTES)
    with pytest.raises(UsageError, match="refused"):
        load_yaml(big)
    with pytest.raises(UsageError, match="is a FIFO"):
        load_yaml(hc.make_fifo(tmp_path / "fifo.yaml"))


def test_set_override_bomb_falls_back_to_a_string() -> None:
    from xpoint.config import parse_override

    value = parse_override("train.x=[&a [1,2], *a, *a]")["train"]["x"]
    assert isinstance(value, str)


def test_ordinary_yaml_still_parses(tmp_path) -> None:
    from xpoint.config import load_yaml

    path = tmp_path / "ok.yaml"
    path.write_text("train:\n  epochs: 3\n  lr: 1.0e-3\nmodel: {backbone: tiny}\n")
    assert load_yaml(path) == {"train": {"epochs": 3, "lr": 1e-3}, "model": {"backbone": "tiny"}}


# --- shape files --------------------------------------------------------------------------------


def test_special_files_and_big_text_are_refused(tmp_path, monkeypatch) -> None:
    from xpoint.data import shapes

    with pytest.raises(DataError, match="fifo.xyz: is a FIFO"):
        shapes.load_shape(hc.make_fifo(tmp_path / "fifo.xyz"))
    zero = tmp_path / "zero.xyz"
    zero.symlink_to("/dev/zero")
    with pytest.raises(DataError, match="zero.xyz: is a device"):
        shapes.load_shape(zero)
    text = hc.write_points(tmp_path / "p.xyz", np.ones((100, 3)))
    monkeypatch.setattr(shapes, "MAX_TEXT_BYTES", 1000)
    with pytest.raises(DataError, match="p.xyz: a 0 MiB text file; refused"):
        shapes.load_shape(text)


def test_huge_and_all_nonfinite_coordinates_are_refused(tmp_path) -> None:
    from xpoint.data.shapes import load_shape

    points = np.ones((50, 3))
    points[3] = 1e300
    with pytest.raises(DataError, match=r"huge.xyz: coordinates up to 1e\+300"):
        load_shape(hc.write_points(tmp_path / "huge.xyz", points))
    with pytest.raises(DataError, match="none of its 50 points has finite"):
        load_shape(hc.write_points(tmp_path / "nan.xyz", np.full((50, 3), np.nan)))
    points[3] = np.nan  # some non-finite points: kept here, dropped by preprocess
    assert load_shape(hc.write_points(tmp_path / "some.xyz", points)).num_points == 50


def test_ply_declarations_beyond_the_file_and_rply_errors_are_one_line(tmp_path, capfd) -> None:
    from xpoint.data.shapes import load_shape

    with pytest.raises(DataError, match=r"t.ply: PLY header declares 1000000 'vertex' elements"):
        load_shape(hc.write_truncated_ply(tmp_path / "t.ply"))
    with pytest.raises(DataError, match=r"m.ply: not a valid .ply file \(RPly: "):
        load_shape(hc.write_malformed_ascii_ply(tmp_path / "m.ply"))
    assert capfd.readouterr().err == ""


def test_npy_and_npz_declaring_more_than_they_hold_are_refused(tmp_path) -> None:
    import io
    import zipfile

    from xpoint.data.shapes import load_shape

    header = {"descr": "<f8", "fortran_order": False, "shape": (10**11, 3)}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    buf.write(b"\0" * 24)
    (tmp_path / "big.npy").write_bytes(buf.getvalue())
    with zipfile.ZipFile(tmp_path / "big.npz", "w") as z:
        z.writestr("points.npy", buf.getvalue())
    for name, what in (("big.npy", "the array"), ("big.npz", "array 'points'")):
        with pytest.raises(DataError, match=f"{name}: {what} declares shape \\(100000000000, 3\\)"):
            load_shape(tmp_path / name)


@pytest.mark.parametrize("name", ["abs", "rel", "link"])
def test_gltf_buffers_from_other_files_are_refused(tmp_path, name) -> None:
    from xpoint.data.shapes import load_shape

    path = hc.write_gltf_attacks(tmp_path / "gl")[name]
    with pytest.raises(DataError, match=f"gltf_{name}.gltf: buffer 0 refers to .*; refused"):
        load_shape(path)


def test_a_gltf_with_its_own_bin_beside_it_still_loads(tmp_path) -> None:
    import json

    from xpoint.data.shapes import load_shape

    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    (tmp_path / "m.bin").write_bytes(tri.tobytes() + np.array([0, 1, 2], np.uint16).tobytes())
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "m.bin", "byteLength": 42}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 6},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }  # fmt: skip
    (tmp_path / "m.gltf").write_text(json.dumps(doc))
    shape = load_shape(tmp_path / "m.gltf", mesh_samples=50)
    assert shape.is_mesh and shape.num_points == 50


# --- checkpoints --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    from xpoint.testing import make_tiny_checkpoint

    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def _tampered(src: Path, dst: Path, change) -> Path:
    import torch

    ckpt = torch.load(src, weights_only=True)
    change(ckpt)
    torch.save(ckpt, dst)
    return dst


def test_nonfinite_weights_are_refused_at_load(tiny_ckpt, tmp_path) -> None:
    from xpoint.checkpoint import load_checkpoint

    def poison(ckpt) -> None:
        name = next(k for k, v in ckpt["state_dict"].items() if v.is_floating_point())
        ckpt["state_dict"][name].fill_(float("nan"))

    path = _tampered(tiny_ckpt, tmp_path / "nan.pt", poison)
    with pytest.raises(CheckpointError, match="nan.pt: refuses to load: weight .* holds NaN"):
        load_checkpoint(path)


def test_absurd_configs_are_refused_before_a_model_is_built(
    tiny_ckpt, tmp_path, monkeypatch
) -> None:
    import xpoint.models
    from xpoint.checkpoint import load_model

    path = _tampered(
        tiny_ckpt, tmp_path / "wide.pt", lambda c: c["config"]["model"].update(width=1e6)
    )
    monkeypatch.setattr(xpoint.models, "build_model", lambda *a: pytest.fail("model was built"))
    with pytest.raises(
        CheckpointError, match=r"wide.pt: its config is invalid: model.width = 1000000.0"
    ):
        load_model(path)


def test_a_big_model_in_range_is_refused_before_it_is_built(
    tiny_ckpt, tmp_path, monkeypatch
) -> None:
    """Within MODEL_LIMITS, but more weights than the file holds: measured on the meta device."""
    import xpoint.models
    from xpoint.checkpoint import load_model

    def bigger(ckpt) -> None:
        ckpt["config"]["model"].update(backbone="pointnet2_msg", width=8.0, feature_dim=2048)

    path = _tampered(tiny_ckpt, tmp_path / "big.pt", bigger)
    monkeypatch.setattr(xpoint.models, "build_model", lambda *a: pytest.fail("model was built"))
    with pytest.raises(CheckpointError, match=r"big.pt: weights do not fit .* needs 109920920"):
        load_model(path)


def test_deep_tuple_checkpoints_are_refused_and_honest_ones_load(tiny_ckpt, tmp_path) -> None:
    import torch

    from xpoint.checkpoint import load_checkpoint

    with pytest.raises(CheckpointError, match="deep.pt: refuses to load: .*nesting deeper"):
        load_checkpoint(hc.write_deep_checkpoint(tmp_path / "deep.pt", tiny_ckpt))
    legacy = tmp_path / "legacy.pt"
    torch.save(
        torch.load(tiny_ckpt, weights_only=True), legacy, _use_new_zipfile_serialization=False
    )
    assert (
        load_checkpoint(legacy)["state_dict"].keys()
        == load_checkpoint(tiny_ckpt)["state_dict"].keys()
    )


def test_a_checkpoint_fifo_is_refused(tmp_path) -> None:
    from xpoint.checkpoint import load_checkpoint

    with pytest.raises(CheckpointError, match="m.pt: refuses to load: is a FIFO"):
        load_checkpoint(hc.make_fifo(tmp_path / "m.pt"))


# --- outputs ------------------------------------------------------------------------------------


def test_overwrite_replaces_a_symlink_and_never_follows_it(tmp_path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.png").write_text("precious")
    link = tmp_path / "work" / "out"
    link.parent.mkdir()
    link.symlink_to(outside, target_is_directory=True)
    for _ in range(2):  # a second overwrite works too (no `.out.old` left to break it)
        with atomic_dir(link, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("x")
    assert not link.is_symlink() and (link / "new.txt").is_file()
    assert [p.name for p in outside.iterdir()] == ["keep.png"]
    assert sorted(p.name for p in link.parent.iterdir()) == ["out"]


def test_atomic_path_replaces_a_file_symlink(tmp_path) -> None:
    target = tmp_path / "target.txt"
    target.write_text("precious")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    write_text(link, "new")
    assert not link.is_symlink() and link.read_text() == "new" and target.read_text() == "precious"


def test_stale_temporaries_of_dead_writers_are_cleaned(tmp_path) -> None:
    dst = tmp_path / "model.pt"
    dead = tmp_path / ".model.pt.999999999-abc.tmp"  # no such process
    live = tmp_path / f".model.pt.{os.getpid()}-abc.tmp"
    old = tmp_path / ".model.pt.abcdef.tmp"  # an old-style name, a day old
    other = tmp_path / ".other.pt.999999999-abc.tmp"
    for p in (dead, live, old, other):
        p.write_text("x")
    os.utime(old, (time.time() - 2 * 86400,) * 2)
    dead_dir = tmp_path / ".model.pt.999999998-d.tmp"
    dead_dir.mkdir()
    (dead_dir / "f").write_text("x")
    with atomic_path(dst) as tmp:
        tmp.write_text("ok")
    assert not dead.exists() and not old.exists() and not dead_dir.exists()
    assert live.exists() and other.exists() and dst.read_text() == "ok"
    assert clean_stale_temps(dst) == []


@pytest.mark.parametrize("out", [".", "..", "/"])
def test_the_current_folder_and_its_parents_are_refused(tmp_path, monkeypatch, out) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError, match="refusing to use the current folder"):
        check_output_dir(out, overwrite=True)


def test_check_output_dir(tmp_path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(UsageError, match="exists; pass --overwrite"):
        check_output_dir(tmp_path / "f", overwrite=False)
    with pytest.raises(UsageError, match="exists and is not a folder"):
        check_output_dir(tmp_path / "f", overwrite=True)
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(UsageError, match="exists; pass --overwrite"):
        check_output_dir(dangling, overwrite=False)
    assert check_output_dir(dangling, overwrite=True) == dangling
    assert check_output_dir(tmp_path / "new", overwrite=False) == tmp_path / "new"


def test_an_output_folder_holding_an_input_is_refused(tmp_path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "x.ply").write_text("x")
    with pytest.raises(UsageError, match="holds the input .*x.ply; replacing it would delete"):
        check_output_dir(data, overwrite=True, inputs=(data / "x.ply",))
    with pytest.raises(UsageError, match="holds the input"):
        check_output_dir(tmp_path, overwrite=True, inputs=(f"{data / 'v.h5'}#3",))
    assert check_output_dir(tmp_path / "out", overwrite=True, inputs=(data / "x.ply",))


def test_holds_only(tmp_path) -> None:
    (tmp_path / "config.yaml").write_text("x")
    (tmp_path / ".last.pt.123-x.tmp").write_text("x")
    assert holds_only(tmp_path, ("config.yaml",))
    (tmp_path / "best.pt").write_text("x")
    assert not holds_only(tmp_path, ("config.yaml",))


def test_a_training_killed_before_its_first_checkpoint_reruns_in_place(tmp_path) -> None:
    from xpoint.train import _check_out_dir

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("whatever")
    (run / ".last.pt.999999999-x.tmp").write_text("half")
    assert _check_out_dir(run, {"train": {"epochs": 1}}, resume=False) is None
    (run / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="is not empty"):
        _check_out_dir(run, {"train": {"epochs": 1}}, resume=False)


def test_ensure_inside_refuses_escapes_and_planted_links(tmp_path) -> None:
    root = tmp_path / "report"
    (root / "shapes").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (root / "planted").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    assert ensure_inside(root, "shapes/a.png") == root / "shapes" / "a.png"
    assert ensure_inside(root, root / "index.html") == root / "index.html"
    with pytest.raises(UsageError, match="is a symlink inside the output folder"):
        ensure_inside(root, "planted/a.png")
    with pytest.raises(UsageError, match="is outside the output folder"):
        ensure_inside(root, "../x.png")
    with pytest.raises(UsageError, match="is outside the output folder"):
        ensure_inside(root, tmp_path / "elsewhere" / "x.png")
