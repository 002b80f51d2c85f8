"""Recipes of furniture: Chair, Table, Bed, Door (cabinets are in `cabinets.py`).

Sizes are metres, y up, the front toward +z, standing on y = 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from xpoint.data.synth.parts import (
    BOX_NX,
    BOX_NZ,
    BOX_PX,
    BOX_PY,
    BOX_PZ,
    CYL_TOP,
    Part,
    box,
    cylinder,
    ellipsoid,
    rotation,
    sweep,
    transform,
)
from xpoint.data.synth.recipe import both, chance, either, local_range, register, tags, uniform

MOVE: dict[str, Any] = {"move": None}
"""The regions of a part that moves the object (legs, bases, wheels): all of it is "move"."""


def _pick(rng: np.random.Generator, options: dict[str, float]) -> str:
    """One key of `options`, drawn with the given (normalised) weights."""
    keys = list(options)
    w = np.asarray([options[k] for k in keys], dtype=np.float64)
    return keys[int(rng.choice(len(keys), p=w / w.sum()))]


def _leg(
    name: str,
    top: tuple[float, float, float],
    length: float,
    radius: float,
    square: bool,
    splay_x: float = 0.0,
    splay_z: float = 0.0,
    regions: dict | None = None,
) -> Part:
    """A leg hanging down from `top`, tilted outward by `splay_x` / `splay_z` radians."""
    if square:
        part = box(name, (2 * radius, length, 2 * radius), (0.0, -length / 2, 0.0), regions=regions)
    else:
        part = cylinder(name, radius, length, (0.0, -length / 2, 0.0), sections=12, regions=regions)
    rot = rotation("x", -splay_z) @ rotation("z", splay_x)
    return transform(part, rot, offset=top)


# ----------------------------------------------------------------------------- Chair


def _chair_back(rng: np.random.Generator, width: float, height: float, thick: float) -> list[Part]:
    """A chair back standing on y = 0 in its own frame, front face toward +z."""
    support = {"support": tags(BOX_PZ)}
    if chance(rng, 0.65):
        return [box("back", (width, height, thick), (0.0, height / 2, 0.0), regions=support)]
    post = thick
    parts = [
        box(
            "back",
            (post, height, post),
            (sx * (width - post) / 2, height / 2, 0.0),
            regions=support,
        )
        for sx in (-1.0, 1.0)
    ]
    n = int(rng.integers(2, 5))
    if chance(rng, 0.5):  # horizontal slats in the upper part
        sh = uniform(rng, 0.04, 0.08)
        for y in np.linspace(height * uniform(rng, 0.3, 0.5), height - sh / 2, n):
            parts.append(
                box("back", (width - 2 * post, sh, 0.6 * thick), (0.0, y, 0.0), regions=support)
            )
    else:  # a top rail and vertical spindles
        rail = uniform(rng, 0.04, 0.08)
        parts.append(
            box(
                "back",
                (width - 2 * post, rail, thick),
                (0.0, height - rail / 2, 0.0),
                regions=support,
            )
        )
        sw = uniform(rng, 0.015, 0.04)
        for x in np.linspace(-(width - 2 * post) / 2 + sw, (width - 2 * post) / 2 - sw, n + 1):
            parts.append(
                box(
                    "back",
                    (sw, height - rail, 0.5 * thick),
                    (x, (height - rail) / 2, 0.0),
                    regions=support,
                )
            )
    return parts


def _slab(
    name: str,
    size: tuple[float, float],
    thick: float,
    top: float,
    region: str,
    round_sections: int = 0,
) -> Part:
    """A seat or table top: a box of `size` (x, z), or an elliptic disk of `round_sections`
    sections when that is > 0, whose upper face lies at y = top and is tagged `region`."""
    if round_sections:
        return cylinder(
            name,
            (size[0] / 2, size[1] / 2),
            thick,
            (0.0, top - thick / 2, 0.0),
            sections=round_sections,
            regions={region: tags(CYL_TOP)},
        )
    return box(
        name, (size[0], thick, size[1]), (0.0, top - thick / 2, 0.0), regions={region: tags(BOX_PY)}
    )


def _chair_legs(
    rng: np.random.Generator, style: str, w: float, d: float, leg_h: float, round_seat: bool
) -> list[Part]:
    """Four (or three) straight legs under a w x d seat, round or square, splayed outward."""
    inset, lr = uniform(rng, 0.02, 0.06), uniform(rng, 0.012, 0.025)
    square = chance(rng, 0.5) and not round_seat
    splay = uniform(rng, 0.0, 0.12)
    if style == "four":
        angles = np.pi / 4 + np.arange(4) * np.pi / 2
    else:
        angles = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
    legs = []
    for a in angles:
        c, s = np.cos(a), np.sin(a)
        if round_seat or style == "three":
            x, z = c * (w / 2 - inset - lr), s * (d / 2 - inset - lr)
        else:
            x, z = np.sign(c) * (w / 2 - inset), np.sign(s) * (d / 2 - inset)
        tilt_x = splay * np.sign(c) * (abs(c) > 0.1)
        tilt_z = splay * np.sign(s) * (abs(s) > 0.1)
        legs.append(
            _leg("leg", (x, leg_h, z), leg_h / np.cos(splay), lr, square, tilt_x, tilt_z, MOVE)
        )
    return legs


def _swivel_base(rng: np.random.Generator, leg_h: float) -> list[Part]:
    """An office chair's column on a hub with five spokes ending in castors."""
    y_hub = uniform(rng, 0.07, 0.1)
    rc = uniform(rng, 0.02, 0.03)
    column = (0.0, (leg_h + y_hub) / 2, 0.0)
    parts = [cylinder("leg", rc, leg_h - y_hub, column, sections=16, regions=MOVE)]
    spoke, sw, sh = uniform(rng, 0.25, 0.32), uniform(rng, 0.03, 0.045), uniform(rng, 0.02, 0.035)
    rw = uniform(rng, 0.022, 0.03)
    a0 = uniform(rng, 0.0, 2 * np.pi / 5)
    for a in a0 + np.arange(5) * 2 * np.pi / 5:
        c, s = np.cos(a), np.sin(a)
        turn = rotation("y", -a)
        parts.append(
            box("leg", (spoke, sh, sw), (c * spoke / 2, y_hub, s * spoke / 2), turn, regions=MOVE)
        )
        parts.append(
            ellipsoid(
                "wheel",
                (0.6 * rw, rw, rw),
                (c * spoke, rw, s * spoke),
                turn,
                subdivisions=1,
                regions=MOVE,
            )
        )
    return parts


