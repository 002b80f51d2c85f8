"""Recipes of vessels and bags: Mug, Bottle, Bowl, Vase, TrashCan, Bag.

All are thin-walled lathes (`parts.lathe`) with an outer wall, a rim and an inner wall, so
`contain` lies inside, `wrap_grasp` outside and `pourable` at the rim. Sizes are metres, y up,
the opening at the top.
"""

from __future__ import annotations

import numpy as np

from xpoint.data.synth.parts import (
    SKIP,
    Part,
    arc_path,
    box,
    cylinder,
    lathe,
    rotation,
    sweep,
    transform,
)
from xpoint.data.synth.recipe import both, chance, either, local_range, register, tags, uniform

# Face tags of a vessel profile (`_vessel`).
BOTTOM, OUTER, RIM, INNER, INNER_BOTTOM, SHOULDER = 0, 1, 2, 3, 4, 5


def _vessel(
    ys: np.ndarray, r_out: np.ndarray, wall: float, floor: float
) -> tuple[np.ndarray, list[int]]:
    """Profile of an open thin-walled vessel and its segment tags.

    Args:
        ys: (K,) increasing heights of the outer wall, from 0 (the base) to the rim.
        r_out: (K,) outer radius at each height.
        wall: wall thickness; floor: thickness of the bottom.

    Returns:
        (2K + 2, 2) profile of (r, y) and its 2K + 1 tags: base, outer wall, rim, inner wall,
        inner bottom.
    """
    k = len(ys)
    outer = np.stack([r_out, ys], 1)
    r_in = np.maximum(r_out - wall, 0.3 * r_out)
    y_in = np.maximum(ys, floor)
    inner = np.stack([r_in, y_in], 1)[::-1]
    profile = np.concatenate([[[0.0, 0.0]], outer, inner, [[0.0, floor]]])
    seg = [BOTTOM] + [OUTER] * (k - 1) + [RIM] + [INNER] * (k - 1) + [INNER_BOTTOM]
    return profile, seg


# ----------------------------------------------------------------------------- Mug


@register("Mug", ("body", "handle"))
def mug(rng: np.random.Generator) -> list[Part]:
    """A mug: a lathed cup (straight, tapered or bellied) and a loop handle at +x.

    Varies radius (3.5-5 cm), height (7.5-12 cm), taper, belly, wall and floor thickness, and the
    handle's attachment heights, reach, squareness (round C to D-shaped) and section.
    Parts: 0 body, 1 handle. Cores: wrap_grasp = outer wall below the rim band; pourable = rim
    and the band just below it (10-18 % of the height, inside and out); contain = inner wall and
    inner bottom; grasp = the handle except where it joins the body.
    """
    radius, height = uniform(rng, 0.035, 0.05), uniform(rng, 0.075, 0.12)
    base = radius * uniform(rng, 0.78, 1.0)
    bulge = uniform(rng, -0.06, 0.1)
    wall, floor = uniform(rng, 0.003, 0.006), uniform(rng, 0.006, 0.012)
    ys = np.linspace(0.0, height, 7)
    r_out = base + (radius - base) * ys / height + bulge * radius * np.sin(np.pi * ys / height)
    profile, seg = _vessel(ys, r_out, wall, floor)
    band = height * uniform(rng, 0.1, 0.18)
    body = lathe(
        "body",
        profile,
        seg,
        sections=32,
        regions={
            "wrap_grasp": both(tags(OUTER), local_range(1, 0.0, height - band)),
            "pourable": either(tags(RIM), both(tags(OUTER, INNER), local_range(1, height - band))),
            "contain": tags(INNER, INNER_BOTTOM),
        },
    )
    y_lo = height * uniform(rng, 0.12, 0.3)
    y_hi = height * uniform(rng, 0.7, 0.88)
    reach = uniform(rng, 0.018, 0.035)
    section = (uniform(rng, 0.004, 0.009), uniform(rng, 0.003, 0.006))  # across, in-plane
    path = arc_path(
        (0.0, 0.5 * (y_lo + y_hi), 0.0),
        (reach, 0.5 * (y_hi - y_lo)),
        -np.pi / 2,
        np.pi / 2,
        n=24,
        plane="xy",
        exponent=uniform(rng, 0.45, 1.0),
    )
    # offset from the wall at each point's own height, so both ends sit on a tapered wall
    path[:, 0] += np.interp(path[:, 1], ys, r_out) - 0.3 * section[1]
    handle = sweep(
        "handle",
        path,
        section,
        sections=10,
        up=(0.0, 0.0, 1.0),
        regions={"grasp": local_range(0, 0.12, 0.88)},
    )
    return [body, handle]


