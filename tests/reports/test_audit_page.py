"""audit.html is offline, escaped and holds its plots; `xpoint audit` writes its files, refuses to
overwrite, and exits 3 when a requested threshold fails."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

EVIL = '<script>alert("x")</script>&'


def _write_split(path: Path, shapes: int = 4, n: int = 128, seed: int = 0) -> Path:
    from xpoint.data.h5 import write_dataset

    rng = np.random.default_rng(seed)
    coords = rng.normal(size=(shapes, n, 3)).astype(np.float32)
    coords /= np.linalg.norm(coords, axis=-1, keepdims=True).max(axis=1, keepdims=True)
    labels = np.zeros((shapes, n, 18), np.float32)
    labels[..., 0] = coords[..., 0] > 0.2  # grasp
    labels[..., 1] = coords[..., 0] < -0.3  # contain
    part = np.where(coords[..., 0] > 0.2, 0, 1).astype(np.int64)
    ids = [EVIL] + [f"shape_{i}" for i in range(1, shapes)]
    return write_dataset(path, coords, labels, ids, ["Mug"] * shapes, part_id=part)


def _checkpoint(path: Path, duplicate: bool) -> Path:
    """A tiny untrained checkpoint; with `duplicate`, prototype 3 is a copy of prototype 0."""
    from xpoint.checkpoint import load_model, save_checkpoint
    from xpoint.testing import make_tiny_checkpoint, tiny_config

    make_tiny_checkpoint(path, seed=1)
    if duplicate:
        model, _ = load_model(path)
        protos = model.prototypes
        with torch.no_grad():
            protos.set_anchor(3, protos.anchors[0].clone())
            protos.set_mu_sigma(3, float(protos.mu[0]), float(protos.sigma[0]))
        save_checkpoint(path, model, tiny_config(seed=1))
    return path


@pytest.fixture(scope="module")
def audited(tmp_path_factory: pytest.TempPathFactory):
    from xpoint.checkpoint import load_model
    from xpoint.data.h5 import ShapeDataset
    from xpoint.explain.audit import AuditThresholds, audit_model

    tmp = tmp_path_factory.mktemp("audit_page")
    data = _write_split(tmp / "val.h5")
    model, ckpt = load_model(_checkpoint(tmp / "model.pt", duplicate=True))
    result = audit_model(
        model,
        ShapeDataset(data),
        ckpt=ckpt,
        top_k=3,
        thresholds=AuditThresholds(min_purity=0.2, max_duplicates=0),
    )
    return result, tmp


def test_page_is_offline_and_holds_three_plots(audited) -> None:
    from xpoint.reports.audit_page import render_audit_html

    result, _ = audited
    html = render_audit_html(result.table, result.summary, title="audit of <model>")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    assert "<link" not in html and "@import" not in html
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(uris) == 3  # purity, (mu, sigma), deletion / insertion
    for uri in uris:
        assert base64.b64decode(uri)[:8] == b"\x89PNG\r\n\x1a\n"
    for heading in ("Purity per affordance", "caps and rings", "Deletion and insertion"):
        assert heading in html


def test_page_escapes_strings_from_the_data(audited) -> None:
    from xpoint.reports.audit_page import render_audit_html

    result, _ = audited
    table = result.table.copy()
    table.loc[0, "top_shape"] = EVIL  # the data's shape ids reach the table
    html = render_audit_html(table, result.summary, title="audit of <model>")
    assert EVIL not in html and "<script>alert" not in html
    assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;&amp;" in html
    assert "audit of &lt;model&gt;" in html


def test_page_shows_the_verdict_and_every_prototype(audited) -> None:
    from xpoint.reports.audit_page import render_audit_html

    result, _ = audited
    html = render_audit_html(result.table, result.summary)
    assert "max_duplicates" in html and "xp-fail" in html  # prototype 3 duplicates 0
    rows = re.findall(r"<tr( class=\"xp-flag\")?>\s*<td class=\"num\">(\d+)</td>", html)
    assert sorted(int(j) for _, j in rows) == list(range(len(result.table)))


def test_summary_uses_human_labels_verdicts_and_says_what_good_looks_like(audited) -> None:
    from xpoint.reports.audit_page import render_audit_html
    from xpoint.reports.audit_verdicts import QUALITIES, summary_rows

    result, _ = audited
    html = render_audit_html(result.table, result.summary)
    section = html.split('id="summary"')[1].split("</section>")[0]
    rows = re.findall(r'<tr data-key="([^"]+)"><td>([^<]+)</td>', section)
    assert len(rows) >= 15
    for _key, label in rows:
        assert "_" not in label and " " in label  # a phrase, no raw key
    verdicts = re.findall(r'class="xp-verdict xp-(good|fair|poor)"', section)
    assert len(verdicts) >= 10
    assert section.count('class="xp-guide"') == len(rows)
    from markupsafe import escape

    guides = {q.path: str(escape(q.guide)) for q in QUALITIES}
    assert all(guides[k] in section for k, _ in rows)
    # the verdict follows the value: dead prototypes
    by_key = {r["key"]: r for r in summary_rows(result.summary)}
    dead = by_key["counts.dead"]
    assert dead["verdict"] == ("good" if dead["value"] == 0 else dead["verdict"])
    assert summary_rows({**result.summary, "counts": {**result.summary["counts"], "dead": 0}})
    purity = summary_rows({**result.summary, "means": {**result.summary["means"], "purity": 0.3}})
    assert {r["key"]: r["verdict"] for r in purity}["means.purity"] == "poor"
    glance = html.split('id="verdict"')[1].split("</section>")[0]
    assert "At a glance" in glance and "mean purity at least" in glance
    for plot in html.split('id="plots"')[1].split("</section>")[0].split("<h3>")[1:]:
        assert "<b>Good:</b>" in plot and "<b>Bad:</b>" in plot


def test_page_without_faithfulness_has_two_plots(audited) -> None:
    from xpoint.reports.audit_page import render_audit_html

    result, _ = audited
    summary = dict(result.summary, faithfulness=None)
    html = render_audit_html(result.table, summary)
    assert len(re.findall(r'src="data:image/png;base64,', html)) == 2


# --- the command -----------------------------------------------------------------------------


def test_cli_writes_files_and_exits_3_when_a_threshold_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from xpoint.cli import EXIT_AUDIT_FAILED, main

    data = _write_split(tmp_path / "val.h5")
    model = _checkpoint(tmp_path / "dup.pt", duplicate=True)
    common = [
        "audit",
        str(model),
        "--data",
        str(data),
        "--top-k",
        "3",
        "-q",
        "--faithfulness-shapes",
        "2",
    ]
    code = main([*common, "--max-duplicates", "0"])
    assert code == EXIT_AUDIT_FAILED == 3
    out_dir = tmp_path / "dup.audit"  # default: beside the model
    assert {p.name for p in out_dir.iterdir()} == {"audit.csv", "audit.json", "audit.html"}
    doc = json.loads((out_dir / "audit.json").read_text())
    assert doc["passed"] is False and doc["thresholds"][0]["name"] == "max_duplicates"
    assert doc["provenance"]["model_sha256"] and doc["counts"]["redundant"] >= 1
    header = (out_dir / "audit.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["prototype", "affordance", "class"] and "purity" in header
    assert "FAIL" in capsys.readouterr().out

    # the folder exists: refused without --overwrite (usage error), left as it was
    before = (out_dir / "audit.json").read_text()
    assert main([*common, "--max-duplicates", "5"]) == 2
    assert (out_dir / "audit.json").read_text() == before
    assert (
        main(
            [*common, "--max-duplicates", "5", "--overwrite", "--no-stability", "--no-faithfulness"]
        )
        == 0
    )
    assert json.loads((out_dir / "audit.json").read_text())["passed"] is True


def test_cli_passes_without_duplicates_and_rejects_bad_thresholds(tmp_path: Path) -> None:
    from xpoint.cli import main

    data = _write_split(tmp_path / "val.h5")
    model = _checkpoint(tmp_path / "plain.pt", duplicate=False)
    out = tmp_path / "out"
    args = [
        "audit",
        str(model),
        "--data",
        str(data),
        "--out",
        str(out),
        "-q",
        "--no-stability",
        "--no-faithfulness",
        "--no-suppression",
    ]
    assert main([*args, "--max-duplicates", "0"]) == 0
    assert (out / "audit.html").is_file()
    assert main([*args, "--min-purity", "1.5", "--overwrite"]) == 2
    assert (
        main(
            [
                "audit",
                str(model),
                "--data",
                str(tmp_path / "missing.h5"),
                "-q",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 1
    )
    assert not (tmp_path / "x").exists()
