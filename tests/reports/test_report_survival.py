"""A report survives anything: kill -9, Ctrl-C, a full disk, shapes that fail at any stage,
planted links, a second run into the same folder, and never deletes what it did not write."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import xpoint.testing.explanations as se
from xpoint.errors import UsageError, XPointError
from xpoint.reports import report
from xpoint.reports.report_folder import ReportFolder, ReportFolderError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """An unprojected tiny model (128 points) and 6 labelled mugs."""
    from xpoint.testing import make_tiny_checkpoint

    root = tmp_path_factory.mktemp("survival")
    se.write_mugs(root / "val.h5", 6, 128, seed=4)
    make_tiny_checkpoint(root / "tiny.pt")
    return root


def _build(tiny: Path, out: Path, **kwargs):
    kwargs.setdefault("workers", 0)
    kwargs.setdefault("png", False)
    return report.build_report(tiny / "tiny.pt", tiny / "val.h5", out, **kwargs)


def _complete(out: Path) -> int:
    n = 0
    for marker in out.glob("shapes/*/done.json"):
        try:
            n += json.loads(marker.read_text()).get("complete") is True
        except ValueError:
            pass
    return n


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# ---------------------------------------------------------------------------- interruptions


def _explain_then_interrupt(after: int):
    from xpoint.explain.explanation import explain_shape

    calls = {"n": 0}

    def explain(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            raise KeyboardInterrupt
        return explain_shape(*args, **kwargs)

    return explain


def test_ctrl_c_in_the_first_run_then_the_same_command_finishes(tiny, tmp_path):
    out = tmp_path / "rep"
    with pytest.raises(KeyboardInterrupt):
        _build(tiny, out, explain=_explain_then_interrupt(4), batch_size=2)
    assert (out / "xpoint-report.json").is_file()  # a report from its first write
    assert not (out / "index.html").exists() and _complete(out) == 4  # two batches of two
    again = _build(tiny, out)
    assert (again.rendered, again.skipped, again.failed) == (2, 4, [])
    assert (out / "index.html").is_file()


def test_interrupted_before_any_shape_is_still_a_report(tiny, tmp_path):
    out = tmp_path / "rep"
    with pytest.raises(KeyboardInterrupt):
        _build(tiny, out, explain=_explain_then_interrupt(0))
    assert sorted(p.name for p in out.iterdir() if p.is_file())[:1] == [".xpoint-report.lock"]
    assert _build(tiny, out).rendered == 6


_SLOW_RUN = """
import signal, sys, time
# a shell that starts a job in the background makes it ignore SIGINT, and children inherit
# that; the test sends SIGINT as a terminal's Ctrl-C would, so take the default handler back
signal.signal(signal.SIGINT, signal.default_int_handler)
from pathlib import Path
from xpoint.explain.explanation import explain_shape
from xpoint.reports.report import build_report

gate = Path(sys.argv[5]) if len(sys.argv) > 5 else None
out = Path(sys.argv[3])
calls = [0]

def slow(*args, **kwargs):
    # with a gate: wait for it. Without: shape 3 on waits until the renderer has finished a
    # shape, so the run is still going when the test interrupts it however slowly a fresh venv's
    # renderer starts (imports, font cache)
    calls[0] += 1
    time.sleep(0.15)
    while gate is not None and not gate.exists():
        time.sleep(0.01)
    deadline = time.monotonic() + 60
    while calls[0] > 2 and not list(out.glob("shapes/*/done.json")) and time.monotonic() < deadline:
        time.sleep(0.01)
    return explain_shape(*args, **kwargs)

build_report(sys.argv[1], sys.argv[2], sys.argv[3], workers=int(sys.argv[4]), png=False,
             explain=slow, batch_size=1)
