"""PNG figures: the camera, depth order, colours, and the explanation figure's files."""

from __future__ import annotations

import numpy as np
import pytest

import xpoint.testing.explanations as se
from xpoint.affordances import CLASS_NAMES, NO_LABEL_INDEX
from xpoint.reports import figures


def _axes():
    fig = figures._new_figure(3, 3)
    return fig, fig.add_subplot()


@pytest.mark.parametrize("view", [(0.0, 0.0), (25.0, 30.0), (-40.0, 200.0), (89.0, -75.0)])
def test_camera_rotation_is_a_rotation(view):
    r = figures.camera_rotation(view)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_front_view_keeps_y_up_and_x_right():
    pts = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, -1.0, -1.0]])
    cam = figures.project_points(pts, view=(0.0, 0.0))
    centre = (pts.min(0) + pts.max(0)) / 2
    np.testing.assert_allclose(cam, pts - centre, atol=1e-12)


def test_elevation_looks_from_above():
    # a point on top and in front comes nearer to the viewer than one on the bottom
    top, bottom = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])
    cam = figures.project_points(np.stack([top, bottom]), view=(30.0, 0.0))
    assert cam[0, 2] > cam[1, 2]


def test_points_are_drawn_far_to_near():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3))
    values = rng.random(300)
    fig, ax = _axes()
    coll = figures.render_cloud(ax, pts, values=values, view=(20.0, 40.0), depth_shade=0.0)
    cam = figures.project_points(pts, view=(20.0, 40.0))
    order = np.argsort(cam[:, 2], kind="stable")
    np.testing.assert_allclose(coll.get_offsets(), cam[order, :2])
    # colours follow their points through the sort
    expected = figures.heat_cmap()((values - values.min()) / np.ptp(values))
    np.testing.assert_allclose(coll.get_facecolors(), expected[order], atol=1e-6)


def test_equal_aspect_and_no_decoration():
    fig, ax = _axes()
    figures.render_cloud(ax, np.array([[0, 0, 0], [4.0, 1.0, 0]]), view=(0.0, 0.0))
    assert ax.get_aspect() == 1.0
    assert ax.get_xlim() == ax.get_ylim()
    assert not ax.axison


def test_highlight_and_unfamiliar_are_drawn_on_top():
    pts = np.random.default_rng(1).normal(size=(50, 3))
    unfamiliar = np.zeros(50, dtype=bool)
    unfamiliar[:7] = True
    fig, ax = _axes()
    figures.render_cloud(ax, pts, highlight=[3, 4, 5], unfamiliar=unfamiliar)
    sizes = [len(c.get_offsets()) for c in ax.collections]
    assert sizes == [50, 7, 3]


def test_large_clouds_are_subsampled_but_keep_the_highlight():
    pts = np.random.default_rng(2).normal(size=(5000, 3))
    fig, ax = _axes()
    coll = figures.render_cloud(ax, pts, highlight=np.arange(4990, 5000), max_points=1000)
    assert 1000 <= len(coll.get_offsets()) <= 1010
    assert len(ax.collections[-1].get_offsets()) == 10


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"values": np.zeros(4)}, "values"),
        ({"colors": np.zeros((5, 2))}, "colors"),
        ({"highlight": np.zeros(3, dtype=bool)}, "highlight"),
        ({"highlight": [9]}, "highlight"),
    ],
)
def test_bad_arguments_name_the_problem(kwargs, message):
    fig, ax = _axes()
    with pytest.raises(ValueError, match=message):
        figures.render_cloud(ax, np.zeros((5, 3)), **kwargs)


def test_palette_has_nineteen_distinct_colours_and_grey_for_no_label():
    assert len(figures.AFFORDANCE_COLORS) == len(CLASS_NAMES) == 19
    assert len(set(figures.AFFORDANCE_COLORS)) == 19
    rgb = figures.affordance_rgb(np.array([0, NO_LABEL_INDEX, 99, -1]))
    grey = figures.hex_to_rgb(figures.AFFORDANCE_COLORS[NO_LABEL_INDEX])
    np.testing.assert_allclose(rgb[1:], [grey] * 3)
    assert np.ptp(grey) < 0.05  # a grey: equal channels


def test_label_classes_argmax_and_no_label_below_half():
    labels = np.zeros((3, 18))
    labels[0, 4] = 0.9
    labels[1, 2], labels[1, 7] = 0.6, 0.8
    labels[2, 5] = 0.4
    np.testing.assert_array_equal(figures.label_classes(labels), [4, 7, NO_LABEL_INDEX])