# ----------------------------------------------------------------------------- Bowl


@register("Bowl", ("body", "foot"))
def bowl(rng: np.random.Generator) -> list[Part]:
    """A bowl: a lathed quarter-ellipse to conical shell, with a foot ring 60 % of the time.

    Varies rim radius (6-12 cm), depth (35-65 % of the radius), base radius, flare, wall.
    Parts: 0 body, 1 foot. Cores: contain = inner wall and bottom; wrap_grasp = outer wall below
    the rim band; pourable = rim and the band below it.
    """
    radius = uniform(rng, 0.06, 0.12)
    depth = radius * uniform(rng, 0.35, 0.65)
    base = radius * uniform(rng, 0.3, 0.5)
    flare = uniform(rng, 0.0, 0.7)
    wall = uniform(rng, 0.003, 0.007)
    s = np.linspace(0.0, 1.0, 9)
    r_out = base + (radius - base) * ((1 - flare) * np.sin(np.pi * s / 2) + flare * s)
    ys = depth * ((1 - flare) * (1 - np.cos(np.pi * s / 2)) + flare * s)
    profile, seg = _vessel(ys, r_out, wall, wall)
    band = depth * uniform(rng, 0.1, 0.2)
    parts = [
        lathe(
            "body",
            profile,
            seg,
            sections=36,
            regions={
                "contain": tags(INNER, INNER_BOTTOM),
                "wrap_grasp": both(tags(OUTER), local_range(1, -1.0, depth - band)),
                "pourable": either(
                    tags(RIM), both(tags(OUTER, INNER), local_range(1, depth - band))
                ),
            },
        )
    ]
    if chance(rng, 0.6):
        rf, tf, hf = (
            base * uniform(rng, 0.7, 1.0),
            uniform(rng, 0.003, 0.006),
            uniform(rng, 0.004, 0.012),
        )
        foot = np.array([[rf - tf, 0.002], [rf - tf, -hf], [rf, -hf], [rf, 0.002]])
        parts.append(lathe("foot", foot, [0, 1, 2], sections=36))
    return parts


# ----------------------------------------------------------------------------- Vase


@register("Vase", ("body", "neck"))
def vase(rng: np.random.Generator) -> list[Part]:
    """A vase: a lathed profile through base, belly, neck and mouth (monotone spline).

    Varies height (20-45 cm), belly radius and height, neck radius and height, mouth flare.
    Parts: 0 body (below the neck), 1 neck. Cores: contain = inner wall and bottom; pourable =
    rim and the band below it; wrap_grasp = outer wall between 15 % of the height and the rim
    band.
    """
    from scipy.interpolate import PchipInterpolator

    height = uniform(rng, 0.2, 0.45)
    belly = uniform(rng, 0.05, 0.12)
    y_belly = height * uniform(rng, 0.25, 0.5)
    y_neck = height * uniform(rng, 0.65, 0.85)
    r_neck = belly * uniform(rng, 0.3, 0.7)
    r_mouth = r_neck * uniform(rng, 1.0, 1.6)
    r_base = belly * uniform(rng, 0.5, 0.85)
    wall = uniform(rng, 0.003, 0.006)
    spline = PchipInterpolator([0.0, y_belly, y_neck, height], [r_base, belly, r_neck, r_mouth])
    band = height * uniform(rng, 0.06, 0.12)
    y_body = np.linspace(0.0, y_neck, 10)
    y_top = np.linspace(y_neck, height, 5)
    r_body, r_top = spline(y_body), spline(y_top)
    inner_body = np.stack([r_body - wall, np.maximum(y_body, wall)], 1)[::-1]
    body_profile = np.concatenate(
        [[[0.0, 0.0]], np.stack([r_body, y_body], 1), inner_body, [[0.0, wall]]]
    )
    body_seg = [BOTTOM] + [OUTER] * 9 + [SKIP] + [INNER] * 9 + [INNER_BOTTOM]
    neck_profile = np.concatenate(
        [np.stack([r_top, y_top], 1), np.stack([r_top - wall, y_top], 1)[::-1]]
    )
    neck_seg = [OUTER] * 4 + [RIM] + [INNER] * 4
    grip = both(tags(OUTER), local_range(1, 0.15 * height, height - band))
    pour = either(tags(RIM), both(tags(OUTER, INNER), local_range(1, height - band)))
    body = lathe(
        "body",
        body_profile,
        body_seg,
        sections=36,
        regions={"contain": tags(INNER, INNER_BOTTOM), "wrap_grasp": grip},
    )
    neck = lathe(
        "neck",
        neck_profile,
        neck_seg,
        sections=36,
        regions={"contain": tags(INNER), "wrap_grasp": grip, "pourable": pour},
    )
    return [body, neck]


