"""explanation.json / .png / .html: offline, embeds what it claims, escapes hostile strings."""

from __future__ import annotations

import json

import numpy as np
import pytest

import xpoint.testing.explanations as se
from xpoint.reports.explanation_page import write_explanation_files
from xpoint.reports.viewer import decode_f32

HOSTILE = "</script><img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    expl = se.make_explanation(m=600, n_examples=2)
    out = tmp_path_factory.mktemp("expl")
    return expl, write_explanation_files(expl, out), out


def test_writes_the_three_files(written):
    import matplotlib.image as mpimg

    expl, files, out = written
    assert set(files) == {"json", "png", "html"}
    assert sorted(p.name for p in out.iterdir()) == [
        "explanation.html",
        "explanation.json",
        "explanation.png",
    ]
    assert mpimg.imread(files["png"]).ndim == 3


def test_json_is_strict_and_nan_safe(written):
    expl, files, _ = written

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    data = json.loads(files["json"].read_text(), parse_constant=refuse)
    assert data["input"]["name"] == expl.data["input"]["name"]
    assert data["affordances"][1]["unfamiliar_fraction"] is None  # NaN in the document
    assert data["affordances"][0]["prototypes"][0]["prototype"] == 0


def test_page_is_offline_and_self_contained(written):
    html = written[1]["html"].read_text()
    se.assert_offline(html)
    assert "<script src" not in html and '<link rel="stylesheet"' not in html
    assert 'src="data:image/png;base64,' in html
    assert 'id="xp-viewer-config"' in html


def test_page_embeds_the_data_it_claims(written):
    expl, files, _ = written
    viewers = se.page_viewers(se.parse_html(files["html"].read_text()))
    main = viewers["v-input"]
    np.testing.assert_array_equal(decode_f32(main["coords"]).reshape(-1, 3), expl.points)
    layers = {layer["name"]: decode_f32(layer["values"]) for layer in main["layers"]}
    np.testing.assert_array_equal(layers["predicted affordance"], expl.predicted)
    np.testing.assert_array_equal(layers["familiarity"], ~expl.familiar)
    np.testing.assert_allclose(
        layers["prototype 0 (grasp) activation"], expl.heatmaps[0], rtol=1e-6
    )
    assert "ground truth" in layers
    # per-prototype input viewers reuse the main viewer's coordinates, not a copy
    assert viewers["v-a0-p0-input"]["coordsFrom"] == "v-input"
    ex = expl.examples[0][1]
    block = viewers["v-a0-p0-e1"]
    np.testing.assert_array_equal(decode_f32(block["coords"]).reshape(-1, 3), ex.coords)
    patch = {layer["name"]: decode_f32(layer["values"]) for layer in block["layers"]}["patch"]
    assert set(np.flatnonzero(patch)) == set(ex.patch.tolist())


def test_the_page_shows_explanation_json_as_written(written):
    import html
    import re

    _, files, _ = written
    shown = re.search(r'<pre class="xp-json">(.*?)</pre>', files["html"].read_text(), re.S)
    assert shown is not None
    assert html.unescape(shown.group(1)) + "\n" == files["json"].read_text()


def test_page_shows_sentences_and_prototype_tables(written):
    expl, files, _ = written
    text = " ".join(se.parse_html(files["html"].read_text()).text)
    for aff in expl.data["affordances"]:
        assert aff["sentence"] in text
    assert "contribution" in text and "μ" in text and "σ" in text
    assert '"schema": "xpoint.explanation"' in text  # the JSON, pretty, in the page


def test_hostile_strings_are_escaped(tmp_path):
    expl = se.make_explanation(m=200, name=HOSTILE, shape_id_prefix=HOSTILE, n_examples=1)
    expl.examples[0][0].category = HOSTILE
    html = write_explanation_files(expl, tmp_path, png=False)["html"].read_text()
    assert HOSTILE not in html
    assert "<img src=x" not in html
    page = se.parse_html(html)
    assert not [t for t, a in page.tags if t == "img" and a.get("src") == "x"]
    assert all(
        attrs.get("class") != "xp-data" or HOSTILE not in body for attrs, body in page.scripts
    )  # no raw closing tag inside a data block
    assert HOSTILE in " ".join(page.text)  # shown as text
    titles = [a.get("aria-label") or "" for t, a in page.tags if t == "canvas"]
    assert any(HOSTILE in title for title in titles)  # attribute values unescape intact
    data = json.loads((tmp_path / "explanation.json").read_text())
    assert data["input"]["name"] == HOSTILE


def test_without_png_no_picture_is_written_or_embedded(tmp_path):
    files = write_explanation_files(se.make_explanation(m=200), tmp_path, png=False)
    assert "png" not in files and not (tmp_path / "explanation.png").exists()
    assert "data:image/png" not in files["html"].read_text()


def test_unprojected_model_says_it_has_no_training_examples(tmp_path):
    expl = se.make_explanation(m=200, projected=False, labelled=False)
    html = write_explanation_files(expl, tmp_path, png=False)["html"].read_text()
    text = " ".join(se.parse_html(html).text)
    assert "not projected" in text
    assert "No training examples" in text
    assert not [k for k in se.page_viewers(se.parse_html(html)) if "-e" in k.split("-p")[-1]]
    assert "ground truth" not in html.split('id="v-input"')[1].split("</figure>")[0]


def test_example_viewers_are_capped_and_the_page_says_so(tmp_path):
    from xpoint.reports.explanation_page import MAX_EXAMPLE_VIEWERS

    expl = se.make_explanation(m=100, n_examples=MAX_EXAMPLE_VIEWERS + 2)
    html = write_explanation_files(expl, tmp_path, png=False)["html"].read_text()
    viewers = se.page_viewers(se.parse_html(html))
    assert sum(1 for k in viewers if k.startswith("v-a0-p0-e")) == MAX_EXAMPLE_VIEWERS
    assert f"of its {MAX_EXAMPLE_VIEWERS + 2} training examples are shown" in html