def test_explanation_png_has_the_layout_size(tmp_path):
    import matplotlib.image as mpimg

    expl = se.make_explanation(m=2048)
    path = tmp_path / "explanation.png"
    seconds = figures.render_explanation_png(expl, path, dpi=40)
    assert seconds > 0
    img = mpimg.imread(path)
    rows = 1 + len(expl.data["affordances"])
    assert img.shape[:2] == (
        round(rows * (figures._PANEL + figures._ROW_TITLE) * 40),
        round(4 * figures._PANEL * 40),
    )
    assert img[..., :3].std() > 0.05  # something was drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["explanation.png"]  # no temp file left


def _texts(fig) -> str:
    out = []
    for sub in [fig, *fig.subfigs]:
        out += [t.get_text() for t in sub.texts]
        for legend in sub.legends:
            out += [t.get_text() for t in legend.get_texts()]
        for ax in sub.axes:
            out += [ax.get_title()] + [t.get_text() for t in ax.texts]
    return "\n".join(out)


def test_explanation_figure_shows_sentences_and_example_captions():
    expl = se.make_explanation(m=256)
    text = _texts(figures.explanation_figure(expl))
    assert "This my mug can grasp like these" in text
    ex = expl.examples[0][0]
    assert f"{ex.category} {ex.shape_id} (a={ex.activation:.3g})" in text
    assert "ground truth" in text


def test_unprojected_explanation_says_it_has_no_training_examples():
    expl = se.make_explanation(m=256, projected=False, labelled=False)
    text = _texts(figures.explanation_figure(expl))
    assert "no training examples" in text
    assert "ground truth" not in text


def test_no_affordance_predicted_is_said(tmp_path):
    expl = se.make_explanation(m=256)
    expl.data["affordances"] = []
    assert "no affordance predicted" in _texts(figures.explanation_figure(expl))


def test_single_panel_png_with_colour_bar(tmp_path):
    import matplotlib.image as mpimg

    pts = np.random.default_rng(3).normal(size=(100, 3))
    figures.render_values_png(
        pts, tmp_path / "a.png", "heat", values=np.arange(100.0), colorbar=True, dpi=40
    )
    assert mpimg.imread(tmp_path / "a.png").shape[:2] == (round(2.8 * 40), round(2.5 * 1.25 * 40))


# ---------------------------------------------------------------------------- against the oracle


def _pixels(path) -> np.ndarray:
    import matplotlib.image as mpimg

    return np.round(mpimg.imread(path)[..., :3] * 255.0)


def _assert_looks_the_same(old_path, new_path, titled: bool = True) -> None:
    """Same size; on average under one grey level apart, and only marker edges differ."""
    old, new = _pixels(old_path), _pixels(new_path)
    assert old.shape == new.shape
    diff = np.abs(old - new).max(axis=-1)
    assert diff.mean() < 1.0, diff.mean()
    assert (diff > 48).mean() < 0.003, (diff > 48).mean()
    assert (diff == 0).mean() > 0.85
    # texts are drawn by the same matplotlib code at the same places: the band of the first
    # row's title is exact
    assert (diff[:20] == 0).all()
    assert (old[:20] < 128).any() == titled


@pytest.mark.parametrize(
    "kwargs", [{"m": 2048}, {"m": 300, "projected": False, "labelled": False, "name": "scan #2"}]
)
def test_explanation_png_looks_like_the_axes_rendering(tmp_path, kwargs):
    from xpoint.testing import figures_reference as reference

    expl = se.make_explanation(**kwargs)
    reference.render_explanation_png(expl, tmp_path / "old.png")
    figures.render_explanation_png(expl, tmp_path / "new.png")
    _assert_looks_the_same(tmp_path / "old.png", tmp_path / "new.png")


def test_report_pngs_look_like_the_axes_rendering(tmp_path):
    from xpoint.testing import figures_reference as reference

    expl = se.make_explanation(m=1024)
    aff = expl.data["affordances"][0]
    for mod, tag in ((reference, "old"), (figures, "new")):
        mod.render_prediction_png(expl, tmp_path / f"{tag}-prediction.png")
        mod.render_affordance_png(expl, aff, tmp_path / f"{tag}-affordance.png")
        ex = expl.examples[0][0]
        mod.render_values_png(
            ex.coords, tmp_path / f"{tag}-values.png", "Mug s1, point 3", values=ex.heatmap,
            highlight=ex.patch,
        )  # fmt: skip
    for name in ("prediction", "affordance", "values"):
        _assert_looks_the_same(
            tmp_path / f"old-{name}.png", tmp_path / f"new-{name}.png", name != "values"
        )