# ----------------------------------------------------------------------------- Bottle


@register("Bottle", ("body", "neck", "cap"))
def bottle(rng: np.random.Generator) -> list[Part]:
    """A bottle: a lathed body with a shoulder, a cylindrical neck and (80 %) a screw cap.

    Varies height (18-30 cm), body radius (3-5 cm), waist, shoulder and neck heights, neck
    radius (0.9-1.6 cm), cap height. Parts: 0 body, 1 neck, 2 cap. Cores: wrap_grasp = the
    body's outer wall; grasp = the neck's outside below the mouth band; contain = the inner
    walls; pourable = rim and mouth band of the neck; openable = the cap.
    """
    height = uniform(rng, 0.18, 0.3)
    radius = uniform(rng, 0.03, 0.05)
    y_sh = height * uniform(rng, 0.5, 0.68)
    y_neck = height * uniform(rng, 0.74, 0.85)
    r_neck = uniform(rng, 0.009, 0.016)
    wall = uniform(rng, 0.0015, 0.003)
    waist = uniform(rng, -0.12, 0.05)
    ys = np.linspace(0.0, y_sh, 6)
    r_wall = radius * (1 + waist * np.sin(np.pi * ys / y_sh))
    a = np.linspace(0.0, np.pi / 2, 6)[1:]
    sh = np.stack([r_neck + (radius - r_neck) * np.cos(a), y_sh + (y_neck - y_sh) * np.sin(a)], 1)
    outer = np.concatenate([np.stack([r_wall, ys], 1), sh])
    inner = outer[::-1] - np.array([wall, 0.0])
    inner[:, 1] = np.maximum(inner[:, 1], wall)
    profile = np.concatenate([[[0.0, 0.0]], outer, inner, [[0.0, wall]]])
    seg = [BOTTOM] + [OUTER] * 5 + [SHOULDER] * 5 + [SKIP] + [INNER] * 10 + [INNER_BOTTOM]
    body = lathe(
        "body",
        profile,
        seg,
        sections=32,
        regions={"wrap_grasp": tags(OUTER), "contain": tags(INNER, INNER_BOTTOM)},
    )
    band = (height - y_neck) * uniform(rng, 0.2, 0.35)
    ny = np.linspace(y_neck, height, 4)
    neck_profile = np.concatenate(
        [np.stack([np.full(4, r_neck), ny], 1), np.stack([np.full(4, r_neck - wall), ny[::-1]], 1)]
    )
    neck = lathe(
        "neck",
        neck_profile,
        [OUTER] * 3 + [RIM] + [INNER] * 3,
        sections=24,
        regions={
            "grasp": both(tags(OUTER), local_range(1, -1.0, height - band)),
            "contain": tags(INNER),
            "pourable": either(tags(RIM), both(tags(OUTER, INNER), local_range(1, height - band))),
        },
    )
    parts = [body, neck]
    if chance(rng, 0.8):
        hc = uniform(rng, 0.012, 0.025)
        rc = r_neck + uniform(rng, 0.001, 0.003)
        top = height + uniform(rng, 0.001, 0.004)
        cap = np.array([[r_neck + 0.0005, top - hc], [rc, top - hc], [rc, top], [0.0, top]])
        parts.append(lathe("cap", cap, [0, 1, 2], sections=24, regions={"openable": None}))
    return parts


# ----------------------------------------------------------------------------- TrashCan


