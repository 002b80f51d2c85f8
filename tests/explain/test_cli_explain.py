"""`xpoint explain` through `xpoint.cli.main`: outputs, --json, --out defaults, overwriting, and
every bad input ending in one line, exit 1 or 2, and no output folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from xpoint.cli import main
from xpoint.data.h5 import write_dataset
from xpoint.testing import make_tiny_checkpoint


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("cli_model") / "tiny.pt")


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Outputs default to the current directory: run each test in its own folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XPOINT_CACHE", str(tmp_path / "cache"))


def _cloud(path: Path, m: int = 200, seed: int = 0) -> Path:
    np.save(path, np.random.default_rng(seed).normal(size=(m, 3)).astype(np.float32))
    return path


def _leftovers(folder: Path) -> list[str]:
    """Anything explain may have created: output folders and their temporary twins."""
    return sorted(p.name for p in folder.iterdir() if "explanation" in p.name)


def test_writes_the_three_files_in_the_current_directory(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shape = _cloud(tmp_path / "mug.npy")
    assert main(["explain", str(model), str(shape), "-q"]) == 0
    out = tmp_path / "mug.explanation"
    assert sorted(p.name for p in out.iterdir()) == [
        "explanation.html",
        "explanation.json",
        "explanation.png",
    ]
    text = capsys.readouterr().out
    assert "This mug can" in text and "Familiarity:" in text
    assert "no training objects to show" in text  # the tiny checkpoint is not projected
    assert "explanation: mug.explanation/explanation.html" in text  # relative to the cwd
    data = json.loads((out / "explanation.json").read_text())
    assert data["schema"] == "xpoint.explanation" and data["input"]["name"] == "mug"
    assert _leftovers(tmp_path) == ["mug.explanation"]


def test_refuses_to_overwrite_without_the_flag(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shape = _cloud(tmp_path / "cup.npy")
    out = tmp_path / "result"
    assert main(["explain", str(model), str(shape), "--out", str(out), "-q"]) == 0
    stamp = (out / "explanation.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["explain", str(model), str(shape), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0] and str(out) in err[0]
    assert (out / "explanation.json").stat().st_mtime_ns == stamp
    assert (
        main(
            [
                "explain",
                str(model),
                str(shape),
                "--out",
                str(out),
                "--overwrite",
                "--name",
                "teacup",
                "--top-k",
                "1",
                "-q",
            ]
        )
        == 0
    )
    data = json.loads((out / "explanation.json").read_text())
    assert data["input"]["name"] == "teacup"
    assert all(len(a["prototypes"]) <= 1 for a in data["affordances"])
    assert _leftovers(tmp_path) == []  # "result" holds no "explanation" in its name


def test_json_goes_to_stdout_and_files_only_with_out(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shape = _cloud(tmp_path / "bowl.npy")
    assert main(["explain", str(model), str(shape), "--json", "-q"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["input"]["original_points"] == 200 and data["affordances"] is not None
    assert _leftovers(tmp_path) == [], "--json without --out writes no files"
    out = tmp_path / "bowl.explanation"
    assert main(["explain", str(model), str(shape), "--json", "--out", str(out), "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["schema"] == "xpoint.explanation"
    assert (out / "explanation.html").is_file()


def test_h5_shape_by_index(model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    h5 = write_dataset(
        tmp_path / "val.h5",
        rng.normal(size=(3, 150, 3)).astype(np.float32),
        np.zeros((3, 150, 18), np.float32),
        ["a", "b", "c"],
        ["Knife", "Mug", "Bowl"],
    )
    assert main(["explain", str(model), str(h5), "--index", "1", "--json", "-q"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["input"]["shape_id"] == "b" and data["input"]["index"] == 1
    assert data["input"]["name"] == "mug"
    assert main(["explain", str(model), f"{h5}#2", "-q"]) == 0
    assert (tmp_path / "val.2.explanation" / "explanation.json").is_file()
    assert "This bowl can" in capsys.readouterr().out


def _bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (shape file, a word the error must contain)."""
    cases: dict[str, tuple[Path, str]] = {}
    cases["missing file"] = (tmp / "nope.npy", "no such file")
    (tmp / "shape.foo").write_text("1 2 3\n")
    cases["unsupported extension"] = (tmp / "shape.foo", "unsupported")
    np.save(tmp / "empty.npy", np.zeros((0, 3), np.float32))
    cases["empty cloud"] = (tmp / "empty.npy", "no points")
    np.save(tmp / "nan.npy", np.full((100, 3), np.nan))
    cases["non-finite values"] = (tmp / "nan.npy", "finite")
    np.save(tmp / "flat.npy", np.zeros((100, 2)))
    cases["wrong array shape"] = (tmp / "flat.npy", "shape")
    np.save(tmp / "few.npy", np.zeros((5, 3)))
    cases["too few points"] = (tmp / "few.npy", "at least")
    (tmp / "text.npy").write_text("this is not numpy\n")
    cases["not what its extension says (npy)"] = (tmp / "text.npy", "npy")
    (tmp / "noise.ply").write_bytes(os.urandom(256))
    cases["not what its extension says (ply)"] = (tmp / "noise.ply", "ply")
    (tmp / "words.xyz").write_text("x y z\nhello world again\n")
    cases["not what its extension says (xyz)"] = (tmp / "words.xyz", "numeric")
    return cases