def _sled_base(rng: np.random.Generator, w: float, d: float, leg_h: float) -> list[Part]:
    """Two bent tube runners, one each side, from under the seat's front to its back."""
    inset, r = uniform(rng, 0.02, 0.05), uniform(rng, 0.009, 0.015)
    zf, zb = d / 2 - inset, -(d / 2 - inset)
    parts = []
    for sx in (-1.0, 1.0):
        x = sx * (w / 2 - inset)
        pts = np.array([[x, leg_h, zf], [x, r, zf + 0.04], [x, r, zb - 0.04], [x, leg_h, zb]])
        path = np.concatenate(
            [np.linspace(pts[i], pts[i + 1], 6)[:-1] for i in range(3)] + [pts[-1:]]
        )
        parts.append(sweep("leg", path, r, sections=10, regions=MOVE))
    return parts


def _armrests(rng: np.random.Generator, w: float, d: float, hs: float) -> list[Part]:
    """Two armrests (a rest and its post) beside a w x d seat at height hs."""
    ah, aw, at = uniform(rng, 0.18, 0.26), uniform(rng, 0.04, 0.07), uniform(rng, 0.02, 0.04)
    al = d * uniform(rng, 0.6, 0.9)
    z0 = -d / 2 + al / 2
    parts = []
    for sx in (-1.0, 1.0):
        x = sx * (w / 2 + aw * 0.3)
        parts.append(box("arm", (aw, at, al), (x, hs + ah, z0), regions={"support": tags(BOX_PY)}))
        post = (0.6 * aw, ah - at / 2, 0.6 * aw)
        parts.append(box("arm", post, (x, hs + (ah - at / 2) / 2, z0 + al / 2 - aw)))
    return parts


