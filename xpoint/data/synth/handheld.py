"""Recipes of hand-held and worn objects: Knife, Scissors, Hat, Earphone, Faucet."""

from __future__ import annotations

from typing import Any

import numpy as np

from xpoint.data.synth.parts import (
    BLADE_NEG,
    BLADE_POS,
    Part,
    arc_path,
    blade,
    box,
    boxes,
    cylinder,
    ellipsoid,
    lathe,
    rotation,
    sweep,
    transform,
)
from xpoint.data.synth.recipe import both, chance, facing, local_range, register, tags, uniform


def _line(a: np.ndarray | tuple, b: np.ndarray | tuple, n: int = 6) -> np.ndarray:
    """(n, 3) evenly spaced points from a to b."""
    return np.linspace(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), n)


# ----------------------------------------------------------------------------- Knife


@register("Knife", ("handle", "guard", "blade"))
def knife(rng: np.random.Generator) -> list[Part]:
    """A knife lying along +x: handle (x < 0), an optional guard (50 %), a blade edge-down.

    Varies blade length (8-22 cm), width, thickness, tip height, where the spine drops and the
    edge rises (chef, utility, drop-point shapes), handle length, section, bulge and butt drop.
    Parts: 0 handle, 1 guard, 2 blade. Cores: grasp = the handle but its last 7 % at the blade;
    cut = both blade faces within 30 % of the width from the edge (3-95 % of the length);
    stab = the last 15 % of the blade (the tip).
    """
    lb, wb, tb = uniform(rng, 0.08, 0.22), uniform(rng, 0.016, 0.045), uniform(rng, 0.0015, 0.003)
    lh, hh, hw = uniform(rng, 0.09, 0.13), uniform(rng, 0.008, 0.013), uniform(rng, 0.005, 0.009)
    x = np.linspace(-lh, 0.0, 12)
    drop = uniform(rng, 0.0, 0.012)
    path = np.stack([x, -drop * (x / lh) ** 2, np.zeros_like(x)], 1)
    bulge = 1.0 + uniform(rng, 0.0, 0.15) * np.sin(np.pi * (x + lh) / lh)
    handle = sweep(
        "handle",
        path,
        np.stack([hh * bulge, hw * bulge], 1),
        sections=12,
        caps=True,
        up=(0.0, 1.0, 0.0),
        regions={"grasp": local_range(0, -1.0, 0.93)},
    )
    parts = [handle]
    spine = hh * uniform(rng, 0.3, 0.8)
    x0 = 0.0
    if chance(rng, 0.5):
        gx = uniform(rng, 0.004, 0.01)
        low = spine - wb * uniform(rng, 0.4, 1.0)
        high = hh + uniform(rng, 0.001, 0.006)
        parts.append(
            box(
                "guard",
                (gx, high - low, 2 * hw + uniform(rng, 0.002, 0.008)),
                (gx / 2, (high + low) / 2, 0.0),
            )
        )
        x0 = gx
    parts.append(
        blade(
            "blade",
            lb,
            wb,
            tb,
            tip_height=uniform(rng, 0.2, 0.7),
            spine_drop=uniform(rng, 0.55, 0.95),
            edge_rise=uniform(rng, 0.3, 0.85),
            center=(x0, spine - wb, 0.0),
            regions={
                "cut": both(
                    tags(BLADE_POS, BLADE_NEG),
                    local_range(1, -1.0, 0.3),
                    local_range(0, 0.03, 0.95),
                ),
                "stab": local_range(0, 0.85),
            },
        )
    )
    return parts


# ----------------------------------------------------------------------------- Scissors


def _scissor_half(
    rng: np.random.Generator, lb: float, wb: float, tb: float, blade_shape: dict[str, Any]
) -> list[Part]:
    """One half of a pair of scissors, closed, pivot at the origin, lying in the x-z plane.

    The blade points +x with its edge on its -z side; its ring handle lies behind (-x, -z).
    """
    heel = uniform(rng, 0.008, 0.015)
    flat = rotation("x", np.pi / 2)  # blade frame y (edge -> spine) -> world z
    blade_part = blade(
        "blade",
        lb,
        wb,
        tb,
        center=(0.0, 0.0, 0.0),
        rot=flat,
        regions={
            "cut": both(
                tags(BLADE_POS, BLADE_NEG), local_range(1, -1.0, 0.35), local_range(0, 0.12, 0.93)
            ),
            "stab": local_range(0, 0.85),
        },
        **blade_shape,
    )
    blade_part = transform(blade_part, offset=(-heel, 0.6 * tb, -0.4 * wb))
    d = uniform(rng, 0.03, 0.05)
    rx = uniform(rng, 0.011, 0.02)
    rz = rx * uniform(rng, 0.55, 1.0)
    tube = uniform(rng, 0.0025, 0.0045)
    off = rz * uniform(rng, 0.2, 0.6)
    y = 0.6 * tb
    ring_path = arc_path((-d, y, -off), (rx, rz), 0.0, 2 * np.pi, n=29, plane="xz")[:-1]
    ring = sweep(
        "handle",
        ring_path,
        (0.8 * tube, 1.2 * tube),
        sections=8,
        closed=True,
        up=(0.0, 1.0, 0.0),
        regions={"grasp": None},
    )
    shank = sweep(
        "handle",
        _line((-heel, y, 0.0), (-d + rx, y, -off)),
        (0.8 * tube, 1.3 * tube),
        sections=8,
        up=(0.0, 1.0, 0.0),
    )
    return [blade_part, ring, shank]


