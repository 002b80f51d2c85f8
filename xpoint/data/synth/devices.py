"""Recipes of devices with keys or screens: Keyboard, Laptop, Display, Clock.

Metres, y up, the user (front) toward +z.
"""

from __future__ import annotations

import numpy as np

from xpoint.data.synth.parts import (
    BOX_NY,
    BOX_PY,
    BOX_PZ,
    Part,
    arc_path,
    box,
    boxes,
    cylinder,
    ellipsoid,
    lathe,
    rotation,
    sweep,
    transform,
)
from xpoint.data.synth.recipe import chance, register, tags, uniform


def _key_grid(
    rng: np.random.Generator,
    rows: int,
    cols: int,
    pitch: float,
    x0: float,
    z0: float,
    y: float,
    height: float,
    space: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Sizes and centres (K, 3) of a grid of keys; the front row gets a space bar if `space`.

    Row r lies at z0 + (r + 1/2) pitch (front row last), column c at x0 + (c + 1/2) pitch; each
    row is shifted by a random fraction of a key (the stagger of real keyboards).
    """
    size = pitch * uniform(rng, 0.78, 0.9)
    sizes, centers = [], []
    for r in range(rows):
        shift = pitch * (0.0 if r in (0, rows - 1) else uniform(rng, 0.0, 0.5))
        z = z0 + (r + 0.5) * pitch
        if space and r == rows - 1:
            c0 = cols // 2 - 3
            for c in list(range(c0)) + list(range(c0 + 6, cols)):
                sizes.append((size, height, size))
                centers.append((x0 + (c + 0.5) * pitch, y, z))
            sizes.append((6 * pitch - (pitch - size), height, size))
            centers.append((x0 + (c0 + 3) * pitch, y, z))
            continue
        n = cols if shift == 0.0 else cols - 1
        for c in range(n):
            sizes.append((size, height, size))
            centers.append((x0 + shift + (c + 0.5) * pitch, y, z))
    return np.asarray(sizes), np.asarray(centers)


# ----------------------------------------------------------------------------- Keyboard


@register("Keyboard", ("base", "key"))
def keyboard(rng: np.random.Generator) -> list[Part]:
    """A keyboard: a slab base with a staggered grid of keys, a space bar, a numpad (40 %).

    Varies rows (5-6), columns (13-15), key pitch (1.7-2 cm), key size and height, margins,
    base thickness and the tilt (back raised 0-4.6 degrees). Parts: 0 base, 1 key.
    Cores: press = the key tops.
    """
    rows, cols = int(rng.integers(5, 7)), int(rng.integers(13, 16))
    pitch, kh = uniform(rng, 0.017, 0.02), uniform(rng, 0.004, 0.01)
    margin, bt = uniform(rng, 0.01, 0.03), uniform(rng, 0.012, 0.03)
    numpad = chance(rng, 0.4)
    gap = 0.6 * pitch
    width = cols * pitch + (gap + 4 * pitch if numpad else 0.0) + 2 * margin
    extra = uniform(rng, 0.0, 0.03)
    depth = rows * pitch + 2 * margin + extra
    x0, z0 = -width / 2 + margin, -depth / 2 + margin + extra
    y = bt + kh / 2
    sizes, centers = _key_grid(rng, rows, cols, pitch, x0, z0, y, kh, True)
    if numpad:
        s2, c2 = _key_grid(rng, rows, 4, pitch, x0 + cols * pitch + gap, z0, y, kh, False)
        sizes, centers = np.concatenate([sizes, s2]), np.concatenate([centers, c2])
    parts = [
        box("base", (width, bt, depth), (0.0, bt / 2, 0.0)),
        boxes("key", sizes, centers, regions={"press": tags(BOX_PY)}),
    ]
    tilt = uniform(rng, 0.0, 0.08)
    return [transform(p, rotation("x", tilt), pivot=(0.0, 0.0, depth / 2)) for p in parts]


# ----------------------------------------------------------------------------- Laptop


@register("Laptop", ("base", "key", "touchpad", "lid", "screen"))
def laptop(rng: np.random.Generator) -> list[Part]:
    """A laptop: a base with keys and a touchpad (90 %), a lid hinged at the back, open 95-135
    degrees, with a screen inset on its inner face.

    Varies width (28-38 cm), depth, base and lid thickness, key rows / columns / size, touchpad
    size, screen bezel, the opening angle. Parts: 0 base, 1 key, 2 touchpad, 3 lid, 4 screen.
    Cores: press = the key tops and the touchpad; display = the screen.
    """
    w, d, tb = uniform(rng, 0.28, 0.38), uniform(rng, 0.19, 0.26), uniform(rng, 0.01, 0.02)
    parts = [box("base", (w, tb, d), (0.0, tb / 2, 0.0))]
    rows, cols = int(rng.integers(5, 7)), int(rng.integers(13, 16))
    pitch = w * uniform(rng, 0.85, 0.93) / cols
    kh = uniform(rng, 0.0008, 0.002)
    z0 = -d / 2 + uniform(rng, 0.012, 0.03)
    sizes, centers = _key_grid(rng, rows, cols, pitch, -cols * pitch / 2, z0, tb + kh / 2, kh, True)
    parts.append(boxes("key", sizes, centers, regions={"press": tags(BOX_PY)}))
    front_of_keys = z0 + rows * pitch
    room = d / 2 - front_of_keys
    if chance(rng, 0.9) and room > 0.03:
        pd = room * uniform(rng, 0.55, 0.8)
        parts.append(
            box(
                "touchpad",
                (w * uniform(rng, 0.25, 0.4), 0.0008, pd),
                (0.0, tb + 0.0004, front_of_keys + (room - pd) / 2 + pd / 2 - 0.002),
                regions={"press": tags(BOX_PY)},
            )
        )
    tl, dl = uniform(rng, 0.005, 0.01), d * uniform(rng, 0.95, 1.0)
    bezel = uniform(rng, 0.005, 0.02)
    lid = [
        box("lid", (w, tl, dl), (0.0, tb + tl / 2, -d / 2 + dl / 2)),
        box(
            "screen",
            (w - 2 * bezel, 0.001, dl - 2 * bezel * uniform(rng, 1.0, 1.6)),
            (0.0, tb - 0.0005, -d / 2 + dl / 2),
            keep=(BOX_NY,),
            regions={"display": None},
        ),
    ]
    angle = np.deg2rad(uniform(rng, 95.0, 135.0))
    parts += [transform(p, rotation("x", -angle), pivot=(0.0, tb, -d / 2)) for p in lid]
    return parts


# ----------------------------------------------------------------------------- Display


@register("Display", ("panel", "screen", "stand", "base"))
def display(rng: np.random.Generator) -> list[Part]:
    """A monitor: a panel with an inset screen facing +z, tilted back 0-11 degrees, on a neck
    and a rectangular (60 %) or round foot.

    Varies panel width (40-75 cm), aspect, thickness, bezel, neck height / width, foot size.
    Parts: 0 panel, 1 screen, 2 stand, 3 base. Cores: display = the screen.
    """
    w = uniform(rng, 0.4, 0.75)
    hp, tp = w * uniform(rng, 0.5, 0.65), uniform(rng, 0.015, 0.05)
    bezel = uniform(rng, 0.005, 0.03)
    bt, neck = uniform(rng, 0.01, 0.025), uniform(rng, 0.05, 0.2)
    yc = bt + neck + hp / 2
    panel = [
        box("panel", (w, hp, tp), (0.0, 0.0, 0.0)),
        box(
            "screen",
            (w - 2 * bezel, hp - 2 * bezel, 0.001),
            (0.0, 0.0, tp / 2 + 0.0005),
            keep=(BOX_PZ,),
            regions={"display": None},
        ),
    ]
    tilt = uniform(rng, 0.0, 0.2)
    parts = [transform(p, rotation("x", -tilt), offset=(0.0, yc, 0.0)) for p in panel]
    nw, nd = uniform(rng, 0.04, 0.08), uniform(rng, 0.02, 0.04)
    zn = -tp / 2 - nd / 2
    parts.append(box("stand", (nw, yc - bt, nd), (0.0, bt + (yc - bt) / 2, zn)))
    if chance(rng, 0.6):
        parts.append(
            box(
                "base",
                (w * uniform(rng, 0.3, 0.5), bt, uniform(rng, 0.15, 0.25)),
                (0.0, bt / 2, zn + 0.03),
            )
        )
    else:
        parts.append(
            cylinder("base", uniform(rng, 0.08, 0.13), bt, (0.0, bt / 2, zn + 0.03), sections=32)
        )
    return parts


# ----------------------------------------------------------------------------- Clock


def _dial(
    rng: np.random.Generator, radius: float, z: float, center: tuple[float, float]
) -> list[Part]:
    """A round clock face at z facing +z, with tick marks (60 %) and two or three hands."""
    cx, cy = center
    face_rot = rotation("x", np.pi / 2)  # lathe y -> z: the disk faces +z
    show = {"display": None}
    parts = [
        lathe(
            "face",
            np.array([[radius, 0.0], [0.0, 0.0]]),
            [0],
            sections=36,
            center=(cx, cy, z),
            rot=face_rot,
            regions=show,
        )
    ]
    if chance(rng, 0.6):
        ticks = np.arange(12) * np.pi / 6
        r = 0.85 * radius
        sizes = np.tile([0.02 * radius + 0.002, 0.1 * radius, 0.002], (12, 1))
        for ai in ticks.tolist():
            parts.append(
                box(
                    "face",
                    sizes[0],
                    (cx + r * np.sin(ai), cy + r * np.cos(ai), z + 0.001),
                    rotation("z", -ai),
                    regions=show,
                )
            )
    lengths = [0.5, 0.8] + ([0.88] if chance(rng, 0.5) else [])
    widths = [0.05, 0.035, 0.012]
    for i, (ln, wd) in enumerate(zip(lengths, widths, strict=False)):
        a = uniform(rng, 0.0, 2 * np.pi)
        L = ln * radius
        parts.append(
            box(
                "hand",
                (wd * radius + 0.001, L, 0.002),
                (cx + 0.5 * L * np.sin(a), cy + 0.5 * L * np.cos(a), z + 0.003 + 0.002 * i),
                rotation("z", -a),
                regions=show,
            )
        )
    return parts


@register("Clock", ("case", "face", "hand"))
def clock(rng: np.random.Generator) -> list[Part]:
    """A clock facing +z: a round wall clock (50 %, with a rim ring half of the time), a square
    wall clock (20 %) or a table clock on feet (30 %).

    Varies the case radius / size and depth, the face size, tick marks, two or three hands at
    random times. Parts: 0 case, 1 face, 2 hand. Cores: display = the face, ticks and hands.
    """
    style = ["round", "square", "table"][int(rng.choice(3, p=[0.5, 0.2, 0.3]))]
    depth = uniform(rng, 0.02, 0.05)
    if style == "round":
        r = uniform(rng, 0.1, 0.2)
        parts = [cylinder("case", r, depth, (0.0, 0.0, 0.0), rotation("x", np.pi / 2), sections=40)]
        if chance(rng, 0.5):
            rim = arc_path((0.0, 0.0, depth / 2), (r, r), 0.0, 2 * np.pi, n=41)[:-1]
            parts.append(
                sweep(
                    "case",
                    rim,
                    uniform(rng, 0.006, 0.015),
                    sections=8,
                    closed=True,
                    up=(0.0, 0.0, 1.0),
                )
            )
        return parts + _dial(rng, r * uniform(rng, 0.82, 0.93), depth / 2 + 0.001, (0.0, 0.0))
    if style == "square":
        s = uniform(rng, 0.18, 0.4)
        parts = [box("case", (s, s, depth), (0.0, 0.0, 0.0))]
        return parts + _dial(rng, s / 2 * uniform(rng, 0.8, 0.92), depth / 2 + 0.001, (0.0, 0.0))
    cw, ch, cd = uniform(rng, 0.12, 0.25), uniform(rng, 0.1, 0.22), uniform(rng, 0.05, 0.1)
    foot = uniform(rng, 0.008, 0.015)
    parts = [box("case", (cw, ch, cd), (0.0, 2 * foot + ch / 2, 0.0))]
    for sx in (-1.0, 1.0):
        parts.append(
            ellipsoid(
                "case",
                (foot * 1.5, foot, foot * 1.5),
                (sx * (cw / 2 - 2 * foot), foot, 0.0),
                subdivisions=1,
            )
        )
    return parts + _dial(
        rng, min(cw, ch) / 2 * uniform(rng, 0.7, 0.88), cd / 2 + 0.001, (0.0, 2 * foot + ch / 2)
    )
