"""Point markers rasterised with NumPy into an RGB image, as matplotlib's Agg backend draws them.

A scatter plot of a few thousand points costs matplotlib an axes (ticks, spines, layout) and a
Python-level path per marker colour; here every marker becomes a few pixel *splats* (pixel,
coverage, colour) and all of them are composited in one vectorised pass, in painter's order:

    final(p) = bg(p) * prod_e (1 - a_e) + sum_e a_e c_e * prod_{e' drawn after e} (1 - a_e')

over the splats e that touch pixel p, which is exactly what drawing them one after the other
with `dst = a src + (1 - a) dst` gives. Coverage is antialiased (the distance of the pixel
centre to the marker's edge, clipped to [0, 1]; markers thinner than a pixel are rescaled so
that their total coverage is their area), so the result matches Agg's markers up to a fraction
of a grey level on average, with differences only on marker edges.

Coordinates are image pixels: x to the right, y *down*, pixel (row i, column j) covering
[j, j + 1] x [i, i + 1]. Sizes are in pixels (matplotlib's points times dpi / 72).

    img = np.ones((h, w, 3))
    splat_discs(img, x, y, radius=1.5, colors=rgb)             # filled circles ('o')
    splat_discs(img, x, y, 2.5, rgb, edge_color=(0, 0, 0), edge_width=0.7)   # outlined
    splat_crosses(img, x, y, half=1.2, width=0.8, color=(0.2, 0.2, 0.3), alpha=0.75)  # 'x'
"""

from __future__ import annotations

import numpy as np

_OPAQUE = 1.0 - 1e-7
"""Coverage is capped here so the transmittance can be accumulated in log space."""