BAD_SHAPES = [
    "missing file",
    "unsupported extension",
    "empty cloud",
    "non-finite values",
    "wrong array shape",
    "too few points",
    "not what its extension says (npy)",
    "not what its extension says (ply)",
    "not what its extension says (xyz)",
]


@pytest.mark.parametrize("case", BAD_SHAPES)
def test_bad_shapes_fail_in_one_line_and_leave_nothing(
    case: str, model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shape, word = _bad_inputs(tmp_path)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(["explain", str(model), str(shape), "-q"])
    captured = capsys.readouterr()
    assert code in (1, 2)
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert err[0].startswith("xpoint: error:") and shape.name in err[0]
    assert word.lower() in err[0].lower()
    assert "Traceback" not in captured.err and captured.out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "no output folder may be left"


class _Payload:
    """Unpickling this would create a marker file: weights_only loading must refuse first."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _bad_models(tmp: Path) -> dict[str, tuple[Path, str]]:
    cases: dict[str, tuple[Path, str]] = {}
    cases["missing model"] = (tmp / "nope.pt", "no such file")
    (tmp / "text.pt").write_text("not a checkpoint\n")
    cases["not a torch file"] = (tmp / "text.pt", "refuses to load")
    torch.save({"weights": torch.zeros(3)}, tmp / "foreign.pt")
    cases["a foreign torch file"] = (tmp / "foreign.pt", "not an xpoint checkpoint")
    torch.save(
        {
            "format": "xpoint.checkpoint",
            "format_version": 1,
            "config": {},
            "state_dict": {},
            "payload": _Payload(tmp / "PWNED"),
        },
        tmp / "evil.pt",
        pickle_protocol=2,
    )
    cases["a checkpoint that would execute code"] = (tmp / "evil.pt", "refuses to load")
    return cases


@pytest.mark.parametrize(
    "case",
    [
        "missing model",
        "not a torch file",
        "a foreign torch file",
        "a checkpoint that would execute code",
    ],
)
def test_bad_models_fail_in_one_line_and_leave_nothing(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    models = tmp_path / "models"
    models.mkdir()
    path, word = _bad_models(models)[case]
    shape = _cloud(tmp_path / "mug.npy")
    code = main(["explain", str(path), str(shape), "-q"])
    captured = capsys.readouterr()
    assert code in (1, 2)
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert path.name in err[0] and word in err[0]
    assert "Traceback" not in captured.err and captured.out == ""
    assert not (models / "PWNED").exists(), "the checkpoint's payload must never run"
    assert _leftovers(tmp_path) == []


def test_baseline_model_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = make_tiny_checkpoint(tmp_path / "base.pt", prototypes=False)
    shape = _cloud(tmp_path / "mug.npy")
    assert main(["explain", str(base), str(shape), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no prototypes" in err[0]
    assert _leftovers(tmp_path) == []


def test_bad_flags_are_usage_errors(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shape = _cloud(tmp_path / "mug.npy")
    assert main(["explain", str(model), str(shape), "--top-k", "0"]) == 2
    assert main(["explain", str(model), str(shape), "--index", "1"]) == 1  # not an .h5
    capsys.readouterr()
    assert _leftovers(tmp_path) == []


def test_verbose_shows_the_traceback(model: Path, tmp_path: Path) -> None:
    from xpoint.errors import DataError

    with pytest.raises(DataError, match="nope.npy"):
        main(["explain", str(model), str(tmp_path / "nope.npy"), "-v"])


def test_a_failure_while_writing_leaves_no_folder(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import xpoint.reports.explanation_page as page

    def half_written(expl, out_dir, **_):
        (Path(out_dir) / "explanation.json").write_text("{")
        raise OSError("disk full")

    monkeypatch.setattr(page, "write_explanation_files", half_written)
    shape = _cloud(tmp_path / "mug.npy")
    # without PNGs the files are written in this process, where the patch holds
    assert main(["explain", str(model), str(shape), "-q", "--no-png"]) == 1
    assert "disk full" in capsys.readouterr().err
    assert _leftovers(tmp_path) == []


def half_written_folder(expl, out: Path, options: dict) -> Path:  # noqa: ANN001
    """A `write_folder` that fails half-way, importable by the rendering process."""
    from xpoint.io import atomic_dir

    with atomic_dir(out, overwrite=options["overwrite"]) as tmp:
        (Path(tmp) / "explanation.json").write_text("{")
        raise OSError("disk full")


def test_a_failure_in_the_rendering_process_is_one_line_and_leaves_no_folder(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """With PNGs the files are written by a rendering process: its error comes back as this
    command's one-line error, exit code 1, and the atomic folder leaves nothing behind."""
    import xpoint.cli.explain as cli_explain

    monkeypatch.setattr(cli_explain, "write_folder", half_written_folder)
    shape = _cloud(tmp_path / "mug.npy")
    assert main(["explain", str(model), str(shape), "-q"]) == 1
    err = capsys.readouterr().err
    assert "disk full" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert _leftovers(tmp_path) == []


EXAMPLE_SHAPES = sorted((Path(__file__).resolve().parents[2] / "examples" / "shapes").iterdir())


@pytest.mark.parametrize("shape", EXAMPLE_SHAPES, ids=[p.name for p in EXAMPLE_SHAPES])
def test_every_demo_shape_format_explains(
    shape: Path, model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert len(EXAMPLE_SHAPES) >= 5
    assert main(["explain", str(model), str(shape), "--json", "-q"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["input"]["format"] == shape.suffix[1:]
    assert data["input"]["name"] == shape.stem
    assert data["input"]["original_points"] >= 2048
    assert shape.stat().st_size < 200 * 1024


def test_several_shapes_in_batches_draw_the_files_this_process_would(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Five shapes, two per batch, drawn by the rendering processes: every folder holds what
    `write_explanation_files` of the same explanation writes in this process (the same PNG
    bytes; the same JSON apart from the timings and the creation time)."""
    from xpoint.checkpoint import load_model
    from xpoint.explain.explanation import explain_shapes
    from xpoint.reports.explanation_page import write_explanation_files

    shapes = [_cloud(tmp_path / f"s{i}.npy", seed=i) for i in range(5)]
    argv = ["explain", str(model), *map(str, shapes), "--out", "out", "--batch-size", "2", "-q"]
    assert main(argv) == 0
    capsys.readouterr()
    net, ckpt = load_model(model)
    expls = explain_shapes(net, ckpt, [str(s) for s in shapes], batch_size=2)

    def plain(path: Path) -> dict:
        data = json.loads(path.read_text())
        data["provenance"].pop("timing_s")
        data["provenance"].pop("created")
        data["provenance"].pop("command", None)
        return data

    for i, expl in enumerate(expls):
        got = tmp_path / "out" / f"s{i}.explanation"
        here = write_explanation_files(expl, tmp_path / f"here{i}")
        assert (got / "explanation.png").read_bytes() == here["png"].read_bytes()
        assert plain(got / "explanation.json") == plain(here["json"])
        assert (got / "explanation.html").is_file()


def test_the_rendering_process_starts_before_torch_loads(model: Path, tmp_path: Path) -> None:
    """The flags are checked without torch (`xpoint.explain.options`), so with a core left for
    this process the renderer is spawned while it still has torch to import: its start-up
    overlaps torch's. With every core a renderer, torch loads first."""
    import subprocess
    import sys

    shape = _cloud(tmp_path / "mug.npy")
    code = (
        "import os, sys\n"
        "os.cpu_count = lambda: 2  # one renderer, one core left for this process\n"
        "import xpoint.reports.report_pool as rp\n"
        "seen = []\n"
        "start = rp.RenderPool._start\n"
        "def spy(self):\n"
        "    seen.append('torch' in sys.modules)\n"
        "    return start(self)\n"
        "rp.RenderPool._start = spy\n"
        "from xpoint.cli import main\n"
        f"rc = main(['explain', {str(model)!r}, {str(shape)!r}, '--out', 'out', '-q'])\n"
        "print(rc, seen)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert proc.stdout.strip().splitlines()[-1] == "0 [False]", proc.stderr
    assert (tmp_path / "out" / "explanation.png").is_file()
    one_core = code.replace("lambda: 2", "lambda: 1").replace("'out'", "'out1'")
    proc = subprocess.run(
        [sys.executable, "-c", one_core], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert proc.stdout.strip().splitlines()[-1] == "0 [True]", proc.stderr
