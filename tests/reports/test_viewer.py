"""The viewer's HTML snippet: embedded data, escaping, layers, validation."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from xpoint.affordances import CLASS_NAMES
from xpoint.reports import viewer
from xpoint.reports.figures import AFFORDANCE_COLORS, HEAT_STOPS


def _payload(html: str) -> dict:
    m = re.search(r'<script type="application/json" class="xp-data">(.*?)</script>', html, re.S)
    assert m, "no data block"
    return json.loads(m.group(1))


def test_float32_roundtrip_is_exact():
    a = np.random.default_rng(0).normal(size=(17, 3)).astype(np.float32)
    np.testing.assert_array_equal(viewer.decode_f32(viewer.encode_f32(a)), a.ravel())


def test_json_for_script_cannot_close_the_block_and_stays_valid():
    hostile = {
        "name": "</script><img src=x onerror=alert(1)> & <!-- \u2028",
        "x": float("nan"),
        "y": [np.float32(1.5), float("inf")],
    }
    text = viewer.json_for_script(hostile)
    assert "<" not in text and ">" not in text and "&" not in text and "\u2028" not in text
    back = json.loads(text)
    assert back == {"name": hostile["name"], "x": None, "y": [1.5, None]}


def test_viewer_block_embeds_coords_and_layers():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(40, 3)).astype(np.float32)
    classes = rng.integers(0, 19, size=40)
    heat = rng.random(40)
    mask = heat > 0.5
    html = viewer.viewer_block(
        "v-1",
        pts,
        {
            "pred": (classes, "affordance"),
            "heat": (heat, "heatmap"),
            "patch": viewer.Layer(mask, "mask", labels=("rest", "patch")),
        },
        title="a <b>shape</b>",
    )
    assert 'data-points="40"' in html
    assert "a &lt;b&gt;shape&lt;/b&gt;" in html and "<b>" not in html
    data = _payload(html)
    assert data["n"] == 40
    np.testing.assert_array_equal(viewer.decode_f32(data["coords"]).reshape(-1, 3), pts)
    layers = {layer["name"]: layer for layer in data["layers"]}
    assert [layer["kind"] for layer in data["layers"]] == ["affordance", "heatmap", "mask"]
    np.testing.assert_array_equal(viewer.decode_f32(layers["pred"]["values"]), classes)
    np.testing.assert_allclose(viewer.decode_f32(layers["heat"]["values"]), heat, rtol=1e-6)
    assert layers["heat"]["vmin"] == 0.0
    assert layers["heat"]["vmax"] == pytest.approx(heat.max())
    np.testing.assert_array_equal(viewer.decode_f32(layers["patch"]["values"]), mask)
    assert layers["patch"]["labels"] == ["rest", "patch"]


def test_marks_accept_masks_or_indices():
    pts = np.zeros((6, 3), np.float32)
    a = _payload(viewer.viewer_block("a", pts, {"h": viewer.Layer(np.arange(6.0), mark=[1, 4])}))
    b = _payload(
        viewer.viewer_block(
            "b",
            pts,
            {
                "h": viewer.Layer(
                    np.arange(6.0), mark=np.array([0, 1, 0, 0, 1, 0], bool), mark_style="cross"
                )
            },
        )
    )
    np.testing.assert_array_equal(viewer.decode_f32(a["layers"][0]["mark"]), [0, 1, 0, 0, 1, 0])
    assert a["layers"][0]["mark"] == b["layers"][0]["mark"]
    assert b["layers"][0]["markStyle"] == "cross"


def test_nan_heat_values_are_drawn_as_the_minimum():
    pts = np.zeros((3, 3), np.float32)
    data = _payload(viewer.viewer_block("v", pts, {"h": (np.array([np.nan, 1.0, 2.0]), "heatmap")}))
    np.testing.assert_array_equal(viewer.decode_f32(data["layers"][0]["values"]), [0, 1, 2])


def test_large_clouds_are_subsampled_consistently():
    pts = np.random.default_rng(2).normal(size=(500, 3)).astype(np.float32)
    heat = np.arange(500.0)
    html = viewer.viewer_block("v", pts, {"h": (heat, "heatmap")}, title="big", max_points=100)
    data = _payload(html)
    coords = viewer.decode_f32(data["coords"]).reshape(-1, 3)
    values = viewer.decode_f32(data["layers"][0]["values"]).astype(int)
    assert data["n"] == 100 and data["source_points"] == 500
    np.testing.assert_array_equal(coords, pts[values])  # each value stays with its point
    assert "showing 100 of 500 points" in html


def test_coords_from_reuses_another_viewers_coordinates():
    pts = np.ones((5, 3), np.float32)
    data = _payload(
        viewer.viewer_block("v2", pts, {"h": (np.zeros(5), "heatmap")}, coords_from="v1")
    )
    assert "coords" not in data and data["coordsFrom"] == "v1"


@pytest.mark.parametrize(
    "args, message",
    [
        (("1bad", np.zeros((2, 3)), {"h": (np.zeros(2), "heatmap")}), "viewer id"),
        (("v", np.zeros((2, 2)), {"h": (np.zeros(2), "heatmap")}), r"\(N, 3\)"),
        (("v", np.zeros((2, 3)), {}), "at least one layer"),
        (("v", np.zeros((2, 3)), {"h": (np.zeros(3), "heatmap")}), "3 values for 2 points"),
        (("v", np.zeros((2, 3)), {"h": (np.zeros(2), "rainbow")}), "kind"),
    ],
)
def test_bad_viewers_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        viewer.viewer_block(*args)


def test_page_config_shares_the_figure_palette():
    block = viewer.viewer_config_block()
    cfg = json.loads(re.search(r">(.*)</script>", block).group(1))
    assert cfg["palette"] == list(AFFORDANCE_COLORS)
    assert cfg["classes"] == list(CLASS_NAMES)
    assert cfg["heat"] == list(HEAT_STOPS)


def test_assets_are_shipped_and_safe_to_inline():
    js, css = viewer.viewer_js(), viewer.page_css()
    assert "data-drawn-points" in js and "xp-viewer-config" in js
    assert "</script" not in js.lower()
    assert "http://" not in js + css and "https://" not in js + css
    assert "figure.xp-viewer" in css
