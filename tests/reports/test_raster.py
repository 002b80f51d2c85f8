"""Rasterised markers: the vectorised compositing equals drawing splats one after the other."""

from __future__ import annotations

import numpy as np
import pytest

from xpoint.reports import raster


def _sequential(image, col, row, alpha, order, color):
    """The definition: dst = a src + (1 - a) dst, splat by splat in drawing order."""
    out = image.copy()
    h, w = out.shape[:2]
    for e in np.argsort(order, kind="stable"):
        if 0 <= col[e] < w and 0 <= row[e] < h:
            a = min(alpha[e], raster._OPAQUE)
            out[row[e], col[e]] = a * color[e] + (1.0 - a) * out[row[e], col[e]]
    return out


def test_composite_equals_sequential_drawing():
    rng = np.random.default_rng(0)
    e = 400
    image = rng.random((6, 7, 3))
    col, row = rng.integers(-1, 8, e), rng.integers(-1, 7, e)
    alpha = np.where(rng.random(e) < 0.3, 1.0, rng.random(e))
    order = rng.permutation(e)
    color = rng.random((e, 3))
    expected = _sequential(image, col, row, alpha, order, color)
    drawn = np.argsort(order, kind="stable")  # composite takes the splats in drawing order
    raster.composite(image, col[drawn], row[drawn], alpha[drawn], color[drawn])
    np.testing.assert_allclose(image, expected, atol=1e-9)


@pytest.mark.parametrize("radius", [0.5, 1.5, 4.0])
def test_a_disc_covers_its_area(radius):
    image = np.ones((20, 20, 3))
    raster.splat_discs(image, np.array([10.3]), np.array([9.6]), radius, np.zeros((1, 3)))
    ink = 1.0 - image[..., 0]
    assert ink.sum() == pytest.approx(min(np.pi * radius**2, 400), rel=0.06)
    assert ink[9, 10] == pytest.approx(min(1.0, np.pi * radius**2), rel=0.3)  # the centre
    assert ink[0].sum() == 0.0


def test_later_discs_cover_earlier_ones():
    image = np.ones((9, 9, 3))
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    raster.splat_discs(image, np.array([4.5, 4.5]), np.array([4.5, 4.5]), 2.0, colors)
    np.testing.assert_allclose(image[4, 4], [0.0, 0.0, 1.0], atol=1e-6)


def test_outlined_disc_has_a_dark_rim_and_its_colour_inside():
    image = np.ones((21, 21, 3))
    raster.splat_discs(
        image, np.array([10.5]), np.array([10.5]), 6.0, np.array([[1.0, 0.0, 0.0]]),
        edge_color=(0.0, 0.0, 0.0), edge_width=1.0,
    )  # fmt: skip
    np.testing.assert_allclose(image[10, 10], [1.0, 0.0, 0.0], atol=1e-6)
    assert image[10, 16].max() < 0.3  # on the rim (6 px right of the centre)


def test_cross_marks_its_diagonals_not_its_axes():
    image = np.ones((21, 21, 3))
    raster.splat_crosses(image, np.array([10.5]), np.array([10.5]), 5.0, 1.0, (0.0, 0.0, 0.0))
    assert image[10, 10, 0] < 0.2 and image[6, 6, 0] < 0.2 and image[14, 6, 0] < 0.2
    assert image[10, 14, 0] == 1.0 and image[14, 10, 0] == 1.0


def test_encode_png_round_trips():
    import io

    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 256, (7, 11, 3), dtype=np.uint8)
    rgb[:3] = 255
    data = raster.encode_png(rgb, dpi=100, text={"Software": "xpoint"})
    image = Image.open(io.BytesIO(data))
    np.testing.assert_array_equal(np.asarray(image), rgb)
    assert image.info["Software"] == "xpoint"
    assert image.info["dpi"] == pytest.approx((100, 100), abs=0.01)
    with pytest.raises(ValueError, match="image"):
        raster.encode_png(rgb[..., :2])