@register("Scissors", ("blade", "handle", "pivot"))
def scissors(rng: np.random.Generator) -> list[Part]:
    """Scissors lying flat (y up), blades toward +x, opened 5-50 degrees about the pivot.

    Varies blade length (6-12 cm), width, thickness and tip shape (shared by both blades), and
    each ring handle's distance, size and roundness. Parts: 0 blade, 1 handle (rings and
    shanks), 2 pivot. Cores: grasp = the rings; cut = both faces of each blade within 35 % of
    its width from the edge; stab = the last 15 % of each blade.
    """
    lb, wb, tb = uniform(rng, 0.06, 0.12), uniform(rng, 0.008, 0.016), uniform(rng, 0.0012, 0.002)
    shape = {
        "tip_height": uniform(rng, 0.3, 0.6),
        "spine_drop": uniform(rng, 0.55, 0.85),
        "edge_rise": uniform(rng, 0.8, 0.97),
    }
    half_a = _scissor_half(rng, lb, wb, tb, shape)
    flip = rotation("x", np.pi)  # the other half: upside down, edge on its +z side, below
    half_b = [transform(p, flip) for p in _scissor_half(rng, lb, wb, tb, shape)]
    angle = np.deg2rad(uniform(rng, 5.0, 50.0))
    parts = [transform(p, rotation("y", -angle / 2)) for p in half_a]
    parts += [transform(p, rotation("y", angle / 2)) for p in half_b]
    parts.append(cylinder("pivot", uniform(rng, 0.003, 0.005), 3.5 * tb, sections=12))
    return parts


# ----------------------------------------------------------------------------- Hat


@register("Hat", ("crown", "brim"))
def hat(rng: np.random.Generator) -> list[Part]:
    """A brimmed hat (55 %: fedora / top hat, full brim) or a cap (45 %: dome and front visor).

    Varies head radius (8.5-10 cm), oval ratio, crown height and taper, shell thickness, brim
    width and curl, visor length, span and droop, a top button on caps. Parts: 0 crown, 1 brim
    (brim or visor). Cores: wear = the crown's inner surface (where the head goes); grasp = the
    outer part of the brim / visor, both faces and the edge.
    """
    rh, oval, t = uniform(rng, 0.085, 0.1), uniform(rng, 1.0, 1.2), uniform(rng, 0.002, 0.004)
    cap = chance(rng, 0.45)
    if cap:
        hc = uniform(rng, 0.07, 0.1)
        a = np.linspace(0.0, np.pi / 2, 9)
        outer = np.stack([rh * np.cos(a), hc * np.sin(a)], 1)
        inner = np.stack([(rh - t) * np.cos(a), (hc - t) * np.sin(a)], 1)
    else:
        hc, taper = uniform(rng, 0.08, 0.16), uniform(rng, 0.0, 0.2)
        y = np.linspace(0.0, 0.8 * hc, 5)
        side = np.stack([rh * (1 - taper * y / hc), y], 1)
        r_top = side[-1, 0]
        a = np.linspace(0.0, np.pi / 2, 5)[1:]
        top = np.stack([r_top * np.cos(a) ** 0.6, 0.8 * hc + 0.2 * hc * np.sin(a)], 1)
        outer = np.concatenate([side, top])
        inner = np.stack([np.maximum(outer[:, 0] - t, 0.0), np.minimum(outer[:, 1], hc - t)], 1)
        inner[-1, 0] = 0.0
    m = len(outer) - 1
    profile = np.concatenate([inner[:1], outer, inner[::-1]])
    crown = lathe(
        "crown",
        profile,
        [0] + [1] * m + [2] * (m + 1),
        sections=32,
        scale_xz=(1.0, oval),
        regions={"wear": tags(2)},
    )
    margin = uniform(rng, 0.15, 0.3)
    grasp = {"grasp": local_range(0, margin, 1.0 - margin)}
    tb = uniform(rng, 0.003, 0.006)
    if cap:
        length, droop = uniform(rng, 0.05, 0.08), uniform(rng, 0.0, 0.025)
        s = np.linspace(0.0, 1.0, 5)
        r = rh * 0.98 + length * s
        bottom = np.stack([r, -droop * s**2], 1)
        top = bottom[::-1] + np.array([0.0, tb])
        span = uniform(rng, 0.8, 1.2)
        brim = lathe(
            "brim",
            np.concatenate([bottom, top]),
            [0] * 4 + [1] + [2] * 4,
            sections=14,
            arc=(np.pi / 2 - span, np.pi / 2 + span),
            scale_xz=(1.0, oval),
            regions=grasp,
        )
        parts = [crown, brim]
        if chance(rng, 0.5):
            parts.append(ellipsoid("crown", (0.008, 0.005, 0.008), (0.0, hc, 0.0), subdivisions=1))
        return parts
    width, curl = uniform(rng, 0.03, 0.08), uniform(rng, -0.01, 0.025)
    s = np.linspace(0.0, 1.0, 6)
    bottom = np.stack([rh + width * s, curl * s**2], 1)
    top = bottom[::-1] + np.array([0.0, tb])
    brim = lathe(
        "brim",
        np.concatenate([bottom, top]),
        [0] * 5 + [1] + [2] * 5,
        sections=36,
        scale_xz=(1.0, oval),
        regions=grasp,
    )
    return [crown, brim]