"""


def _start_and_signal(tiny: Path, out: Path, sig: int, workers: int) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", _SLOW_RUN, str(tiny / "tiny.pt"), str(tiny / "val.h5"), str(out)]
    proc = subprocess.Popen([*cmd, str(workers)], env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while _complete(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(sig)
    try:
        proc.stderr_text = proc.communicate(timeout=60)[1]
    except subprocess.TimeoutExpired:  # fail the test, not the next one (an unclosed pipe)
        proc.kill()
        proc.communicate()
        raise
    return proc


@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, workers", [(signal.SIGKILL, 0), (signal.SIGKILL, 1), (signal.SIGINT, 1)]
)
def test_killed_mid_report_then_the_same_command_finishes(tiny, tmp_path, sig, workers):
    out = tmp_path / "rep"
    proc = _start_and_signal(tiny, out, sig, workers)
    assert proc.returncode != 0, "the report finished before it could be interrupted"
    done = _complete(out)
    assert 1 <= done < 6
    if sig == signal.SIGINT:
        assert (
            "KeyboardInterrupt" in proc.stderr_text
        )  # the library raises; the CLI prints one line
    time.sleep(0.3)  # a renderer of the killed run ends with it (PR_SET_PDEATHSIG)
    again = _build(tiny, out, workers=workers)
    assert again.failed == [] and again.rendered + again.skipped == 6
    assert again.skipped >= done - 1  # a shape cut off half-way is rendered again
    assert not [p for p in out.rglob(".*.tmp")], "temporary files of the killed run are cleaned"


def test_sigint_on_the_cli_is_one_line_and_exit_130(tiny, tmp_path, monkeypatch, capsys):
    from xpoint.cli import main
    from xpoint.explain import explanation

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(explanation, "explain_shape", interrupt)
    monkeypatch.setattr(explanation, "explain_shapes", interrupt, raising=False)
    code = main(["report", str(tiny / "tiny.pt"), "--data", str(tiny / "val.h5"), "--out",
                 str(tmp_path / "rep"), "--workers", "0", "--no-png", "-q"])  # fmt: skip
    assert code == 130
    assert capsys.readouterr().err.strip().splitlines() == ["xpoint: interrupted"]


def test_a_full_disk_stops_with_one_line_and_the_rerun_resumes(tiny, tmp_path, monkeypatch):
    out = tmp_path / "rep"
    real = ReportFolder.write_text
    calls = {"pages": 0}

    def full(self, rel, text):
        if rel.endswith(".html") and rel.startswith("shapes/"):
            calls["pages"] += 1
            if calls["pages"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device", rel)
        return real(self, rel, text)

    monkeypatch.setattr(ReportFolder, "write_text", full)
    with pytest.raises(XPointError, match="no space left on the device.*run the same command"):
        _build(tiny, out)
    monkeypatch.setattr(ReportFolder, "write_text", real)
    again = _build(tiny, out)
    assert (again.skipped, again.rendered, again.failed) == (5, 1, [])  # only the cut-off one

    def index_full(self, rel, text):
        if rel == "index.html":
            raise OSError(errno.ENOSPC, "No space left on device", rel)
        return real(self, rel, text)

    monkeypatch.setattr(ReportFolder, "write_text", index_full)
    with pytest.raises(XPointError, match="no space left on the device"):
        _build(tiny, out)


# ---------------------------------------------------------------------------- failing shapes


def _poisoned_explain(bad_index: int, how: str):
    """An explanation function whose explanation of shape `bad_index` breaks rendering."""
    from xpoint.explain.explanation import explain_shape

    def explain(model, ckpt, shape, index=None, **kwargs):
        expl = explain_shape(model, ckpt, shape, index=index, **kwargs)
        if index == bad_index:
            if how == "arrays":
                expl.predicted = expl.predicted[:5]  # the pages index past it
            else:
                expl.data["affordances"] = "not a list"
        return expl

    return explain


@pytest.mark.parametrize("workers, how", [(0, "data"), (1, "arrays")])
def test_a_shape_whose_rendering_raises_is_listed_and_the_report_goes_on(
    tiny, tmp_path, workers, how
):
    out = tmp_path / "rep"
    summary = _build(tiny, out, workers=workers, png=True, explain=_poisoned_explain(2, how))
    assert summary.rendered == 5 and len(summary.failed) == 1
    failure = summary.failed[0]
    assert failure["stage"] == "rendering" and failure["key"].startswith("00002-")
    assert failure["error"].startswith("rendering: ")
    index = (out / "index.html").read_text()
    assert failure["shape"] in index and "Failed (1)" in index
    assert json.loads((out / "report.json").read_text())["run"]["failed"] == summary.failed
    again = _build(tiny, out, png=True)  # the next run retries only that shape
    assert (again.rendered, again.skipped, again.failed) == (1, 5, [])


def test_a_shape_whose_explanation_raises_any_exception_fails_alone(tiny, tmp_path):
    from xpoint.explain.explanation import explain_shape

    def explain(model, ckpt, shape, index=None, **kwargs):
        if index == 1:
            raise ZeroDivisionError("a bug")
        return explain_shape(model, ckpt, shape, index=index, **kwargs)

    summary = _build(tiny, tmp_path / "rep", explain=explain)
    assert summary.rendered == 5
    assert summary.failed[0]["error"] == "explaining: ZeroDivisionError: a bug"


# ---------------------------------------------------------------------------- links and deletes


def test_a_planted_link_is_never_written_through(tiny, tmp_path):
    out, outside = tmp_path / "rep", tmp_path / "outside"
    _build(tiny, out, png=True)
    outside.mkdir()
    (outside / "prediction.png").write_bytes(b"precious")
    (outside / "keep.txt").write_text("mine")
    before = _tree(outside)
    key = sorted(p.name for p in (out / "shapes").iterdir() if p.is_dir())[0]
    victim = out / "shapes" / key
    for f in victim.iterdir():
        f.unlink()
    victim.rmdir()
    victim.symlink_to(outside, target_is_directory=True)
    summary = _build(tiny, out, png=True, overwrite=True)
    assert [f["key"] for f in summary.failed] == [key]
    assert "is a symbolic link" in summary.failed[0]["error"] and summary.rendered == 5
    assert _tree(outside) == before  # nothing written, nothing deleted
    # a link planted over one of the report's own files is refused, not followed
    victim.unlink()
    (out / "index.html").unlink()
    (out / "index.html").symlink_to(outside / "keep.txt")
    with pytest.raises(ReportFolderError, match="index.html: is a symbolic link"):
        _build(tiny, out, png=True)
    assert _tree(outside) == before


def test_overwrite_deletes_only_what_the_manifest_lists(tiny, tmp_path):
    out = tmp_path / "rep"
    _build(tiny, out, png=True, limit=2)
    key = sorted(p.name for p in (out / "shapes").iterdir() if p.is_dir())[0]
    folder = out / "shapes" / key
    (folder / "mine.png").write_bytes(b"the user's")  # not the report's
    (folder / "affordance-9-old.png").write_bytes(b"an earlier render's")
    with open(out / "manifest.txt", "a") as f:
        f.write(f"shapes/{key}/affordance-9-old.png\n")
    _build(tiny, out, png=True, limit=2, overwrite=True)
    assert (folder / "mine.png").read_bytes() == b"the user's"
    assert not (folder / "affordance-9-old.png").exists()
    assert f"shapes/{key}/affordance-9-old.png" not in (out / "manifest.txt").read_text()


def test_paths_cannot_leave_the_folder(tmp_path):
    folder = ReportFolder(tmp_path)
    for bad in ("../x", "/etc/passwd", "a/../../x", ""):
        with pytest.raises(ReportFolderError):
            folder.path(bad)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ReportFolderError, match="found a file"):
        folder.path("file/inside.txt")


# ---------------------------------------------------------------------------- concurrency


def test_a_second_run_into_the_same_folder_is_refused(tiny, tmp_path):
    out = tmp_path / "rep"
    with ReportFolder.open(out, command="the first run"):
        with pytest.raises(UsageError, match=rf"another xpoint report \(pid {os.getpid()}\)"):
            _build(tiny, out)
    assert _build(tiny, out).rendered == 6  # the lock goes with its holder


@pytest.mark.slow
def test_two_concurrent_cli_runs_one_refuses(tiny, tmp_path):
    out = tmp_path / "rep"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-c",
        _SLOW_RUN,
        str(tiny / "tiny.pt"),
        str(tiny / "val.h5"),
        str(out),
        "0",
        str(tmp_path / "go"),  # the first run waits for it: still running when the second starts
    ]
    gate = tmp_path / "go"
    first = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / ".xpoint-report.lock").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    second = subprocess.run(
        [sys.executable, "-m", "xpoint", "report", str(tiny / "tiny.pt"), "--data",
         str(tiny / "val.h5"), "--out", str(out), "--no-png", "-q"],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    gate.write_text("go")
    first.communicate(timeout=120)
    assert first.returncode == 0
    assert second.returncode == 2
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and "another xpoint report" in lines[0], second.stderr


def test_a_folder_with_other_files_is_refused_before_anything_is_written(tiny, tmp_path):
    (tmp_path / "mine.txt").write_text("precious")
    with pytest.raises(UsageError, match="not an xpoint report"):
        _build(tiny, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


def test_a_checkpoint_dict_or_object_is_accepted(tiny, tmp_path):
    from xpoint.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tiny / "tiny.pt")
    ckpt.pop("path", None)
    summary = report.build_report(ckpt, tiny / "val.h5", tmp_path / "rep", workers=0, png=False)
    assert summary.rendered == 6
    info = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert info["model"]["sha256"].startswith("weights:") and info["model"]["path"] is None
    again = report.build_report(ckpt, tiny / "val.h5", tmp_path / "rep", workers=0, png=False)
    assert again.skipped == 6  # the weights' hash identifies the model for resuming
    assert info["provenance"]["command"].startswith("xpoint.reports.build_report(")
    assert info["data"]["sha256"] and len(info["data"]["sha256"]) == 64


def test_recursive_scan_lists_every_skipped_file(tmp_path):
    data = tmp_path / "data"
    (data / "sub" / "deeper").mkdir(parents=True)
    pts = se.mug(200, np.random.default_rng(1))[0]
    np.save(data / "a.npy", pts)
    np.save(data / "sub" / "b.npy", pts)
    np.savetxt(data / "sub" / "deeper" / "c.xyz", pts)
    (data / "notes.md").write_text("x")
    (data / ".hidden.npy").write_bytes(b"x")
    (data / "broken.h5").write_bytes(b"not hdf5")
    (data / "loop").symlink_to(data, target_is_directory=True)
    flat = report.scan_shapes(data)
    assert [s.label for s in flat.shapes] == ["a.npy"]
    assert {s["file"]: s["reason"] for s in flat.skipped} == {
        ".hidden.npy": "hidden",
        "broken.h5": flat.skipped[1]["reason"],
        "loop/": "a link to a folder (not followed)",
        "notes.md": "not a shape file (.md)",
        "sub/": "a folder (pass --recursive)",
    }
    assert flat.skipped[1]["reason"].startswith("unreadable .h5")
    deep = report.scan_shapes(data, recursive=True)
    assert [s.label for s in deep.shapes] == ["a.npy", "sub/b.npy", "sub/deeper/c.xyz"]
    assert [s.key for s in deep.shapes] == ["a", "sub-b", "sub-deeper-c"]
    assert "sub/" not in {s["file"] for s in deep.skipped}


def test_thumbnail_shows_the_predicted_colours(tmp_path):
    import matplotlib.image as mpimg

    from xpoint.reports.figures import AFFORDANCE_COLORS, hex_to_rgb
    from xpoint.reports.report_render import THUMBNAIL_SIZE, _thumbnail

    expl = se.make_explanation(m=800)
    expl.points[3] = np.nan  # non-finite points are left out, not drawn at the origin
    _thumbnail(expl, tmp_path / "t.png")
    img = mpimg.imread(tmp_path / "t.png")[..., :3]
    assert img.shape == (THUMBNAIL_SIZE, THUMBNAIL_SIZE, 3)
    assert (img < 0.98).any(axis=2).mean() > 0.05  # the shape covers part of the picture
    c = int(np.bincount(expl.predicted).argmax())
    target = np.array(hex_to_rgb(AFFORDANCE_COLORS[c]))
    # the most predicted class's colour (possibly faded towards white with depth) is there
    faded = [target + (1 - target) * f for f in np.linspace(0, 0.5, 11)]
    near = min(np.abs(img - t).max(axis=2).min() for t in faded)
    assert near < 0.05