@register("Chair", ("seat", "back", "leg", "arm", "wheel"))
def chair(rng: np.random.Generator) -> list[Part]:
    """A chair facing +z: seat, back (solid, slatted or spindles), legs, optional armrests.

    Varies seat size (40-56 x 38-52 cm), thickness, height (40-50 cm), round seats (20 %), back
    width, height, thickness and tilt (0-17 degrees), the base: four legs (55 %, round or square,
    splayed), three legs (10 %), an office swivel base with five spokes and castors (25 %) or
    sled runners (10 %); armrests 40 % of the time. Parts: 0 seat, 1 back, 2 leg (legs, column,
    spokes, runners), 3 arm, 4 wheel. Cores: sittable = the seat's top; support = the front
    of the back and the armrest tops; move = the legs / base and the wheels.
    """
    w, d = uniform(rng, 0.4, 0.56), uniform(rng, 0.38, 0.52)
    ts, hs = uniform(rng, 0.025, 0.08), uniform(rng, 0.4, 0.5)
    round_seat = chance(rng, 0.2)
    parts = [_slab("seat", (w, d), ts, hs, "sittable", round_sections=32 if round_seat else 0)]
    wb, hb, tb = w * uniform(rng, 0.75, 1.0), uniform(rng, 0.3, 0.6), uniform(rng, 0.02, 0.06)
    tilt = uniform(rng, 0.0, 0.3)
    zb = -d / 2 * (0.85 if round_seat else 1.0) + tb / 2
    parts += [
        transform(p, rotation("x", -tilt), offset=(0.0, hs, zb))
        for p in _chair_back(rng, wb, hb, tb)
    ]
    leg_h = hs - ts
    style = _pick(rng, {"four": 0.55, "three": 0.1, "swivel": 0.25, "sled": 0.1})
    if style in ("four", "three"):
        parts += _chair_legs(rng, style, w, d, leg_h, round_seat)
    elif style == "swivel":
        parts += _swivel_base(rng, leg_h)
    else:
        parts += _sled_base(rng, w, d, leg_h)
    if chance(rng, 0.4):
        parts += _armrests(rng, w, d, hs)
    return parts


# ----------------------------------------------------------------------------- Table


def _table_top_size(rng: np.random.Generator, shape: str) -> tuple[float, float]:
    """(lx, lz) of a rectangular, square or round / oval table top."""
    if shape == "rect":
        lx = uniform(rng, 0.8, 1.8)
        return lx, uniform(rng, 0.5, min(1.0, 0.9 * lx))
    if shape == "square":
        lx = uniform(rng, 0.6, 1.0)
        return lx, lx
    lx = 2 * uniform(rng, 0.3, 0.6)
    return lx, lx * (uniform(rng, 0.6, 0.9) if chance(rng, 0.3) else 1.0)


def _pedestal(rng: np.random.Generator, lx: float, lz: float, leg_h: float) -> list[Part]:
    """A central column on a disk foot or on three or four radiating feet."""
    rc = uniform(rng, 0.03, 0.07)
    hb = uniform(rng, 0.02, 0.05)
    column = (0.0, hb + (leg_h - hb) / 2, 0.0)
    parts = [cylinder("leg", rc, leg_h - hb, column, sections=16, regions=MOVE)]
    if chance(rng, 0.5):
        r = min(lx, lz) / 2 * uniform(rng, 0.45, 0.7)
        parts.append(cylinder("leg", r, hb, (0.0, hb / 2, 0.0), sections=32, regions=MOVE))
        return parts
    n, foot = int(rng.integers(3, 5)), min(lx, lz) / 2 * uniform(rng, 0.5, 0.8)
    for a in np.arange(n) * 2 * np.pi / n + uniform(rng, 0.0, np.pi):
        centre = (np.cos(a) * foot / 2, hb / 2, np.sin(a) * foot / 2)
        parts.append(box("leg", (foot, hb, 0.04), centre, rotation("y", -a), regions=MOVE))
    return parts


def _trestles(
    rng: np.random.Generator, lx: float, lz: float, leg_h: float, inset: float
) -> list[Part]:
    """Two trestle ends (a post on a foot) joined by a stretcher."""
    pw, pd = uniform(rng, 0.04, 0.08), lz * uniform(rng, 0.6, 0.85)
    parts = []
    for sx in (-1.0, 1.0):
        x = sx * (lx / 2 - inset - pw / 2)
        parts.append(box("leg", (pw, leg_h, pd * 0.5), (x, leg_h / 2, 0.0), regions=MOVE))
        parts.append(box("leg", (pw * 1.2, 0.04, pd), (x, 0.02, 0.0), regions=MOVE))
    stretcher = (lx - 2 * inset - 2 * pw, 0.05, 0.03)
    parts.append(box("apron", stretcher, (0.0, leg_h * uniform(rng, 0.2, 0.5), 0.0)))
    return parts