def test_no_affordance_row_looks_like_the_axes_rendering(tmp_path):
    from xpoint.testing import figures_reference as reference

    expl = se.make_explanation(m=256)
    expl.data["affordances"] = []
    reference.render_explanation_png(expl, tmp_path / "old.png")
    figures.render_explanation_png(expl, tmp_path / "new.png")
    _assert_looks_the_same(tmp_path / "old.png", tmp_path / "new.png")


def test_dollar_signs_are_drawn_as_text_not_mathtext(tmp_path):
    expl = se.make_explanation(m=256, name="$\\frac{1}{0}$ and $$")
    expl.data["affordances"][0]["sentence"] = "This $mug$ can grasp $"
    ex = expl.examples[0][0]
    ex.shape_id, ex.category = "$a_b$", "$Mug"
    figures.render_explanation_png(expl, tmp_path / "e.png")
    text = _texts(figures.explanation_figure(expl))
    assert "$\\frac{1}{0}$ and $$" in text
    assert "$Mug $a_b$" in text


def test_heat_colors_equal_the_matplotlib_colour_map():
    t = np.concatenate([np.linspace(0.0, 1.0, 1001), [0.0, 1.0, 0.5, 255 / 256, 1 / 256]])
    np.testing.assert_allclose(figures.heat_colors(t), figures.heat_cmap()(t), atol=1e-12)


def test_thumbnail_is_a_small_png_of_the_cloud():
    import io

    from PIL import Image

    expl = se.make_explanation(m=2048)
    data = figures.render_thumbnail(
        expl.points, colors=figures.affordance_rgb(expl.predicted), size=64
    )
    image = np.asarray(Image.open(io.BytesIO(data)))
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert image.shape == (64, 64, 3)
    ink = image.min(axis=-1) < 200
    assert 0.05 < ink.mean() < 0.8  # the mug covers part of the square
    assert ink[0].sum() == ink[-1].sum() == 0  # with a white margin
    # the handle's colour (grasp) is on the side it is in the panel
    heat = figures.thumbnail_image(expl.points, values=expl.heatmaps[0], size=48)
    assert heat.shape == (48, 48, 3)
    assert figures.render_thumbnail(expl.points, size=32) == figures.render_thumbnail(
        expl.points, size=32
    )


def test_thumbnail_rejects_tiny_sizes():
    with pytest.raises(ValueError, match="size"):
        figures.thumbnail_image(np.zeros((5, 3)), size=2)


def test_cached_texts_give_the_same_pixels(tmp_path):
    figures._TEXT_CACHE.clear()
    a, b = se.make_explanation(m=512, seed=0), se.make_explanation(m=700, seed=1, name="other")
    figures.render_explanation_png(a, tmp_path / "a1.png")  # draws every text
    figures.render_explanation_png(b, tmp_path / "b.png")  # reuses the captions they share
    assert figures._TEXT_CACHE  # something was kept
    figures.render_explanation_png(a, tmp_path / "a2.png")  # every text from the cache
    np.testing.assert_array_equal(_pixels(tmp_path / "a1.png"), _pixels(tmp_path / "a2.png"))
    figures._TEXT_CACHE.clear()
    figures.render_explanation_png(b, tmp_path / "b2.png")
    np.testing.assert_array_equal(_pixels(tmp_path / "b.png"), _pixels(tmp_path / "b2.png"))


def test_explanation_figure_draws_its_texts_once(tmp_path):
    expl = se.make_explanation(m=512)
    fig = figures.explanation_figure(expl)
    figures.save_figure(fig, tmp_path / "fig.png")
    figures.render_explanation_png(expl, tmp_path / "direct.png")
    diff = np.abs(_pixels(tmp_path / "fig.png") - _pixels(tmp_path / "direct.png"))
    assert diff.max(axis=-1).mean() < 0.5


def test_the_drawing_warm_up_changes_no_pixel_and_leaves_the_text_cache(tmp_path):
    """A rendering process draws a throwaway figure before its first shape: that figure must
    neither change what is drawn next nor stay in the text cache."""
    figures._TEXT_CACHE.clear()
    expl = se.make_explanation(m=512, seed=0)
    figures.render_explanation_png(expl, tmp_path / "before.png")
    kept = list(figures._TEXT_CACHE)
    figures.warm_up_drawing()
    assert list(figures._TEXT_CACHE) == kept
    figures._TEXT_CACHE.clear()
    figures.render_explanation_png(expl, tmp_path / "after.png")
    assert (tmp_path / "before.png").read_bytes() == (tmp_path / "after.png").read_bytes()
