"""Pages in Debian's headless Chromium: every viewer draws all its points, nothing errs.

Skipped when /usr/bin/chromium is missing, unless XPOINT_REQUIRE_BROWSER=1 (CI), which turns the
skip into a failure.
"""

from __future__ import annotations

import os
import re

import pytest

import xpoint.testing.explanations as se
from xpoint.reports import browser

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module", autouse=True)
def chromium():
    exe = browser.find_chromium()
    if exe is None:
        if os.environ.get("XPOINT_REQUIRE_BROWSER") == "1":
            pytest.fail(
                "XPOINT_REQUIRE_BROWSER=1 but Chromium is not installed (apt-get install chromium)"
            )
        pytest.skip("Chromium is not installed (/usr/bin/chromium)")
    return exe


def _expected_counts(html: str) -> list[int]:
    return [
        int(n)
        for n in re.findall(
            r'<figure class="xp-viewer[^"]*" id="[^"]+" '
            r'data-points="(\d+)"',
            html,
        )
    ]


def test_explanation_page_draws_every_viewer(tmp_path):
    from xpoint.reports.explanation_page import write_explanation_files

    expl = se.make_explanation(m=1500, n_examples=2, name="</script><b>mug</b>")
    page = write_explanation_files(expl, tmp_path, png=False)["html"]
    expected = _expected_counts(page.read_text())
    assert expected[0] == 1500 and len(expected) > 3
    check = browser.check_page(page)
    assert check.console_errors == []
    assert check.drawn == expected
    assert check.title == "</script><b>mug</b>: xpoint explanation"


def test_report_pages_draw_every_viewer(tmp_path):
    from xpoint.testing import make_tiny_checkpoint

    se.write_mugs(tmp_path / "val.h5", 2, 128, seed=3)
    make_tiny_checkpoint(tmp_path / "tiny.pt")  # unprojected: the pages say so and still draw
    from xpoint.reports.report import build_report

    summary = build_report(tmp_path / "tiny.pt", tmp_path / "val.h5", tmp_path / "rep", png=False)
    for page in [summary.index, *sorted((tmp_path / "rep" / "shapes").glob("*.html"))]:
        check = browser.check_page(page)
        assert check.console_errors == [], page
        assert check.drawn == _expected_counts(page.read_text()), page
    shape_page = next((tmp_path / "rep" / "shapes").glob("*.html"))
    assert browser.check_page(shape_page).drawn[0] == 128


def test_errors_in_a_page_are_reported(tmp_path):
    """The check can fail: a viewer with broken data and a throwing script are caught."""
    from xpoint.reports.explanation_page import write_explanation_files

    page = write_explanation_files(se.make_explanation(m=100, n_examples=1), tmp_path, png=False)[
        "html"
    ]
    html = page.read_text()
    html = html.replace('"coords":"', '"coords":"!!', 1)  # not base64: atob throws
    html = html.replace("</body>", "<script>console.error('boom from the page')</script></body>")
    page.write_text(html)
    check = browser.check_page(page)
    assert check.drawn[0] == -1  # that viewer never drew
    assert [n for n in check.drawn if n != -1] == [512] * 3  # the training examples still draw
    assert any("boom from the page" in e for e in check.console_errors)
    assert any(
        e.startswith("viewer v-input: InvalidCharacterError") and "atob" in e
        for e in check.console_errors
    )
    # the viewers sharing its coordinates say why they cannot draw
    assert (
        "viewer v-a0-p0-input: Error: viewer v-a0-p0-input: no coordinates from v-input"
        in check.console_errors
    )


def test_screenshot(tmp_path):
    import matplotlib.image as mpimg

    from xpoint.reports.explanation_page import write_explanation_files

    page = write_explanation_files(se.make_explanation(m=300, n_examples=1), tmp_path, png=False)[
        "html"
    ]
    shot = browser.screenshot(page, tmp_path / "shot.png", size=(800, 600))
    img = mpimg.imread(shot)
    assert img.shape[:2] == (600, 800)
    assert img[..., :3].std() > 0.05


def test_uncaught_errors_before_the_viewer_script_are_caught_from_the_log(tmp_path):
    page = tmp_path / "early.html"
    page.write_text(
        "<html><head><title>t</title><script>throw new Error('thrown early')"
        "</script></head><body></body></html>"
    )
    check = browser.check_page(page)
    assert len(check.console_errors) == 1 and "thrown early" in check.console_errors[0]