def _table_legs(
    rng: np.random.Generator, shape: str, lx: float, lz: float, leg_h: float, inset: float
) -> list[Part]:
    """Four legs, an apron (rectangular tops, 50 %) and a lower shelf (25 %)."""
    lr, square = uniform(rng, 0.015, 0.04), chance(rng, 0.5)
    if shape == "round":
        corners = [
            (np.cos(a) * (lx / 2 - inset - lr) * 0.8, np.sin(a) * (lz / 2 - inset - lr) * 0.8)
            for a in np.pi / 4 + np.arange(4) * np.pi / 2
        ]
    else:
        corners = [
            (sx * (lx / 2 - inset - lr), sz * (lz / 2 - inset - lr))
            for sx in (-1.0, 1.0)
            for sz in (-1.0, 1.0)
        ]
    parts = [_leg("leg", (x, leg_h, z), leg_h, lr, square, regions=MOVE) for x, z in corners]
    if shape != "round" and chance(rng, 0.5):
        ah, at = uniform(rng, 0.06, 0.12), 0.02
        ix, iz = lx / 2 - inset - lr, lz / 2 - inset - lr
        for sz in (-1.0, 1.0):
            parts.append(box("apron", (2 * ix, ah, at), (0.0, leg_h - ah / 2, sz * iz)))
        for sx in (-1.0, 1.0):
            parts.append(box("apron", (at, ah, 2 * iz), (sx * ix, leg_h - ah / 2, 0.0)))
    if chance(rng, 0.25):
        st = uniform(rng, 0.015, 0.03)
        size = (
            2 * max(abs(c[0]) for c in corners) + lr,
            st,
            2 * max(abs(c[1]) for c in corners) + lr,
        )
        centre = (0.0, leg_h * uniform(rng, 0.12, 0.35), 0.0)
        parts.append(box("shelf", size, centre, regions={"support": tags(BOX_PY)}))
    return parts


@register("Table", ("top", "leg", "apron", "shelf"))
def table(rng: np.random.Generator) -> list[Part]:
    """A table: a rectangular (50 %), square (20 %) or round / oval (30 %) top on a base.

    Varies height (dining 65-78 cm, or coffee 35-50 cm, 25 %), top size and thickness; the base:
    four legs (round or square, inset, with an apron 50 % and a lower shelf 25 %), a pedestal
    with a disk or radiating feet (most round tables) or trestle ends (15 % of rectangular ones).
    Parts: 0 top, 1 leg, 2 apron (and stretchers), 3 shelf. Cores: support = the top's upper
    face and the shelf's upper face; move = the legs / pedestal / trestles.
    """
    shape = _pick(rng, {"rect": 0.5, "square": 0.2, "round": 0.3})
    h = uniform(rng, 0.65, 0.78) if chance(rng, 0.75) else uniform(rng, 0.35, 0.5)
    tt = uniform(rng, 0.02, 0.06)
    lx, lz = _table_top_size(rng, shape)
    parts = [_slab("top", (lx, lz), tt, h, "support", round_sections=40 if shape == "round" else 0)]
    leg_h = h - tt
    if shape == "round" and chance(rng, 0.6):
        return parts + _pedestal(rng, lx, lz, leg_h)
    inset = uniform(rng, 0.03, 0.1)
    if shape == "rect" and chance(rng, 0.15):
        return parts + _trestles(rng, lx, lz, leg_h, inset)
    return parts + _table_legs(rng, shape, lx, lz, leg_h, inset)


# ----------------------------------------------------------------------------- Bed


