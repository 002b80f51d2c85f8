"""`xpoint report`: pages, PNGs, metrics, resumability, --overwrite, --no-png, folders, CLI.

The report's survival (kills, links, locks, failures) is tested in test_report_survival.py."""

from __future__ import annotations

import json
import re
from html import unescape
from pathlib import Path

import numpy as np
import pytest

import xpoint.testing.explanations as se
from xpoint.affordances import AFFORDANCES
from xpoint.errors import UsageError
from xpoint.reports import report, report_metrics

HOSTILE = "</script><img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny projected checkpoint (128 points) and a labelled val split of 3 mugs."""
    from xpoint.cli import main
    from xpoint.testing import make_tiny_checkpoint

    root = tmp_path_factory.mktemp("report")
    se.write_mugs(root / "train.h5", 6, 128, seed=1)
    se.write_mugs(root / "val.h5", 3, 128, seed=2, shape_ids=["a1", HOSTILE, "c3"])
    make_tiny_checkpoint(root / "tiny.pt")
    assert (
        main(
            [
                "project",
                str(root / "tiny.pt"),
                "--data",
                str(root / "train.h5"),
                "--out",
                str(root / "proj.pt"),
                "--top-k",
                "2",
                "-q",
            ]
        )
        == 0
    )
    return root


def _inodes(folder: Path) -> dict[str, int]:
    return {
        str(p.relative_to(folder)): p.stat().st_ino
        for p in folder.rglob("*")
        if p.is_file() and p.parent.name != "assets"
    }