def test_missing_page_is_a_clear_error(tmp_path):
    with pytest.raises(browser.BrowserError, match="no such page"):
        browser.check_page(tmp_path / "nope.html")


def test_log_parsing():
    log = (
        '[1:2:ERROR:CONSOLE(12)] "Uncaught TypeError: x is undefined", source: file:///a (12)\n'
        '[1:2:INFO:CONSOLE(3)] "hello", source: file:///a (3)\n'
        "[1:2:WARNING:gpu_init.cc] something\n"
        '[3:3:1213/092814.18:INFO:CONSOLE:1] "Uncaught Error: early", source: file:///b (1)\n'
        '[3:3:1213/092814.19:INFO:CONSOLE:1] "a log line", source: file:///b (1)\n'
    )
    lines = log.splitlines()
    assert browser.console_errors_from_log(log) == [lines[0], lines[3]]
    dom = (
        '<html><head><title>a &amp; b</title></head><body><canvas data-drawn-points="5">'
        '</canvas><canvas></canvas><pre id="xp-errors" data-count="1">bad &lt;thing&gt;\n'
        "</pre></body></html>"
    )
    check = browser.parse_dom(dom)
    assert (check.drawn, check.console_errors, check.title) == ([5, -1], ["bad <thing>"], "a & b")


_PROBE = """<script>
window.addEventListener("load", function () {
  var screen = 800, out = {cards: 0, thumbs: 0, verdicts: 0, firstSection: ""};
  document.querySelectorAll(".xp-shape-card").forEach(function (card) {
    var r = card.getBoundingClientRect();
    if (r.top < screen && r.bottom > 0) {
      out.cards += 1;
      var img = card.querySelector("img.xp-thumb");
      if (img && img.complete && img.naturalWidth > 0 && img.getBoundingClientRect().top < screen)
        out.thumbs += 1;
    }
  });
  document.querySelectorAll(".xp-verdict").forEach(function (v) {
    if (v.offsetParent !== null && v.getBoundingClientRect().top < screen) out.verdicts += 1;
  });
  var first = document.querySelector("main section");
  out.firstSection = first ? first.id : "";
  document.title = JSON.stringify(out);
});
</script></body>"""


def _first_screen(page):
    """What the first 800 px of `page` show in Chromium (1280 px wide): shape cards, loaded
    thumbnails among them, visible verdicts, the first section's id."""
    import json

    probe = page.with_name(f"probe-{page.name}")
    probe.write_text(page.read_text().replace("</body>", _PROBE, 1))
    check = browser.check_page(probe)
    assert check.console_errors == []
    return json.loads(check.title)


def test_report_index_opens_with_shapes_and_their_thumbnails(tmp_path):
    from xpoint.reports.report import build_report
    from xpoint.testing import make_tiny_checkpoint

    se.write_mugs(tmp_path / "val.h5", 8, 128, seed=5)
    make_tiny_checkpoint(tmp_path / "tiny.pt")
    summary = build_report(tmp_path / "tiny.pt", tmp_path / "val.h5", tmp_path / "rep", workers=0)
    seen = _first_screen(summary.index)
    assert seen["firstSection"] == "shapes"
    assert seen["cards"] >= 4 and seen["thumbs"] == seen["cards"], seen
    # the probe can tell: without PNGs the cards have no thumbnails
    bare = build_report(tmp_path / "tiny.pt", tmp_path / "val.h5", tmp_path / "bare", png=False)
    seen = _first_screen(bare.index)
    assert seen["cards"] >= 4 and seen["thumbs"] == 0, seen


def test_audit_page_shows_verdicts_on_its_first_screen(tmp_path):
    from xpoint.checkpoint import load_model
    from xpoint.data.h5 import ShapeDataset
    from xpoint.explain.audit import AuditThresholds, audit_model
    from xpoint.reports.audit_page import write_audit_files
    from xpoint.testing import make_tiny_checkpoint

    se.write_mugs(tmp_path / "val.h5", 4, 128, seed=6)
    model, ckpt = load_model(make_tiny_checkpoint(tmp_path / "tiny.pt"))
    result = audit_model(
        model, ShapeDataset(tmp_path / "val.h5"), ckpt=ckpt, top_k=2, stability=False,
        thresholds=AuditThresholds(max_dead=0),
    )  # fmt: skip
    page = write_audit_files(result, tmp_path / "audit")["html"]
    seen = _first_screen(page)
    assert seen["firstSection"] == "verdict"
    assert seen["verdicts"] >= 3, seen