@register("TrashCan", ("body", "lid", "pedal"))
def trash_can(rng: np.random.Generator) -> list[Part]:
    """A trash can: a round (60 %) or rectangular open bin, a lid (70 %), a pedal (30 % of lids).

    Varies radius / half-width (12-20 cm), height (30-70 cm), taper, depth ratio; the lid is
    either resting on the rim or hinged at the back and swung open 0-100 degrees.
    Parts: 0 body, 1 lid, 2 pedal. Cores: contain = inner wall and bottom; pourable = rim and
    the band below it; openable = the lid and the pedal.
    """
    square = chance(rng, 0.4)
    radius, height = uniform(rng, 0.12, 0.2), uniform(rng, 0.3, 0.7)
    base = radius * uniform(rng, 0.75, 1.0)
    depth_ratio = uniform(rng, 0.65, 1.0) if square else 1.0
    wall = uniform(rng, 0.004, 0.01)
    ys = np.linspace(0.0, height, 4)
    r_out = base + (radius - base) * ys / height
    profile, seg = _vessel(ys, r_out, wall, wall)
    band = height * uniform(rng, 0.06, 0.12)
    body = lathe(
        "body",
        profile,
        seg,
        sections=32,
        square=square,
        scale_xz=(1.0, depth_ratio),
        regions={
            "contain": tags(INNER, INNER_BOTTOM),
            "pourable": either(tags(RIM), both(tags(OUTER, INNER), local_range(1, height - band))),
        },
    )
    parts = [body]
    if chance(rng, 0.7):
        thick = uniform(rng, 0.01, 0.03)
        over = uniform(rng, 0.003, 0.015)
        if square:
            lid = box(
                "lid",
                (2 * (radius + over), thick, 2 * (radius + over) * depth_ratio),
                (0.0, height + thick / 2, 0.0),
                regions={"openable": None},
            )
        else:
            lid = cylinder(
                "lid",
                radius + over,
                thick,
                (0.0, height + thick / 2, 0.0),
                sections=32,
                regions={"openable": None},
            )
        if chance(rng, 0.5):  # hinged at the back edge, swung open
            back = -(radius + over) * depth_ratio
            lid = transform(lid, rotation("x", -uniform(rng, 0.0, 1.75)), pivot=(0.0, height, back))
        parts.append(lid)
        if chance(rng, 0.3):
            front = radius * depth_ratio if square else base
            parts.append(
                box(
                    "pedal",
                    (uniform(rng, 0.06, 0.12), 0.012, uniform(rng, 0.04, 0.07)),
                    (0.0, 0.02, front + 0.025),
                    regions={"openable": None},
                )
            )
    return parts


# ----------------------------------------------------------------------------- Bag


@register("Bag", ("body", "handle"))
def bag(rng: np.random.Generator) -> list[Part]:
    """A bag: an open boxy (70 %) or oval tote, with two loop handles (65 %) or a shoulder strap.

    Varies width (25-45 cm), depth (8-18 cm), height (20-40 cm), taper, handle span / height /
    squareness and strap height / width. Parts: 0 body, 1 handle (handles or strap).
    Cores: contain = inner wall and bottom; openable = the rim and the band below it (the
    opening); lift = each handle / the strap except its attachments; grasp = the top of each
    handle / strap (the middle 40 %).
    """
    width, depth, height = (
        uniform(rng, 0.25, 0.45),
        uniform(rng, 0.08, 0.18),
        uniform(rng, 0.2, 0.4),
    )
    square = chance(rng, 0.7)
    half = width / 2
    top = half * uniform(rng, 0.8, 1.0)
    wall = uniform(rng, 0.003, 0.006)
    ys = np.linspace(0.0, height, 4)
    profile, seg = _vessel(ys, half + (top - half) * ys / height, wall, wall)
    band = height * uniform(rng, 0.08, 0.15)
    body = lathe(
        "body",
        profile,
        seg,
        sections=24,
        square=square,
        scale_xz=(1.0, depth / width),
        regions={
            "contain": tags(INNER, INNER_BOTTOM),
            "openable": either(tags(RIM), both(tags(OUTER, INNER), local_range(1, height - band))),
        },
    )
    grip = {"lift": local_range(0, 0.05, 0.95), "grasp": local_range(0, 0.3, 0.7)}
    parts = [body]
    sink = uniform(rng, 0.0, 0.03)
    if chance(rng, 0.65):
        span = top * uniform(rng, 0.3, 0.6)
        rise = uniform(rng, 0.06, 0.18)
        sq = uniform(rng, 0.6, 1.0)
        section = (uniform(rng, 0.004, 0.012), uniform(rng, 0.003, 0.006))
        zf = top * depth / width - wall / 2
        for z in (zf, -zf):
            path = arc_path(
                (0.0, height - sink, z),
                (span, rise + sink),
                0.0,
                np.pi,
                n=20,
                plane="xy",
                exponent=sq,
            )
            parts.append(
                sweep("handle", path, section, sections=8, up=(0.0, 0.0, 1.0), regions=grip)
            )
    else:
        rise = uniform(rng, 0.2, 0.45)
        path = arc_path(
            (0.0, height - sink - 0.02, 0.0),
            (top - wall / 2, rise + sink),
            0.0,
            np.pi,
            n=28,
            plane="xy",
            exponent=uniform(rng, 0.8, 1.0),
        )
        section = (uniform(rng, 0.012, 0.025), uniform(rng, 0.002, 0.004))
        parts.append(sweep("handle", path, section, sections=8, up=(0.0, 0.0, 1.0), regions=grip))
    return parts