@register("Bed", ("frame", "mattress", "headboard", "footboard", "leg", "pillow"))
def bed(rng: np.random.Generator) -> list[Part]:
    """A bed, head at -z: a frame (on legs or down to the floor), a mattress, a headboard,
    an optional footboard (50 %) and pillows (80 %: one on narrow beds, two on wide ones).

    Varies length (1.9-2.2 m), width (0.9-1.9 m), leg height, frame and mattress thickness,
    headboard height and thickness, footboard height, pillow sizes, the width of the sitting
    band. Parts: 0 frame, 1 mattress, 2 headboard, 3 footboard, 4 leg, 5 pillow.
    Cores: layable = the mattress top and the pillows; sittable = the mattress's long sides
    (upper half) and a 12-22 cm band of its top along them; support = the frame and legs.
    """
    length, width = uniform(rng, 1.9, 2.2), uniform(rng, 0.9, 1.9)
    hl, hf, hm = uniform(rng, 0.0, 0.25), uniform(rng, 0.1, 0.3), uniform(rng, 0.15, 0.3)
    support = {"support": None}
    parts: list[Part] = []
    if hl < 0.06:
        hf, hl = hf + hl, 0.0
    else:
        lr = uniform(rng, 0.025, 0.045)
        for sx in (-1.0, 1.0):
            for sz in (-1.0, 1.0):
                parts.append(
                    box(
                        "leg",
                        (2 * lr, hl, 2 * lr),
                        (sx * (width / 2 - lr), hl / 2, sz * (length / 2 - lr)),
                        regions=support,
                    )
                )
    parts.append(box("frame", (width, hf, length), (0.0, hl + hf / 2, 0.0), regions=support))
    mw, ml = width * uniform(rng, 0.95, 0.99), length * uniform(rng, 0.95, 0.99)
    band = uniform(rng, 0.12, 0.22) / mw
    top_y = hl + hf + hm
    parts.append(
        box(
            "mattress",
            (mw, hm, ml),
            (0.0, hl + hf + hm / 2, (length - ml) / 2),
            regions={
                "layable": tags(BOX_PY),
                "sittable": either(
                    both(tags(BOX_PX, BOX_NX), local_range(1, 0.0)),
                    both(
                        tags(BOX_PY),
                        either(local_range(0, 0.5 - band), local_range(0, -1.0, -0.5 + band)),
                    ),
                ),
            },
        )
    )
    th = uniform(rng, 0.03, 0.08)
    head_top = top_y + uniform(rng, 0.3, 0.8)
    parts.append(
        box(
            "headboard",
            (width + uniform(rng, 0.0, 0.06), head_top, th),
            (0.0, head_top / 2, -length / 2 - th / 2),
        )
    )
    if chance(rng, 0.5):
        foot_top = top_y + uniform(rng, -0.1, 0.35)
        parts.append(
            box("footboard", (width, foot_top, th), (0.0, foot_top / 2, length / 2 + th / 2))
        )
    if chance(rng, 0.8):
        n = 1 if width < 1.3 else 2
        rx = min(uniform(rng, 0.25, 0.35), 0.45 * mw / n)
        ry, rz = uniform(rng, 0.05, 0.08), uniform(rng, 0.15, 0.22)
        for i in range(n):
            x = 0.0 if n == 1 else (i - 0.5) * mw / 2
            parts.append(
                ellipsoid(
                    "pillow",
                    (rx, ry, rz),
                    (x, top_y + 0.85 * ry, -length / 2 + rz + 0.08),
                    regions={"layable": None},
                )
            )
    return parts


# ----------------------------------------------------------------------------- Door


def _door_handle(rng: np.random.Generator, x: float, y: float, t: float) -> list[Part]:
    """Lever (60 %) or knob handles on both faces of a door panel of thickness t at z = 0.

    Sampled 4x denser than by area: a handle is ~0.5 % of a door's surface.
    """
    parts: list[Part] = []
    lever = chance(rng, 0.6)
    rr, length = uniform(rng, 0.025, 0.035), uniform(rng, 0.1, 0.14)
    r, out = uniform(rng, 0.007, 0.011), uniform(rng, 0.045, 0.06)
    rk = uniform(rng, 0.022, 0.03)
    pull = {"pull": None}
    face_x = rotation("x", np.pi / 2)  # cylinder axis y -> z
    for sz in (1.0, -1.0):
        z0 = sz * t / 2
        parts.append(
            cylinder(
                "handle",
                rr,
                0.01,
                (x, y, z0 + sz * 0.005),
                face_x,
                sections=16,
                regions=pull,
                density=4.0,
            )
        )
        if lever:
            path = np.concatenate(
                [
                    np.linspace((x, y, z0), (x, y, z0 + sz * out), 4)[:-1],
                    np.linspace((x, y, z0 + sz * out), (x - length, y, z0 + sz * out), 6),
                ]
            )
            parts.append(
                sweep("handle", path, r, sections=10, caps=True, regions=pull, density=4.0)
            )
        else:
            parts.append(
                cylinder(
                    "handle",
                    r,
                    out,
                    (x, y, z0 + sz * out / 2),
                    face_x,
                    sections=10,
                    regions=pull,
                    density=4.0,
                )
            )
            parts.append(
                ellipsoid(
                    "handle",
                    (rk, rk, 0.8 * rk),
                    (x, y, z0 + sz * (out + 0.6 * rk)),
                    subdivisions=1,
                    regions=pull,
                    density=4.0,
                )
            )
    return parts