def _window(x: np.ndarray, y: np.ndarray, reach: float) -> tuple[np.ndarray, ...]:
    """The (2r + 1)^2 pixels around each centre, r = ceil(reach): (M, W) column, row, dx, dy.

    dx, dy: pixel centre minus marker centre (float32).
    """
    r = int(np.ceil(reach))
    off = np.arange(-r, r + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    ox, oy = ox.reshape(-1), oy.reshape(-1)
    fx, fy = np.floor(x), np.floor(y)
    col = fx.astype(np.int64)[:, None] + ox[None, :]  # (M, W)
    row = fy.astype(np.int64)[:, None] + oy[None, :]
    dx = (ox + 0.5).astype(np.float32)[None, :] - (x - fx).astype(np.float32)[:, None]
    dy = (oy + 0.5).astype(np.float32)[None, :] - (y - fy).astype(np.float32)[:, None]
    return col, row, dx, dy


def _disc_coverage(dist: np.ndarray, radius: float) -> np.ndarray:
    """Antialiased coverage of a pixel whose centre is `dist` from a disc's centre."""
    return np.clip(radius + 0.5 - dist, 0.0, 1.0)


def _normalise(cov: np.ndarray, area: float) -> np.ndarray:
    """Scale each row (one marker) so its coverage sums to `area`, cap at 1.

    For markers thinner than a pixel, where the distance rule alone would cover a pixel fully.
    """
    total = cov.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(total > 0, np.minimum(area / np.maximum(total, 1e-12), 1.0), 0.0)
    return np.minimum(cov * scale, 1.0)


def composite(
    image: np.ndarray,
    col: np.ndarray,
    row: np.ndarray,
    alpha: np.ndarray,
    color: np.ndarray,
) -> None:
    """Composite splats into `image` (H, W, 3) in place; the splats come in drawing order
    (a later one lies over an earlier one).

    Args:
        col, row: (E,) pixel of each splat (outside the image: ignored).
        alpha: (E,) coverage times opacity in [0, 1].
        color: (E, 3) RGB in [0, 1].
    """
    h, w = image.shape[:2]
    ok = (alpha > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    if not ok.any():
        return
    # front to back within each pixel: reverse the drawing order, then a stable sort by pixel
    pix = (row[ok] * w + col[ok])[::-1]
    a = np.minimum(alpha[ok], _OPAQUE)[::-1]
    c = color[ok][::-1]
    srt = np.argsort(pix.astype(np.uint16 if h * w <= 1 << 16 else np.int64), kind="stable")
    pix, a, c = pix[srt], a[srt], c[srt]
    log_t = np.log1p(-a.astype(np.float64))
    cum = np.cumsum(log_t)
    start = np.ones(pix.shape[0], dtype=bool)
    start[1:] = pix[1:] != pix[:-1]
    group = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    base = cum[first] - log_t[first]  # log transmittance accumulated before each pixel
    weight = a * np.exp(cum - log_t - base[group])  # a_e times the transmittance in front of e
    uniq = pix[first]
    last = np.append(first[1:], pix.shape[0]) - 1
    through = np.exp(cum[last] - base)  # prod (1 - a) over the pixel's splats
    flat = image.reshape(-1, 3)
    size = uniq.shape[0]
    for ch in range(3):
        ink = np.bincount(group, weights=weight * c[:, ch], minlength=size)
        flat[uniq, ch] = flat[uniq, ch] * through + ink


def splat_discs(
    image: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    radius: float,
    colors: np.ndarray,
    edge_color: tuple[float, float, float] | None = None,
    edge_width: float = 0.0,
) -> None:
    """Draw filled discs (matplotlib marker 'o') in the order given (later on top).

    Args:
        image: (H, W, 3) float RGB, changed in place.
        x, y: (M,) centres in pixels.
        radius: disc radius in pixels.
        colors: (M, 3) face colours.
        edge_color, edge_width: an outline of this width (pixels) centred on the edge, drawn
            over each disc before the next disc (as Agg strokes a marker after filling it).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    m = x.shape[0]
    if m == 0:
        return
    colors = np.asarray(colors, dtype=np.float64)[:, :3]
    outer = radius + (edge_width / 2.0 if edge_color is not None else 0.0)
    col, row, dx, dy = _window(x, y, outer + 0.5)
    dist = np.hypot(dx, dy)
    face = _disc_coverage(dist, radius)
    if radius < 1.0:  # smaller than a pixel: the centre pixel is only partly covered
        face = _normalise(face, np.pi * radius * radius)
    face_rgb = np.broadcast_to(colors[:, None, :], (*col.shape, 3))
    if edge_color is None or edge_width <= 0:
        composite(image, col.ravel(), row.ravel(), face.ravel(), face_rgb.reshape(-1, 3))
        return
    inner = max(radius - edge_width / 2.0, 0.0)
    ring = np.clip(_disc_coverage(dist, outer) - _disc_coverage(dist, inner), 0.0, 1.0)
    if inner < 0.5:  # the inner disc is smaller than a pixel: no hole to subtract
        ring = _disc_coverage(dist, outer)
    edge_rgb = np.broadcast_to(np.asarray(edge_color, dtype=np.float64), (*col.shape, 3))

    def per_point(face_part: np.ndarray, edge_part: np.ndarray) -> np.ndarray:
        return np.stack([face_part, edge_part], axis=1).reshape(-1, *face_part.shape[2:])

    # each disc's face, then its outline, then the next disc
    composite(
        image,
        per_point(col, col),
        per_point(row, row),
        per_point(face, ring),
        per_point(face_rgb, edge_rgb).reshape(-1, 3),
    )


def _segment_distance(dx: np.ndarray, dy: np.ndarray, ux: float, uy: float, half: float):
    """Distance of (dx, dy) to the segment from -half*(ux, uy) to +half*(ux, uy), |u| = 1."""
    t = np.clip(dx * ux + dy * uy, -half, half)
    return np.hypot(dx - t * ux, dy - t * uy)


def splat_crosses(
    image: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    half: float,
    width: float,
    color: tuple[float, float, float],
    alpha: float = 1.0,
) -> None:
    """Draw diagonal crosses (matplotlib marker 'x'): two strokes from (-half, -half) to
    (half, half) and (-half, half) to (half, -half) around each centre, `width` pixels wide,
    butt ends, in one colour at opacity `alpha`."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape[0] == 0:
        return
    col, row, dx, dy = _window(x, y, half + width / 2.0 + 0.5)
    length = half * np.sqrt(2.0)
    u = 1.0 / np.sqrt(2.0)
    d = np.minimum(
        _segment_distance(dx, dy, u, u, length), _segment_distance(dx, dy, u, -u, length)
    )
    cov = np.clip(width / 2.0 + 0.5 - d, 0.0, 1.0)
    area = 2.0 * (2.0 * length) * width - width * width  # two strokes, one overlap
    cov = _normalise(cov, max(area, 1e-6))
    rgb = np.broadcast_to(np.asarray(color, dtype=np.float64), (col.size, 3))
    composite(image, col.ravel(), row.ravel(), (alpha * cov).ravel(), rgb)


def encode_png(
    rgb: np.ndarray, dpi: float | None = None, text: dict[str, str] | None = None, level: int = 2
) -> bytes:
    """An (H, W, 3) uint8 image as PNG bytes: 8-bit RGB, no row filter, zlib `level`.

    Figures are mostly flat white with runs of equal colours, which deflate compresses well
    unfiltered: at level 2 this is about twice as fast as Pillow's encoder at level 3 (which
    tries every row filter) and the files are smaller (an explanation.png: 607 KB against 722).

    Args:
        dpi: written as the pHYs chunk (pixels per metre), as matplotlib does.
        text: tEXt chunks (keyword -> Latin-1 text), e.g. {"Software": ...}.
    """
    import struct
    import zlib

    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got {img.shape}")
    h, w = img.shape[:2]
    raw = np.zeros((h, 3 * w + 1), dtype=np.uint8)  # a 0 (filter "none") before each row
    raw[:, 1:].reshape(h, w, 3)[...] = img  # a view of raw: one copy, from any strides

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    parts = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))]
    if dpi:
        ppm = int(round(dpi / 0.0254))
        parts.append(chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)))
    for key, value in (text or {}).items():
        parts.append(chunk(b"tEXt", key.encode("latin-1") + b"\0" + value.encode("latin-1")))
    parts.append(chunk(b"IDAT", zlib.compress(raw.tobytes(), level)))
    parts.append(chunk(b"IEND", b""))
    return b"".join(parts)