# ----------------------------------------------------------------------------- Earphone


@register("Earphone", ("band", "cup", "cushion"))
def earphone(rng: np.random.Generator) -> list[Part]:
    """Over-ear headphones: a flat arched headband and two ear cups facing each other along x.

    Varies head gap, cup radius, oval ratio and depth, ring (70 %) or flat pad cushions, band
    height, width and thickness. Parts: 0 band, 1 cup, 2 cushion. Cores: grasp = the top half of
    the band; listen = the cushions and the cups' inner faces.
    """
    gap, rc = uniform(rng, 0.065, 0.085), uniform(rng, 0.035, 0.05)
    oval, depth = uniform(rng, 1.0, 1.3), uniform(rng, 0.02, 0.035)
    rt = uniform(rng, 0.007, 0.014)
    ring = chance(rng, 0.7)
    xc = gap + 2 * rt + depth / 2
    side_axis = rotation("z", np.pi / 2)  # cylinder axis y -> x
    parts: list[Part] = []
    for sign in (1.0, -1.0):
        parts.append(
            cylinder(
                "cup",
                (rc * oval, rc),
                depth,
                (sign * xc, 0.0, 0.0),
                side_axis,
                sections=24,
                regions={"listen": facing((-sign, 0.0, 0.0), 0.9)},
            )
        )
        if ring:
            path = arc_path(
                (sign * (gap + rt), 0.0, 0.0),
                (0.78 * rc * oval, 0.78 * rc),
                0.0,
                2 * np.pi,
                n=25,
                plane="yz",
            )[:-1]
            parts.append(
                sweep(
                    "cushion",
                    path,
                    (rt, rt * uniform(rng, 0.9, 1.3)),
                    sections=8,
                    closed=True,
                    up=(1.0, 0.0, 0.0),
                    regions={"listen": None},
                )
            )
        else:
            parts.append(
                cylinder(
                    "cushion",
                    (0.95 * rc * oval, 0.95 * rc),
                    2 * rt,
                    (sign * (gap + rt), 0.0, 0.0),
                    side_axis,
                    sections=24,
                    regions={"listen": None},
                )
            )
    hb = uniform(rng, 0.08, 0.13)
    a0 = 0.1
    yb = 0.7 * rc * oval + hb * np.sin(a0)
    path = arc_path(
        (0.0, yb, 0.0), (xc, hb), -a0, np.pi + a0, n=30, plane="xy", exponent=uniform(rng, 0.8, 1.0)
    )
    section = (uniform(rng, 0.01, 0.022), uniform(rng, 0.003, 0.007))
    parts.append(
        sweep(
            "band",
            path,
            section,
            sections=8,
            up=(0.0, 0.0, 1.0),
            regions={"grasp": local_range(0, 0.25, 0.75)},
        )
    )
    return parts


# ----------------------------------------------------------------------------- Faucet