@register("Door", ("frame", "panel", "handle"))
def door(rng: np.random.Generator) -> list[Part]:
    """A door in the x-y plane, hinged at one side (left or right), closed or swung open.

    Varies panel width (70-100 cm), height (1.9-2.2 m), thickness, raised panels (50 %), lever
    or knob handles at 90-110 cm on both faces, the frame (75 %), the hinge side and the opening
    angle (closed 50 %, else 6-75 degrees). Parts: 0 frame, 1 panel, 2 handle. Cores: openable =
    the panel's free-side strip (the outer 15-28 % of its width, all faces: where it is opened);
    pushable = a push area on both faces at hand height, between the middle and that strip;
    pull = the handles. (The three are kept apart so each has points where it is the strongest.)
    """
    w, h, t = uniform(rng, 0.7, 1.0), uniform(rng, 1.9, 2.2), uniform(rng, 0.035, 0.05)
    ox = uniform(rng, 0.22, 0.35)  # the free-side strip x / w >= ox is where it opens
    px0, px1 = uniform(rng, -0.3, -0.15), uniform(rng, 0.0, ox - 0.07)
    py0, py1 = uniform(rng, -0.12, 0.0), uniform(rng, 0.12, 0.28)
    push = both(tags(BOX_PZ, BOX_NZ), local_range(0, px0, px1), local_range(1, py0, py1))
    parts = [
        box(
            "panel",
            (w, h, t),
            (0.0, h / 2, 0.0),
            regions={"openable": local_range(0, ox), "pushable": push},
        )
    ]
    if chance(rng, 0.5):
        n = int(rng.integers(1, 3))
        margin = uniform(rng, 0.08, 0.14)
        ph = (h - (2 * n + 1) * margin / 2) / (2 * n)
        pw = (w - 3 * margin) / 2
        for sz in (1.0, -1.0):
            for i in range(2):
                for j in range(2 * n):
                    cx = (i - 0.5) * (pw + margin)
                    cy = margin + ph / 2 + j * (ph + margin / 2)
                    regions: dict[str, Any] = {}
                    if cx / w >= ox:
                        regions["openable"] = None
                    if px0 <= cx / w <= px1 and py0 <= cy / h - 0.5 <= py1:
                        regions["pushable"] = tags(BOX_PZ, BOX_NZ)
                    parts.append(
                        box(
                            "panel",
                            (pw, ph, 0.008),
                            (cx, cy, sz * (t / 2 + 0.004)),
                            regions=regions,
                        )
                    )
    parts += _door_handle(rng, w / 2 - uniform(rng, 0.05, 0.08), uniform(rng, 0.9, 1.1), t)
    if chance(rng, 0.5):
        angle = uniform(rng, 0.1, 1.3)
        parts = [transform(p, rotation("y", -angle), pivot=(-w / 2, 0.0, -t / 2)) for p in parts]
    if chance(rng, 0.75):
        fw, fd, gap = uniform(rng, 0.04, 0.1), uniform(rng, 0.08, 0.16), 0.004
        for sx in (-1.0, 1.0):
            parts.append(
                box(
                    "frame",
                    (fw, h + gap + fw, fd),
                    (sx * (w / 2 + gap + fw / 2), (h + gap + fw) / 2, 0.0),
                )
            )
        parts.append(box("frame", (w + 2 * gap, fw, fd), (0.0, h + gap + fw / 2, 0.0)))
    if chance(rng, 0.5):  # hinged on the right instead: mirror in x
        parts = [transform(p, np.diag([-1.0, 1.0, 1.0])) for p in parts]
    return parts