@pytest.fixture(scope="module")
def built(setup, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "rep"
    summary = report.build_report(setup / "proj.pt", setup / "val.h5", out, workers=1)
    return summary, out


def test_report_writes_index_pages_and_pngs(built):
    summary, out = built
    assert (summary.total, summary.rendered, summary.skipped, summary.failed) == (3, 3, 0, [])
    assert summary.index == out / "index.html" and summary.index.is_file()
    assert sorted(p.name for p in (out / "assets").iterdir()) == ["style.css", "viewer.js"]
    pages = sorted((out / "shapes").glob("*.html"))
    assert len(pages) == 3
    for page in pages:
        folder = page.with_suffix("")
        data = json.loads((folder / "explanation.json").read_text())
        pngs = sorted(p.name for p in folder.glob("*.png"))
        assert pngs == sorted(
            ["prediction.png", "thumbnail.png"]
            + [f"affordance-{i + 1}-{a['name']}.png" for i, a in enumerate(data["affordances"])]
        )
        html = page.read_text()
        se.assert_offline(html)
        assert '<script src="../assets/viewer.js">' in html
        assert "prediction.png" in html and 'data-points="128"' in html
        assert "Prediction vs ground truth" in html
        shown = re.search(r'<pre class="xp-json">(.*?)</pre>', html, re.S)
        assert shown is not None  # the page shows explanation.json as written
        assert unescape(shown.group(1)) + "\n" == (folder / "explanation.json").read_text()
        assert (folder / "done.json").is_file()
    index = summary.index.read_text()
    se.assert_offline(index)
    for page in pages:
        assert f'href="shapes/{page.name}"' in index
        assert f'src="shapes/{page.stem}/thumbnail.png"' in index
    assert "Metrics per affordance" in index and 'href="prototypes.html"' in index
    # the shapes come first: before the metrics, the gallery link and the provenance
    assert index.index('id="shapes"') < index.index('id="metrics"') < index.index('id="provenance"')
    assert (out / "xpoint-report.json").is_file()
    listed = set((out / "manifest.txt").read_text().split())
    written = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert written - listed == {"xpoint-report.json", ".xpoint-report.lock", "manifest.txt"}


def test_gallery_shows_every_projected_prototype(built, setup):
    import torch

    _, out = built
    ckpt = torch.load(setup / "proj.pt", map_location="cpu", weights_only=True)
    projected = {
        r["prototype"]
        for r in ckpt["projection"]["prototypes"]
        if r.get("source") is not None or r.get("examples")
    }
    assert projected, "the fixture should project some prototypes"
    pngs = {int(p.stem.split("-")[1]) for p in (out / "prototypes").glob("prototype-*.png")}
    assert pngs == projected
    gallery = (out / "prototypes.html").read_text()
    se.assert_offline(gallery)
    for j in projected:
        assert f'src="prototypes/prototype-{j}.png"' in gallery


def test_metrics_match_the_benchmark_function(built, setup):
    """The index aggregates per-shape metrics; on the whole split that equals the benchmark
    function on the stacked predictions."""
    from xpoint.metrics import affordancenet_metrics

    _, out = built
    info = json.loads((out / "report.json").read_text())
    scores, targets = [], []
    for row in info["shapes"]:
        marker = json.loads((out / "shapes" / row["key"] / "done.json").read_text())
        assert marker["metrics"]["points"] == 128
    # recompute from the explanations' own probabilities
    from xpoint.checkpoint import load_model
    from xpoint.explain.explanation import explain_shape

    model, ckpt = load_model(setup / "proj.pt")
    for src in report.list_shapes(setup / "val.h5"):
        expl = explain_shape(model, ckpt, report.load_source(src), index=src.index)
        scores.append(expl.probabilities)
        targets.append(expl.labels)
    ref = affordancenet_metrics(np.stack(scores), np.stack(targets))
    for key in ("mAP", "mAUC", "mIoU", "MSE_mean"):
        # a batched forward pass may round differently from one shape at a time, and on a
        # split of a few 128-point shapes one point whose probability crosses an aIoU threshold
        # or swaps rank with a tie moves a metric by ~1e-4 (seen on an AVX-512 CPU without
        # AMX); an aggregation error would move it by far more
        assert info["metrics"][key] == pytest.approx(ref[key], rel=1e-3, abs=1e-5)
    assert info["metrics"]["skipped_classes"] == ref["skipped_classes"]


def test_aggregate_metrics_equals_stacked_benchmark_metrics():
    from xpoint.metrics import affordancenet_metrics

    rng = np.random.default_rng(0)
    s, n = 5, 64
    scores = rng.random((s, n, 18)).astype(np.float32)
    targets = (rng.random((s, n, 18)) < 0.2).astype(np.float32) * rng.random((s, n, 18))
    targets[:, :, 3] = 0.0  # absent everywhere
    targets[1, :, 5] = 1.0  # all positive in one shape: AUC undefined there
    expls = [se.make_explanation(m=n) for _ in range(s)]
    rows = []
    for i, e in enumerate(expls):
        e.probabilities, e.labels = scores[i], targets[i]
        rows.append(report_metrics.shape_metrics(e))
    got = report_metrics.aggregate_metrics(rows)
    ref = affordancenet_metrics(scores, targets)
    for key in ("mAP", "mAUC", "mIoU", "MSE_sum", "MSE_mean"):
        assert got[key] == pytest.approx(ref[key], rel=1e-12)
    for name in AFFORDANCES:
        for key in ("AP", "AUC", "aIoU", "MSE"):
            assert got["per_class"][name][key] == pytest.approx(
                ref["per_class"][name][key], rel=1e-12, nan_ok=True
            )
        assert got["per_class"][name]["samples"] == ref["per_class"][name]["samples"]
    assert got["skipped_classes"] == ref["skipped_classes"] == ["openable"]
    assert report_metrics.aggregate_metrics([]) is None


def test_rerun_skips_done_shapes_and_overwrite_renders_again(setup, tmp_path):
    out = tmp_path / "rep"
    first = report.build_report(setup / "proj.pt", setup / "val.h5", out, limit=2, workers=0)
    before = _inodes(out / "shapes")
    again = report.build_report(setup / "proj.pt", setup / "val.h5", out, limit=2, workers=0)
    assert (again.rendered, again.skipped) == (0, 2)
    assert _inodes(out / "shapes") == before  # not one file rewritten
    assert again.metrics["mIoU"] == pytest.approx(first.metrics["mIoU"])
    redo = report.build_report(
        setup / "proj.pt", setup / "val.h5", out, limit=2, overwrite=True, workers=0
    )
    assert (redo.rendered, redo.skipped) == (2, 0)
    after = _inodes(out / "shapes")
    assert set(after) == set(before)
    assert all(after[name] != ino for name, ino in before.items())  # every file replaced
    more = report.build_report(setup / "proj.pt", setup / "val.h5", out, png=False, workers=0)
    assert (more.rendered, more.skipped) == (1, 2)  # only the new shape
    other_k = report.build_report(
        setup / "proj.pt", setup / "val.h5", out, top_k=1, png=False, limit=1, workers=0
    )
    assert other_k.rendered == 1  # a different setting is not "done" (PNGs already were)


def test_no_png_writes_no_pictures(setup, tmp_path):
    out = tmp_path / "rep"
    summary = report.build_report(setup / "proj.pt", setup / "val.h5", out, png=False, workers=0)
    assert summary.rendered == 3
    assert not list(out.rglob("*.png"))
    gallery = (out / "prototypes.html").read_text()
    assert 'class="xp-viewer xp-small" id="g-' in gallery  # the gallery draws interactively
    assert "no picture (--no-png)" in (out / "index.html").read_text()
    page = next((out / "shapes").glob("*.html")).read_text()
    assert ".png" not in page and "xp-viewer" in page
    # a later run that wants PNGs renders the shapes again
    assert report.build_report(setup / "proj.pt", setup / "val.h5", out, workers=0).rendered == 3
    assert list((out / "shapes").rglob("prediction.png"))


def test_hostile_shape_ids_are_escaped_and_file_names_safe(built):
    _, out = built
    for path in out.rglob("*"):
        assert "<" not in path.name and ">" not in path.name and " " not in path.name
    index = (out / "index.html").read_text()
    assert HOSTILE not in index and "<img src=x" not in index
    assert HOSTILE in " ".join(se.parse_html(index).text)
    for page in (out / "shapes").glob("*.html"):
        assert HOSTILE not in page.read_text()


def test_safe_ids():
    assert report.safe_id("../../etc/passwd") == "etc-passwd"
    assert report.safe_id("Mug 1a2b") == "Mug-1a2b"
    assert report.safe_id("...") == "shape"
    assert report.safe_id(HOSTILE) == "script-img-src-x-onerror-alert-1"


def test_folder_of_shape_files(setup, tmp_path):
    shapes = tmp_path / "shapes"
    shapes.mkdir()
    rng = np.random.default_rng(5)
    pts, _ = se.mug(300, rng)
    np.save(shapes / "cup.npy", pts)
    np.savetxt(shapes / "cup.xyz", pts[:200])
    np.savetxt(shapes / "other mug.txt", pts[:150])
    (shapes / "notes.md").write_text("not a shape")
    assert [s.key for s in report.list_shapes(shapes)] == ["cup.npy", "cup.xyz", "other-mug"]
    out = tmp_path / "rep"
    summary = report.build_report(setup / "proj.pt", shapes, out, png=False, workers=0)
    assert (summary.rendered, summary.failed, summary.metrics) == (3, [], None)
    assert summary.passed_over == [{"file": "notes.md", "reason": "not a shape file (.md)"}]
    index = (out / "index.html").read_text()
    assert "Metrics per affordance" not in index
    assert "notes.md" in index and "not a shape file (.md)" in index
    page = (out / "shapes" / "cup.xyz.html").read_text()
    assert 'data-points="200"' in page and "Prediction vs ground truth" not in page


def test_an_unreadable_shape_fails_alone(setup, tmp_path):
    from xpoint.cli import main

    shapes = tmp_path / "shapes"
    shapes.mkdir()
    np.save(shapes / "good.npy", se.mug(200, np.random.default_rng(0))[0])
    (shapes / "bad.npy").write_bytes(b"this is not a numpy file")
    summary = report.build_report(setup / "proj.pt", shapes, tmp_path / "rep", png=False, workers=0)
    assert summary.rendered == 1
    assert [f["shape"] for f in summary.failed] == ["bad.npy"]
    assert summary.failed[0]["stage"] == "reading"
    assert "bad.npy" in summary.failed[0]["error"]
    assert "bad.npy" in (tmp_path / "rep" / "index.html").read_text()
    assert (
        main(
            [
                "report",
                str(setup / "proj.pt"),
                "--data",
                str(shapes),
                "--out",
                str(tmp_path / "rep"),
                "--no-png",
                "-q",
            ]
        )
        == 1
    )


def test_refuses_a_folder_that_is_not_a_report(setup, tmp_path):
    (tmp_path / "mine.txt").write_text("precious")
    with pytest.raises(UsageError, match="not an xpoint report"):
        report.build_report(setup / "proj.pt", setup / "val.h5", tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


@pytest.mark.parametrize(
    "kwargs, message",
    [({"workers": -1}, "workers"), ({"top_k": 0}, "top_k"), ({"limit": 0}, "limit")],
)
def test_bad_settings_are_usage_errors(setup, tmp_path, kwargs, message):
    with pytest.raises(UsageError, match=message):
        report.build_report(setup / "proj.pt", setup / "val.h5", tmp_path / "r", **kwargs)


def test_cli_prints_a_summary(setup, tmp_path, capsys):
    from xpoint.cli import main

    out = tmp_path / "rep"
    code = main(
        [
            "report",
            str(setup / "proj.pt"),
            "--data",
            str(setup / "val.h5"),
            "--out",
            str(out),
            "--limit",
            "1",
            "--no-png",
            "--top-k",
            "2",
            "--workers",
            "0",
            "-q",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["shapes"], summary["rendered"], summary["skipped"]) == (1, 1, 0)
    assert summary["index"] == str(out / "index.html")
    assert (
        main(
            [
                "report",
                str(setup / "proj.pt"),
                "--data",
                str(setup / "val.h5"),
                "--out",
                str(out),
                "--workers",
                "-1",
                "-q",
            ]
        )
        == 2
    )
    assert (
        main(
            [
                "report",
                str(setup / "proj.pt"),
                "--data",
                str(tmp_path / "missing.h5"),
                "--out",
                str(out),
                "-q",
            ]
        )
        == 1
    )


@pytest.mark.slow
def test_parallel_workers_render_the_same_files(setup, built, tmp_path):
    _, serial = built
    out = tmp_path / "rep"
    summary = report.build_report(setup / "proj.pt", setup / "val.h5", out, workers=2, limit=2)
    assert summary.failed == []
    assert summary.rendered == 2
    keys = [s.key for s in report.list_shapes(setup / "val.h5", limit=2)]

    def files(root):
        return sorted(
            str(p.relative_to(root))
            for p in root.rglob("*")
            if p.is_file()
            and (
                p.parts[len(root.parts)] != "shapes"
                or any(p.name.startswith(k) or p.parent.name == k for k in keys)
            )
        )

    assert files(out) == files(serial)


def test_category_guess_and_orientation_reach_the_cards(setup, tmp_path):
    from xpoint.explain.explanation import explain_shape

    def explain(*args, **kwargs):
        expl = explain_shape(*args, **kwargs)
        expl.data["looks_like"] = [
            {"category": "Mug", "share": 0.62},
            {"category": "Vase", "share": 0.2},
        ]
        expl.data["orientation"] = {"asked": "auto", "up": "z", "uncertain": True}
        return expl

    out = tmp_path / "rep"
    report.build_report(
        setup / "proj.pt", setup / "val.h5", out, png=False, workers=0, limit=1, explain=explain
    )
    index = (out / "index.html").read_text()
    assert "looks like Mug 62%, Vase 20%" in " ".join(index.split())
    assert "up z" in index and "orientation uncertain" in index


def test_up_is_passed_to_the_explanation(setup, tmp_path):
    from xpoint.explain.explanation import explain_shape

    seen = []

    def explain(model, ckpt, shape, up="y", **kwargs):
        seen.append(up)
        return explain_shape(model, ckpt, shape, **kwargs)

    report.build_report(
        setup / "proj.pt", setup / "val.h5", tmp_path / "r", png=False, workers=0, limit=2,
        up="z", explain=explain,
    )  # fmt: skip
    assert seen == ["z", "z"]
    info = json.loads((tmp_path / "r" / "report.json").read_text())
    assert info["settings"]["up"] == "z"

    def no_up(model, ckpt, shape, index=None, top_k=3, device="cpu", seed=0):
        return explain_shape(model, ckpt, shape, index=index, top_k=top_k, device=device, seed=seed)

    with pytest.raises(UsageError, match="up: this version of xpoint.explain"):
        report.build_report(
            setup / "proj.pt", setup / "val.h5", tmp_path / "r2", up="z", explain=no_up, workers=0
        )
    assert not (tmp_path / "r2").exists()  # refused before anything is written
