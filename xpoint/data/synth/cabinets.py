"""Recipes of cabinets with a cavity: StorageFurniture, Refrigerator, Microwave, Dishwasher.

Each is an open-front carcass of wall boxes (`_carcass`) whose inner faces are the `contain`
core (points inside the cavity's box), closed by hinged doors or drawers (`openable`) that are
shut or opened at a random angle / distance. Metres, y up, front toward +z.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from xpoint.data.synth.parts import (
    BOX_NX,
    BOX_NZ,
    BOX_PX,
    BOX_PY,
    BOX_PZ,
    Part,
    box,
    boxes,
    cylinder,
    ellipsoid,
    rotation,
    transform,
)
from xpoint.data.synth.recipe import chance, register, tags, uniform, world_box


def _carcass(
    w: float,
    h: float,
    d: float,
    t: float,
    y0: float = 0.0,
    cavity: tuple[Sequence[float], Sequence[float]] | None = None,
    top_regions: dict | None = None,
) -> list[Part]:
    """An open-front box of five walls ("body") from y0 to y0 + h, centred on x = z = 0.

    The walls' points inside `cavity` = (lo, hi) (default: the whole inside, stopping 2 mm
    short of the front plane so closed doors' backs are not included) are the contain core.
    """
    if cavity is None:
        cavity = ((-w / 2 + t, y0 + t, -d / 2 + t), (w / 2 - t, y0 + h - t, d / 2 - 0.002))
    inside = {"contain": world_box(*cavity, tol=1e-5)}
    sides = (BOX_PX, BOX_NX, BOX_PZ, BOX_NZ)
    return [
        box("body", (w, t, d), (0.0, y0 + t / 2, 0.0), regions=inside),
        box(
            "body", (w, t, d), (0.0, y0 + h - t / 2, 0.0), regions={**inside, **(top_regions or {})}
        ),
        box(
            "body", (t, h - 2 * t, d), (-w / 2 + t / 2, y0 + h / 2, 0.0), regions=inside, keep=sides
        ),
        box(
            "body", (t, h - 2 * t, d), (w / 2 - t / 2, y0 + h / 2, 0.0), regions=inside, keep=sides
        ),
        box(
            "body",
            (w - 2 * t, h - 2 * t, t),
            (0.0, y0 + h / 2, -d / 2 + t / 2),
            regions=inside,
            keep=(BOX_PZ, BOX_NZ),
        ),
    ]


def _handle(
    rng: np.random.Generator, x: float, y: float, z: float, vertical: bool, size: float
) -> Part:
    """A bar (65 %) or knob handle on a front face at z, centred at (x, y)."""
    openable = {"openable": None}
    if chance(rng, 0.65):
        bar, thick = size * uniform(rng, 0.5, 1.0), uniform(rng, 0.012, 0.022)
        depth = uniform(rng, 0.015, 0.03)
        dims = (thick, bar, depth) if vertical else (bar, thick, depth)
        return box("handle", dims, (x, y, z + depth / 2), regions=openable)
    r = uniform(rng, 0.01, 0.018)
    return ellipsoid(
        "handle", (r, r, 0.8 * r), (x, y, z + 0.8 * r), subdivisions=1, regions=openable
    )


def _door(
    rng: np.random.Generator,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    z: float,
    t: float,
    hinge: str,
    angle: float,
    handle: bool = True,
) -> list[Part]:
    """A door closing the front [x0, x1] x [y0, y1] at z, hinged "left", "right" or "bottom".

    It opens outward by `angle` radians about its hinge edge.
    """
    parts = [
        box(
            "door",
            (x1 - x0, y1 - y0, t),
            ((x0 + x1) / 2, (y0 + y1) / 2, z + t / 2),
            regions={"openable": None},
        )
    ]
    if handle:
        m = min(0.05, 0.15 * (x1 - x0))
        if hinge == "left":
            parts.append(_handle(rng, x1 - m, (y0 + y1) / 2, z + t, True, 0.5 * (y1 - y0)))
        elif hinge == "right":
            parts.append(_handle(rng, x0 + m, (y0 + y1) / 2, z + t, True, 0.5 * (y1 - y0)))
        else:
            parts.append(
                _handle(
                    rng,
                    (x0 + x1) / 2,
                    y1 - min(0.05, 0.15 * (y1 - y0)),
                    z + t,
                    False,
                    0.5 * (x1 - x0),
                )
            )
    if angle == 0.0:
        return parts
    if hinge == "left":
        rot, pivot = rotation("y", -angle), (x0, 0.0, z)
    elif hinge == "right":
        rot, pivot = rotation("y", angle), (x1, 0.0, z)
    else:
        rot, pivot = rotation("x", angle), (0.0, y0, z)
    return [transform(p, rot, pivot=pivot) for p in parts]


def _drawer(
    rng: np.random.Generator,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    z: float,
    depth: float,
    pull: float,
) -> list[Part]:
    """A drawer whose front closes [x0, x1] x [y0, y1] at z, pulled out by `pull` metres."""
    gap, ft, tw = 0.003, uniform(rng, 0.015, 0.025), 0.01
    a0, a1, b0 = x0 + gap + 0.01, x1 - gap - 0.01, y0 + gap + 0.01
    b1 = b0 + (y1 - y0 - 2 * gap - 0.02) * uniform(rng, 0.6, 0.9)
    back = z - depth
    lo = (a0 + tw, b0 + tw, back + tw + pull)
    hi = (a1 - tw, b1 + 0.05, z + pull)
    inside = {"contain": world_box(lo, hi, tol=1e-5)}
    w, hh = a1 - a0, b1 - b0
    parts = [
        box(
            "drawer",
            (x1 - x0 - 2 * gap, y1 - y0 - 2 * gap, ft),
            ((x0 + x1) / 2, (y0 + y1) / 2, z + ft / 2),
            regions={"openable": None},
        ),
        box("drawer", (w, tw, depth), ((a0 + a1) / 2, b0 + tw / 2, z - depth / 2), regions=inside),
        box("drawer", (tw, hh, depth), (a0 + tw / 2, b0 + hh / 2, z - depth / 2), regions=inside),
        box("drawer", (tw, hh, depth), (a1 - tw / 2, b0 + hh / 2, z - depth / 2), regions=inside),
        box(
            "drawer",
            (w - 2 * tw, hh, tw),
            ((a0 + a1) / 2, b0 + hh / 2, back + tw / 2),
            regions=inside,
        ),
        _handle(rng, (x0 + x1) / 2, (y0 + y1) / 2, z + ft, False, 0.5 * (x1 - x0)),
    ]
    return [transform(p, offset=(0.0, 0.0, pull)) for p in parts]


def _swing(rng: np.random.Generator, p_closed: float, lo: float, hi: float) -> float:
    """An opening angle: 0 with probability p_closed, else uniform in [lo, hi)."""
    return 0.0 if chance(rng, p_closed) else uniform(rng, lo, hi)


def _shelves(w: float, d: float, t: float, ys: Iterable[float], x0: float = 0.0) -> list[Part]:
    """Shelf boards of width w and depth d - t at heights ys (contain: they are inside)."""
    return [
        box("shelf", (w, 0.015, d - t - 0.01), (x0, y, t / 2 - 0.005), regions={"contain": None})
        for y in ys
    ]


# ----------------------------------------------------------------------------- StorageFurniture


@register("StorageFurniture", ("body", "door", "drawer", "handle", "shelf", "leg"))
def storage_furniture(rng: np.random.Generator) -> list[Part]:
    """A cabinet / chest / wardrobe: drawers (35 %), doors with shelves (35 %), drawers above
    doors (20 %) or an open bookcase (10 %), on legs 40 % of the time.

    Varies width (40-160 cm), height (40-190 cm), depth, wall thickness, drawer rows / columns
    and how far each drawer is pulled out (closed half of the time), door count, opening angles,
    shelf heights, bar or knob handles. Parts: 0 body, 1 door, 2 drawer, 3 handle, 4 shelf,
    5 leg. Cores: contain = the cavity's inner faces, the shelves, the drawers' insides;
    openable = doors, drawer fronts and handles.
    """
    w, h, d = uniform(rng, 0.4, 1.6), uniform(rng, 0.4, 1.9), uniform(rng, 0.3, 0.6)
    t = uniform(rng, 0.015, 0.025)
    parts: list[Part] = []
    y0 = 0.0
    if chance(rng, 0.4):
        y0, lr = uniform(rng, 0.05, 0.15), uniform(rng, 0.015, 0.03)
        for sx in (-1.0, 1.0):
            for sz in (-1.0, 1.0):
                parts.append(
                    cylinder(
                        "leg",
                        lr,
                        y0,
                        (sx * (w / 2 - 2 * lr), y0 / 2, sz * (d / 2 - 2 * lr)),
                        sections=10,
                    )
                )
    parts += _carcass(w, h, d, t, y0)
    layout = ["drawers", "doors", "mixed", "open"][int(rng.choice(4, p=[0.35, 0.35, 0.2, 0.1]))]
    x0, x1, top, bottom = -w / 2 + t, w / 2 - t, y0 + h - t, y0 + t
    front = d / 2

    def drawer_rows(y_lo: float, y_hi: float, rows: int, cols: int) -> None:
        ys = np.linspace(y_lo, y_hi, rows + 1)
        xs = np.linspace(x0, x1, cols + 1)
        for i in range(rows):
            for j in range(cols):
                pull = 0.0 if chance(rng, 0.5) else uniform(rng, 0.2, 0.8) * (d - t)
                parts.extend(
                    _drawer(rng, xs[j], xs[j + 1], ys[i], ys[i + 1], front, d - t - 0.01, pull)
                )

    def doors(y_lo: float, y_hi: float) -> None:
        n = 1 if w < 0.6 else 2
        xs = np.linspace(x0, x1, n + 1)
        hinges = (
            ["left"] if n == 1 and chance(rng, 0.5) else ["right"] if n == 1 else ["left", "right"]
        )
        for j in range(n):
            parts.extend(
                _door(
                    rng,
                    xs[j],
                    xs[j + 1],
                    y_lo,
                    y_hi,
                    front,
                    0.018,
                    hinges[j],
                    _swing(rng, 0.5, 0.2, 1.8),
                )
            )
        k = int((y_hi - y_lo) / 0.35)
        parts.extend(_shelves(x1 - x0, d, t, np.linspace(y_lo, y_hi, k + 2)[1:-1]))

    cols = 1 if w < 0.8 else int(rng.integers(1, 3))
    if layout == "mixed" and top - bottom <= 0.45:
        layout = "drawers"  # too low for drawers above doors
    if layout == "drawers":
        drawer_rows(bottom, top, int(np.clip((top - bottom) / uniform(rng, 0.12, 0.3), 2, 6)), cols)
    elif layout == "doors":
        doors(bottom, top)
    elif layout == "mixed":
        split = top - uniform(rng, 0.15, 0.25)
        parts.append(
            box("body", (x1 - x0, t, d - t), (0.0, split, t / 2), regions={"contain": None})
        )
        drawer_rows(split + t / 2, top, 1, cols)
        doors(bottom, split - t / 2)
    else:  # an open bookcase
        k = max(1, int((top - bottom) / uniform(rng, 0.25, 0.4)))
        parts.extend(_shelves(x1 - x0, d, t, np.linspace(bottom, top, k + 1)[1:-1]))
    return parts


# ----------------------------------------------------------------------------- Refrigerator


@register("Refrigerator", ("body", "door", "handle", "shelf"))
def refrigerator(rng: np.random.Generator) -> list[Part]:
    """A refrigerator: one door (30 %), a freezer door above the fridge door (40 %) or two
    side-by-side doors (30 %, wide ones), each closed or opened, with shelves inside.

    Varies width (55-90 cm), height (1.4-1.9 m), depth, wall and door thickness, the freezer
    height, the divider position, opening angles, handles. Parts: 0 body, 1 door, 2 handle,
    3 shelf. Cores: contain = the cavity's inner faces and the shelves; openable = the doors
    and their handles.
    """
    w, h, d = uniform(rng, 0.55, 0.9), uniform(rng, 1.4, 1.9), uniform(rng, 0.55, 0.75)
    t, td = uniform(rng, 0.03, 0.05), uniform(rng, 0.04, 0.07)
    parts = _carcass(w, h, d, t)
    hinge = "left" if chance(rng, 0.5) else "right"
    x0, x1, front = -w / 2, w / 2, d / 2
    inside = {"contain": None}
    layout = "single" if chance(rng, 0.3) else "top" if (w < 0.7 or chance(rng, 0.57)) else "side"
    if layout == "single":
        parts += _door(rng, x0, x1, 0.0, h, front, td, hinge, _swing(rng, 0.5, 0.2, 1.6))
        parts += _shelves(w - 2 * t, d, t, np.linspace(t, h - t, int(rng.integers(3, 6)))[1:-1])
    elif layout == "top":
        split = h - h * uniform(rng, 0.25, 0.35)
        parts.append(box("body", (w - 2 * t, t, d - t), (0.0, split, t / 2), regions=inside))
        parts += _door(rng, x0, x1, split, h, front, td, hinge, _swing(rng, 0.6, 0.2, 1.6))
        parts += _door(rng, x0, x1, 0.0, split, front, td, hinge, _swing(rng, 0.5, 0.2, 1.6))
        parts += _shelves(w - 2 * t, d, t, np.linspace(t, split, int(rng.integers(3, 5)))[1:-1])
    else:
        xs = w * uniform(rng, -0.1, 0.1)
        parts.append(box("body", (t, h - 2 * t, d - t), (xs, h / 2, t / 2), regions=inside))
        parts += _door(rng, x0, xs, 0.0, h, front, td, "left", _swing(rng, 0.5, 0.2, 1.6))
        parts += _door(rng, xs, x1, 0.0, h, front, td, "right", _swing(rng, 0.5, 0.2, 1.6))
        for a, b in ((-w / 2 + t, xs - t / 2), (xs + t / 2, w / 2 - t)):
            parts += _shelves(
                b - a, d, t, np.linspace(t, h - t, int(rng.integers(3, 6)))[1:-1], x0=(a + b) / 2
            )
    return parts


# ----------------------------------------------------------------------------- Microwave


@register("Microwave", ("body", "door", "handle", "panel", "tray"))
def microwave(rng: np.random.Generator) -> list[Part]:
    """A microwave oven: a cavity on the left, a control panel with buttons on the right, a door
    hinged on the left (closed half of the time, else opened 17-100 degrees), a turntable.

    Varies width (45-60 cm), height, depth, wall and door thickness, panel width, button count,
    window, handle (60 %). Parts: 0 body, 1 door, 2 handle, 3 panel, 4 tray. Cores: support =
    the top face; contain = the cavity's inner faces and the tray; openable = the door and
    handle.
    """
    w, h, d = uniform(rng, 0.45, 0.6), uniform(rng, 0.26, 0.35), uniform(rng, 0.33, 0.42)
    t, wp = uniform(rng, 0.01, 0.02), w * uniform(rng, 0.2, 0.3)
    xd = w / 2 - wp
    lo, hi = (-w / 2 + t, t, -d / 2 + t), (xd - t / 2, h - t, d / 2 - 0.002)
    parts = _carcass(w, h, d, t, cavity=(lo, hi), top_regions={"support": tags(BOX_PY)})
    parts.append(
        box(
            "body",
            (t, h - 2 * t, d - t),
            (xd, h / 2, t / 2),
            regions={"contain": world_box(lo, hi, tol=1e-5)},
        )
    )
    parts.append(box("panel", (wp - 0.004, h - 0.004, 0.01), (xd + wp / 2, h / 2, d / 2 + 0.005)))
    n = int(rng.integers(3, 9))
    rb = min(0.012, wp * 0.12)
    ys = np.linspace(h * 0.25, h * 0.7, n)
    xs = xd + wp * np.where(np.arange(n) % 2 == 0, 0.35, 0.65)
    for x, y in zip(xs, ys, strict=True):
        parts.append(
            cylinder(
                "panel", rb, 0.008, (x, y, d / 2 + 0.014), rotation("x", np.pi / 2), sections=10
            )
        )
    td = uniform(rng, 0.02, 0.04)
    door = _door(rng, -w / 2, xd, 0.0, h, d / 2, td, "left", 0.0, handle=chance(rng, 0.6))
    if chance(rng, 0.7):  # a window
        ww, wh = (xd + w / 2) * 0.7, h * 0.6
        door.append(
            box(
                "door",
                (ww, wh, 0.003),
                ((xd - w / 2) / 2 - 0.01, h / 2, d / 2 + td + 0.0015),
                regions={"openable": None},
            )
        )
    angle = _swing(rng, 0.5, 0.3, 1.75)
    if angle:
        door = [transform(p, rotation("y", -angle), pivot=(-w / 2, 0.0, d / 2)) for p in door]
    parts += door
    rt = min(xd + w / 2 - 2 * t, d - 2 * t) * 0.42
    parts.append(
        cylinder(
            "tray",
            rt,
            0.006,
            ((xd - w / 2) / 2, t + 0.01, 0.0),
            sections=32,
            regions={"contain": None},
        )
    )
    return parts


# ----------------------------------------------------------------------------- Dishwasher


def _rack(x0: float, x1: float, y: float, z0: float, z1: float, bars: int) -> Part:
    """A wire rack: a rim, rails and cross bars of thin boxes (one part)."""
    b, hgt = 0.006, 0.08
    w, d = x1 - x0, z1 - z0
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    sizes = [(w, b, b), (w, b, b), (b, b, d), (b, b, d), (w, b, b), (w, b, b), (b, b, d), (b, b, d)]
    centers = [
        (cx, y, z0),
        (cx, y, z1),
        (x0, y, cz),
        (x1, y, cz),
        (cx, y + hgt, z0),
        (cx, y + hgt, z1),
        (x0, y + hgt, cz),
        (x1, y + hgt, cz),
    ]
    for x in np.linspace(x0, x1, bars + 2)[1:-1]:
        sizes.append((b, b, d))
        centers.append((x, y, cz))
    for z in np.linspace(z0, z1, bars // 2 + 2)[1:-1]:
        sizes.append((w, b, b))
        centers.append((cx, y, z))
    return boxes("rack", np.asarray(sizes), np.asarray(centers), regions={"contain": None})


@register("Dishwasher", ("body", "door", "handle", "rack"))
def dishwasher(rng: np.random.Generator) -> list[Part]:
    """A dishwasher: a carcass over a kick plate, a door hinged at the bottom (closed 45 % of the
    time, else opened 17-90 degrees), one or two racks (slid out when the door is open, 50 %).

    Varies width (45-60 cm), height, depth, walls, door thickness, kick height, rack heights and
    bar counts, the handle (70 %). Parts: 0 body, 1 door, 2 handle, 3 rack. Cores: contain =
    the cavity's inner faces and the racks; openable = the door and handle.
    """
    w, h, d = uniform(rng, 0.45, 0.6), uniform(rng, 0.8, 0.87), uniform(rng, 0.55, 0.62)
    t, td, y0 = uniform(rng, 0.015, 0.03), uniform(rng, 0.04, 0.07), uniform(rng, 0.05, 0.1)
    parts = [box("body", (w, y0, d - 0.05), (0.0, y0 / 2, -0.025))]
    parts += _carcass(w, h - y0, d, t, y0)
    angle = _swing(rng, 0.45, 0.3, np.pi / 2)
    parts += _door(rng, -w / 2, w / 2, y0, h, d / 2, td, "bottom", angle, handle=chance(rng, 0.7))
    n = int(rng.integers(1, 3))
    inner_h = h - y0 - 2 * t
    for i in range(n):
        slide = (d * uniform(rng, 0.0, 0.6)) if angle > 1.2 and chance(rng, 0.5) else 0.0
        y = y0 + t + 0.03 + i * inner_h * 0.48
        parts.append(
            transform(
                _rack(
                    -w / 2 + t + 0.01,
                    w / 2 - t - 0.01,
                    y,
                    -d / 2 + t + 0.02,
                    d / 2 - 0.03,
                    int(rng.integers(4, 9)),
                ),
                offset=(0.0, 0.0, slide),
            )
        )
    return parts