def _lever(
    start: np.ndarray,
    yaw: float,
    pitch: float,
    length: float,
    section: tuple[float, float],
    regions: dict,
) -> Part:
    """A straight lever from `start`, pointing at `yaw` about y and `pitch` up from horizontal."""
    d = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), -np.cos(yaw) * np.cos(pitch)])
    return sweep(
        "handle",
        _line(start, start + length * d),
        section,
        sections=8,
        caps=True,
        up=(0.0, 1.0, 0.0),
        regions=regions,
    )


@register("Faucet", ("base", "spout", "handle"))
def faucet(rng: np.random.Generator) -> list[Part]:
    """A faucet: a base, a spout (gooseneck or bent) toward +z, and a single lever or two valves.

    Varies plate size, valve body, spout height, bend radius, reach and end angle, tube radius,
    lever length and angle, two-handle spacing, cross or lever tops. Parts: 0 base, 1 spout,
    2 handle. Cores: grasp = the lever(s) / cross tops; openable = the valve bodies under the
    two handles, or the root 35 % of the single lever.
    """
    parts: list[Part] = []
    single = chance(rng, 0.55)
    rs = uniform(rng, 0.008, 0.015)
    if single:
        rp, hp = uniform(rng, 0.025, 0.04), uniform(rng, 0.008, 0.02)
        parts.append(cylinder("base", rp, hp, (0.0, hp / 2, 0.0), sections=24))
        rv, hv = max(rs * 1.6, uniform(rng, 0.016, 0.025)), uniform(rng, 0.03, 0.08)
        parts.append(cylinder("base", rv, hv, (0.0, hp + hv / 2, 0.0), sections=24))
        y0 = hp + hv
        lever_start = np.array([0.0, y0 - 0.005, -rv * 0.5])
        parts.append(
            _lever(
                lever_start,
                uniform(rng, -0.3, 0.3),
                uniform(rng, 0.1, 0.6),
                uniform(rng, 0.06, 0.1),
                (uniform(rng, 0.004, 0.007), uniform(rng, 0.007, 0.012)),
                {"grasp": local_range(0, 0.3), "openable": local_range(0, -1.0, 0.35)},
            )
        )
    else:
        wd, hp = uniform(rng, 0.15, 0.25), uniform(rng, 0.01, 0.02)
        parts.append(box("base", (wd, hp, uniform(rng, 0.05, 0.07)), (0.0, hp / 2, 0.0)))
        y0 = hp
        sx = uniform(rng, 0.05, 0.09)
        rv, hv = uniform(rng, 0.012, 0.02), uniform(rng, 0.02, 0.04)
        cross = chance(rng, 0.5)
        for sgn in (1.0, -1.0):
            parts.append(
                cylinder(
                    "handle",
                    rv,
                    hv,
                    (sgn * sx, hp + hv / 2, 0.0),
                    sections=16,
                    regions={"openable": None},
                )
            )
            top = hp + hv
            if cross:
                arm, th = uniform(rng, 0.025, 0.04), uniform(rng, 0.006, 0.01)
                parts.append(
                    boxes(
                        "handle",
                        np.array([[2 * arm, th, th], [th, th, 2 * arm]]),
                        np.array([[sgn * sx, top + th / 2, 0.0]] * 2),
                        regions={"grasp": None},
                    )
                )
            else:
                parts.append(
                    _lever(
                        np.array([sgn * sx, top - 0.003, 0.0]),
                        sgn * uniform(rng, 1.2, 1.9),
                        uniform(rng, 0.0, 0.3),
                        uniform(rng, 0.04, 0.07),
                        (uniform(rng, 0.004, 0.006), uniform(rng, 0.006, 0.01)),
                        {"grasp": local_range(0, 0.2)},
                    )
                )
    hs, rg = uniform(rng, 0.05, 0.25), uniform(rng, 0.03, 0.09)
    rise = _line((0.0, y0, 0.0), (0.0, y0 + hs, 0.0), 5)
    if chance(rng, 0.5):  # gooseneck: over the top and down
        bend = arc_path(
            (0.0, y0 + hs, rg), (rg, rg), np.pi, uniform(rng, -0.6, 0.2), n=16, plane="zy"
        )
        path = np.concatenate([rise[:-1], bend])
    else:  # short bend into a straight reach
        r = rg * 0.4
        bend = arc_path((0.0, y0 + hs, r), (r, r), np.pi, np.pi / 2 + 0.15, n=8, plane="zy")
        reach = uniform(rng, 0.08, 0.2)
        dy = -reach * uniform(rng, 0.0, 0.3)
        path = np.concatenate(
            [rise[:-1], bend, _line(bend[-1], bend[-1] + (0.0, dy, reach), 6)[1:]]
        )
    parts.append(sweep("spout", path, rs, sections=12, caps=True, up=(1.0, 0.0, 0.0)))
    return parts
