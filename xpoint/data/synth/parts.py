"""Primitive parts of the synthetic objects, and area-weighted surface sampling.

A `Part` is a small triangle mesh in world coordinates (metres, y up) plus, per vertex, its
coordinates in the part's own frame (`local`) and, per face, a surface tag (`face_tag`: which
face of a box, the side or a cap of a cylinder, the outer or inner wall of a lathe profile...).
Recipes (`categories.py`) build objects from these parts and say, per part, where each
affordance's core lies as a predicate over the sampled points' local coordinates, tags,
positions and normals (`Region`).

Builders, what they are made from, and the meaning of `local` (per vertex) / `face_tag`:

- `box`: trimesh.creation.box (unit cube); local = unit-cube coords in [-0.5, 0.5];
  tags `BOX_PX, BOX_NX, BOX_PY, BOX_NY, BOX_PZ, BOX_NZ` (the face's outward axis).
- `boxes`: K boxes in one part (keys, slats, rack bars); as `box`, per box.
- `cylinder`: trimesh.creation.cylinder turned to the y axis; local = unit coords (r <= 1,
  |y| <= 0.5); tags `CYL_SIDE, CYL_TOP, CYL_BOTTOM`.
- `ellipsoid`: trimesh.creation.icosphere, scaled; local = unit-sphere coords; tag 0.
- `lathe`: a profile (r, y) revolved about y; local = (t, y, angle / 2 pi); tag = the
  profile segment's tag.
- `sweep`: an elliptic section swept along a 3-D path; local = (s, angle / 2 pi, 0); tags
  `SWEEP_TUBE, SWEEP_START, SWEEP_END`.
- `blade`: a two-sided wedge, sharp edge at v = 0; local = (u, v, side); tags `BLADE_POS,
  BLADE_NEG, BLADE_SPINE, BLADE_HEEL`.

`t` is the arc-length fraction along a lathe profile, `s` the fraction along a sweep path, `u` the
fraction along a blade from heel (0) to tip (1). Unit templates are built once with trimesh and
cached; shapes only transform their vertex arrays, which keeps generation fast.

Sampling (`sample_parts`) picks faces with probability proportional to area times the part's
density weight — `Part.density` (a recipe's choice) times a log-normal jitter drawn per part and
per shape (`density_jitter`, the log-std) — so point density varies between the parts of a
shape, then uniform barycentric points on the chosen faces. Exactly `num_points` points.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

# Box face tags (outward normal of the unit-cube face, in the box's own frame).
BOX_PX, BOX_NX, BOX_PY, BOX_NY, BOX_PZ, BOX_NZ = 0, 1, 2, 3, 4, 5
# Cylinder face tags.
CYL_SIDE, CYL_TOP, CYL_BOTTOM = 0, 1, 2
# Sweep face tags.
SWEEP_TUBE, SWEEP_START, SWEEP_END = 0, 1, 2
# Blade face tags: the two flat sides, the spine strip, the heel strip.
BLADE_POS, BLADE_NEG, BLADE_SPINE, BLADE_HEEL = 0, 1, 2, 3
# A lathe segment with this tag gets no faces (a gap in the profile).
SKIP = -1


@dataclass(frozen=True)
class PartPoints:
    """The sampled points of one part, handed to a `Region` predicate.

    Attributes:
        points: (n, 3) world coordinates (before the shape is centred).
        normals: (n, 3) unit outward normals.
        local: (n, 3) coordinates in the part's frame (see the module table).
        tag: (n,) surface tag of each point's face.
    """

    points: np.ndarray
    normals: np.ndarray
    local: np.ndarray
    tag: np.ndarray


Region = Callable[[PartPoints], np.ndarray] | None
"""Where an affordance's core lies on a part: a predicate returning an (n,) bool mask, or None
for the whole part."""


@dataclass(frozen=True)
class Part:
    """One part of an object: a triangle mesh with per-vertex local coordinates and face tags.

    Attributes:
        name: the part's name; must be one of its recipe's part names (gives the part id).
        vertices: (V, 3) float64 world coordinates, metres, y up.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside.
        local: (V, 3) float64 coordinates in the part's own frame.
        face_tag: (F,) int64 surface tags.
        regions: affordance name -> `Region` (core of that affordance on this part).
        density: relative sampling density (1 = proportional to area).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    local: np.ndarray
    face_tag: np.ndarray
    regions: Mapping[str, Region] = field(default_factory=dict)
    density: float = 1.0

    def area(self) -> float:
        """Total surface area of the part (m^2)."""
        return float(_triangle_areas(self.vertices[self.faces]).sum())


@dataclass(frozen=True)
class SurfaceSample:
    """Points sampled on the surface of a list of parts.

    Attributes:
        points: (N, 3) float64 positions.
        normals: (N, 3) float64 unit normals of the faces the points lie on.
        part: (N,) int64 index into the list of parts.
        local: (N, 3) float64 local coordinates (barycentric interpolation of the vertices').
        tag: (N,) int64 face tags.
        face_vertices: (N, 3) int64 vertex ids of each point's face, numbered across all parts
            (two points' faces touch when they share an id).
        area: total surface area of the parts (m^2).
    """

    points: np.ndarray
    normals: np.ndarray
    part: np.ndarray
    local: np.ndarray
    tag: np.ndarray
    face_vertices: np.ndarray
    area: float


# ----------------------------------------------------------------------------- transforms


def rotation(axis: str, angle: float) -> np.ndarray:
    """(3, 3) rotation matrix about the x, y or z axis by `angle` radians (right-handed)."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == "y":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    if axis == "z":
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")


def _place(
    v: np.ndarray,
    scale: np.ndarray | float,
    rot: np.ndarray | None,
    center: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Scale (per axis), rotate, then translate (V, 3) vertices."""
    out = v * np.asarray(scale, dtype=np.float64)
    if rot is not None:
        out = out @ np.asarray(rot, dtype=np.float64).T
    return out + np.asarray(center, dtype=np.float64)


def transform(
    part: Part,
    rot: np.ndarray | None = None,
    offset: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
    pivot: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
) -> Part:
    """Return `part` rotated about `pivot` by the (3, 3) matrix `rot`, then moved by `offset`.

    A reflection (det < 0) flips the face winding so normals stay outward. Local coordinates,
    tags and regions are kept, so the part's affordance cores move with it (a door swung open).
    """
    pivot = np.asarray(pivot, dtype=np.float64)
    v = part.vertices - pivot
    faces = part.faces
    if rot is not None:
        rot = np.asarray(rot, dtype=np.float64)
        v = v @ rot.T
        if np.linalg.det(rot) < 0:
            faces = faces[:, ::-1]
    v = v + pivot + np.asarray(offset, dtype=np.float64)
    return Part(part.name, v, faces, part.local, part.face_tag, part.regions, part.density)


# ----------------------------------------------------------------------------- templates


def _frozen(*arrays: np.ndarray) -> Any:  # the arrays given, read-only, as a tuple
    for a in arrays:
        a.setflags(write=False)
    return arrays


def _tags_from_normals(normals: np.ndarray) -> np.ndarray:
    """Box face tags from (F, 3) axis-aligned unit normals."""
    axis = np.abs(normals).argmax(axis=1)
    sign = normals[np.arange(len(normals)), axis] < 0
    return (2 * axis + sign).astype(np.int64)


@functools.cache
def _box_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v = np.asarray(mesh.vertices, dtype=np.float64).copy()
    f = np.asarray(mesh.faces, dtype=np.int64).copy()
    return _frozen(v, f, _tags_from_normals(np.asarray(mesh.face_normals)))


@functools.cache
def _cylinder_template(sections: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=sections)
    # trimesh's axis is z; ours is y: (x, y, z) -> (x, z, -y) keeps the orientation.
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    v = np.asarray(mesh.vertices, dtype=np.float64) @ rot.T
    f = np.asarray(mesh.faces, dtype=np.int64).copy()
    ny = (np.asarray(mesh.face_normals) @ rot.T)[:, 1]
    tag = np.full(len(f), CYL_SIDE, dtype=np.int64)
    tag[ny > 0.99] = CYL_TOP
    tag[ny < -0.99] = CYL_BOTTOM
    return _frozen(v, f, tag)


@functools.cache
def _sphere_template(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(mesh.vertices, dtype=np.float64).copy()
    f = np.asarray(mesh.faces, dtype=np.int64).copy()
    return _frozen(v, f)


@functools.cache
def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Faces of a (rows x cols) vertex grid, two triangles per cell: (2 (rows-1)(cols-1), 3)."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d = a + cols, a + 1
    e = a + cols + 1
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([d, b, e], 1)])
    return _frozen(f.astype(np.int64))[0]


# ----------------------------------------------------------------------------- builders


def _regions(regions: Mapping[str, Region] | None) -> Mapping[str, Region]:
    return dict(regions) if regions else {}


def box(
    name: str,
    size: Sequence[float],
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rot: np.ndarray | None = None,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
    keep: Sequence[int] | None = None,
) -> Part:
    """A box of extents `size` (x, y, z), rotated by `rot` about its centre, at `center`.

    `keep` lists the face tags (`BOX_*`) to keep, for a panel that shows only one face (a
    screen laid on a lid); default all six.
    """
    v, f, tag = _box_template()
    if keep is not None:
        sel = np.isin(tag, np.asarray(keep))
        f, tag = f[sel], tag[sel]
    return Part(
        name, _place(v, np.asarray(size), rot, center), f, v, tag, _regions(regions), density
    )


def boxes(
    name: str,
    sizes: np.ndarray,
    centers: np.ndarray,
    rot: np.ndarray | None = None,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """K boxes in one part (keys of a keyboard, slats): `sizes` and `centers` (K, 3).

    `rot` (3, 3) rotates every box about the origin of the assembly (not about each centre).
    """
    v, f, tag = _box_template()
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    k = len(sizes)
    verts = (v[None] * sizes[:, None] + centers[:, None]).reshape(-1, 3)
    if rot is not None:
        verts = verts @ np.asarray(rot).T
    faces = (f[None] + (np.arange(k) * len(v))[:, None, None]).reshape(-1, 3)
    local = np.tile(v, (k, 1))
    return Part(name, verts, faces, local, np.tile(tag, k), _regions(regions), density)


def cylinder(
    name: str,
    radius: float | Sequence[float],
    height: float,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rot: np.ndarray | None = None,
    sections: int = 24,
    caps: bool = True,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """A cylinder along y (elliptic with `radius` = (rx, rz)), centred at `center` before `rot`."""
    v, f, tag = _cylinder_template(sections)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (2,))
    if not caps:
        keep = tag == CYL_SIDE
        f, tag = f[keep], tag[keep]
    scale = np.array([r[0], height, r[1]])
    return Part(name, _place(v, scale, rot, center), f, v, tag, _regions(regions), density)


def ellipsoid(
    name: str,
    radii: float | Sequence[float],
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rot: np.ndarray | None = None,
    subdivisions: int = 2,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """An ellipsoid with semi-axes `radii` (x, y, z) (an icosphere, scaled)."""
    v, f = _sphere_template(subdivisions)
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (3,))
    tag = np.zeros(len(f), dtype=np.int64)
    return Part(name, _place(v, r, rot, center), f, v, tag, _regions(regions), density)


def lathe(
    name: str,
    profile: np.ndarray,
    seg_tags: Sequence[int],
    sections: int = 32,
    square: bool = False,
    scale_xz: Sequence[float] = (1.0, 1.0),
    arc: tuple[float, float] | None = None,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rot: np.ndarray | None = None,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """A surface of revolution: the (K, 2) profile of (r, y) points revolved about the y axis.

    Segment k (from profile point k to k + 1) gets tag `seg_tags[k]`; `SKIP` leaves a gap.
    Trace the profile counter-clockwise around the material's section in the (r, y) plane, i.e.
    with the material on the left (bottom centre outwards, up the outside, over the rim, down
    the inside): normals then point out of the material. `square=True` uses 4 flat sides (r is
    the half-width) for boxy containers; `scale_xz` stretches the section into an ellipse /
    rectangle; `arc` = (start, stop) revolves only over those angles (radians; angle 0 is +x,
    pi / 2 is +z), for a cap's visor.

    local = (t, y, angle / 2 pi) with t the arc-length fraction of the profile point.
    """
    profile = np.asarray(profile, dtype=np.float64)
    seg_tag = np.asarray(seg_tags, dtype=np.int64)
    k = len(profile)
    if seg_tag.shape != (k - 1,):
        raise ValueError(
            f"lathe {name!r}: {k} profile points need {k - 1} segment tags, got {seg_tag.shape}"
        )
    if square:
        sections = 4
        theta = np.pi / 4 + np.linspace(0.0, 2 * np.pi, sections + 1)
        r = profile[:, 0] * np.sqrt(2.0)
    elif arc is not None:
        theta = np.linspace(arc[0], arc[1], sections + 1)
        r = profile[:, 0]
    else:
        theta = np.linspace(0.0, 2 * np.pi, sections + 1)
        r = profile[:, 0]
    cols = sections + 1
    x = r[:, None] * np.cos(theta)[None] * scale_xz[0]
    z = r[:, None] * np.sin(theta)[None] * scale_xz[1]
    y = np.broadcast_to(profile[:, 1:2], x.shape)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    seglen = np.linalg.norm(np.diff(profile, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seglen)]) / max(seglen.sum(), 1e-12)
    local = np.stack(
        [
            np.broadcast_to(t[:, None], x.shape),
            y,
            np.broadcast_to(theta[None] / (2 * np.pi), x.shape),
        ],
        -1,
    ).reshape(-1, 3)
    faces = _grid_faces(k, cols)
    # rows of the grid are profile points: face rows follow segments (2 triangles per cell)
    cells_tag = np.repeat(seg_tag, sections)
    tag = np.concatenate([cells_tag, cells_tag])
    keep = tag != SKIP
    # grid winding (a, b=a+cols, d=a+1) has normal (up the profile) x (increasing angle):
    # outward for a profile that goes up the outside, which is our convention.
    faces, tag = faces[keep], tag[keep]
    return Part(
        name, _place(verts, 1.0, rot, center), faces, local, tag, _regions(regions), density
    )


def _perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit vector `t` (3,)."""
    a = np.eye(3)[np.abs(t).argmin()]
    n = a - (a @ t) * t
    return n / np.linalg.norm(n)


def sweep(
    name: str,
    path: np.ndarray,
    radius: float | Sequence[float] | np.ndarray,
    sections: int = 12,
    closed: bool = False,
    caps: bool = False,
    up: Sequence[float] | None = None,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """A tube: an elliptic section swept along the (K, 3) `path` (a handle, band, strap, ring).

    `radius` is a scalar, (a, b) semi-axes, or per path point (K,) / (K, 2). Axis a lies along
    the transported normal that starts as `up` made perpendicular to the path (for a planar path,
    pass the plane's normal as `up` to get a flat strap with a across the plane). `closed`
    joins the last point back to the first (a ring); `caps` closes open ends with fans.

    local = (s, angle / 2 pi, 0) with s the arc-length fraction along the path.
    """
    path = np.asarray(path, dtype=np.float64)
    k = len(path)
    rad = np.asarray(radius, dtype=np.float64)
    if rad.ndim == 0:
        rad = np.full((k, 2), float(rad))
    elif rad.shape == (2,):
        rad = np.broadcast_to(rad, (k, 2))
    elif rad.shape == (k,):
        rad = np.stack([rad, rad], 1)
    if closed:
        path = np.concatenate([path, path[:1]])
        rad = np.concatenate([rad, rad[:1]])
        k += 1
    if closed:
        prev, nxt = np.roll(path[:-1], 1, 0), np.roll(path[:-1], -1, 0)
        tang = np.concatenate([nxt - prev, (nxt - prev)[:1]])
    else:
        tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normals = np.empty_like(path)
    if up is None:
        n = _perpendicular(tang[0])
    else:
        u = np.asarray(up, dtype=np.float64)
        n = u - (u @ tang[0]) * tang[0]
        n /= np.linalg.norm(n)
    for i in range(k):  # parallel transport of the normal along the path
        n = n - (n @ tang[i]) * tang[i]
        n /= np.linalg.norm(n)
        normals[i] = n
    binormals = np.cross(tang, normals)
    theta = np.linspace(0.0, 2 * np.pi, sections + 1)
    ring = (
        rad[:, None, 0:1] * np.cos(theta)[None, :, None] * normals[:, None]
        + rad[:, None, 1:2] * np.sin(theta)[None, :, None] * binormals[:, None]
    )
    verts = (path[:, None] + ring).reshape(-1, 3)
    seglen = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seglen)]) / max(seglen.sum(), 1e-12)
    local = np.stack(
        [
            np.broadcast_to(s[:, None], (k, sections + 1)),
            np.broadcast_to(theta[None] / (2 * np.pi), (k, sections + 1)),
            np.zeros((k, sections + 1)),
        ],
        -1,
    ).reshape(-1, 3)
    # (path forward) x (angle forward) = t x (-sin n + cos b) = -n at angle 0: inward; flip.
    faces = _grid_faces(k, sections + 1)[:, ::-1]
    tag = np.full(len(faces), SWEEP_TUBE, dtype=np.int64)
    if caps and not closed:
        extra_v: list[Any] = []
        extra_l: list[Any] = []
        extra_f: list[Any] = []
        extra_t: list[Any] = []
        base = len(verts)
        for end, row, ctag in ((0, 0, SWEEP_START), (k - 1, k - 1, SWEEP_END)):
            c = base + len(extra_v)
            extra_v.append(path[end])
            extra_l.append([s[end], 0.0, 0.0])
            j = np.arange(sections)
            a, b = row * (sections + 1) + j, row * (sections + 1) + j + 1
            # (a - c) x (b - c) points along the path: right for the end cap, not the start
            fan = (
                np.stack([np.full(sections, c), b, a], 1)
                if end == 0
                else np.stack([np.full(sections, c), a, b], 1)
            )
            extra_f.append(fan)
            extra_t.append(np.full(sections, ctag))
        verts = np.concatenate([verts, np.asarray(extra_v)])
        local = np.concatenate([local, np.asarray(extra_l)])
        faces = np.concatenate([faces, *extra_f])
        tag = np.concatenate([tag, *extra_t])
    return Part(name, verts, faces.astype(np.int64), local, tag, _regions(regions), density)


def blade(
    name: str,
    length: float,
    width: float,
    thickness: float,
    tip_height: float = 0.3,
    spine_drop: float = 0.75,
    edge_rise: float = 0.6,
    bevel: float = 0.4,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rot: np.ndarray | None = None,
    nu: int = 16,
    nv: int = 5,
    regions: Mapping[str, Region] | None = None,
    density: float = 1.0,
) -> Part:
    """A blade: a two-sided wedge from the heel (x = 0) to the tip (x = `length`).

    In its own frame the cutting edge runs along y = 0 (sharp: the two sides meet there) and the
    spine along y = `width`; the sides lie at z = +-(half-thickness), which grows from 0 at the
    edge to `thickness / 2` at `bevel` of the width. From `spine_drop` (fraction of the length)
    the spine curves down, and from `edge_rise` the edge curves up, to meet at the tip at
    `tip_height` x width.

    local = (u, v, side): u in [0, 1] heel -> tip, v in [0, 1] edge -> spine, side +1 / -1 for
    the two faces and 0 for the spine and heel strips.
    """
    u = np.linspace(0.0, 1.0, nu + 1)
    v = np.linspace(0.0, 1.0, nv + 1)
    yt = tip_height * width
    ys = np.where(
        u < spine_drop,
        width,
        width - (width - yt) * np.clip((u - spine_drop) / max(1 - spine_drop, 1e-6), 0, 1) ** 1.5,
    )
    ye = np.where(
        u < edge_rise, 0.0, yt * np.clip((u - edge_rise) / max(1 - edge_rise, 1e-6), 0, 1) ** 2
    )
    uu, vv = np.meshgrid(u, v, indexing="ij")
    x = uu * length
    y = ye[:, None] + vv * (ys - ye)[:, None]
    half = 0.5 * thickness * np.minimum(1.0, vv / bevel) * (1.0 - 0.6 * uu**3)
    rows, cols = nu + 1, nv + 1
    pos = np.stack([x, y, half], -1).reshape(-1, 3)
    neg = np.stack([x, y, -half], -1).reshape(-1, 3)
    grid = _grid_faces(rows, cols)
    # grid winding: (along u) x (along v) = x x y = +z for the positive side
    f_pos = grid
    f_neg = grid[:, ::-1] + rows * cols
    # spine strip: between pos[:, nv] and neg[:, nv]
    i = np.arange(nu)
    ps, ns = i * cols + nv, i * cols + nv + rows * cols
    f_spine = np.concatenate(
        [np.stack([ps, ps + cols, ns], 1), np.stack([ns, ps + cols, ns + cols], 1)]
    )
    # heel strip at u = 0: between pos[0, :] and neg[0, :]
    j = np.arange(nv)
    ph, nh = j, j + rows * cols
    f_heel = np.concatenate([np.stack([ph, ph + 1, nh], 1), np.stack([ph + 1, nh + 1, nh], 1)])
    verts = np.concatenate([pos, neg])
    loc_pos = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3)
    loc_neg = loc_pos * np.array([1.0, 1.0, -1.0])
    local = np.concatenate([loc_pos, loc_neg])
    faces = np.concatenate([f_pos, f_neg, f_spine, f_heel]).astype(np.int64)
    tag = np.concatenate(
        [
            np.full(len(f_pos), BLADE_POS),
            np.full(len(f_neg), BLADE_NEG),
            np.full(len(f_spine), BLADE_SPINE),
            np.full(len(f_heel), BLADE_HEEL),
        ]
    )
    return Part(
        name,
        _place(verts, 1.0, rot, center),
        faces,
        local,
        tag.astype(np.int64),
        _regions(regions),
        density,
    )


# ----------------------------------------------------------------------------- paths


def arc_path(
    center: Sequence[float],
    radii: Sequence[float],
    start: float,
    stop: float,
    n: int = 24,
    plane: str = "xy",
    exponent: float = 1.0,
) -> np.ndarray:
    """(n, 3) points on an elliptic (or superelliptic) arc from angle `start` to `stop` (radians).

    `plane` names the two axes (first gets cos, second sin); `exponent` < 1 squares the arc off
    (|cos|^e, |sin|^e with their signs), giving D-shaped handles.
    """
    a = np.linspace(start, stop, n)
    c, s = np.cos(a), np.sin(a)
    if exponent != 1.0:
        c = np.sign(c) * np.abs(c) ** exponent
        s = np.sign(s) * np.abs(s) ** exponent
    out = np.zeros((n, 3)) + np.asarray(center, dtype=np.float64)
    ax = {"x": 0, "y": 1, "z": 2}
    out[:, ax[plane[0]]] += radii[0] * c
    out[:, ax[plane[1]]] += radii[1] * s
    return out


# ----------------------------------------------------------------------------- sampling


def _triangle_areas(tri: np.ndarray) -> np.ndarray:
    """Areas of (F, 3, 3) triangles."""
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_parts(
    parts: Sequence[Part], num_points: int, rng: np.random.Generator, density_jitter: float = 0.35
) -> SurfaceSample:
    """Sample exactly `num_points` points on the surfaces of `parts`, area weighted.

    Each part's faces are weighted by area x `part.density` x exp(`density_jitter` z), with
    z ~ N(0, 1) drawn once per part from `rng`, so density varies between a shape's parts.

    Returns:
        SurfaceSample with points (N, 3), normals (N, 3), part (N,), local (N, 3), tag (N,).
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if not parts:
        raise ValueError("sample_parts needs at least one part")
    jitter = np.exp(density_jitter * rng.standard_normal(len(parts)))
    tris, locs, tags, owner, weights, normals, area = [], [], [], [], [], [], 0.0
    fverts, base = [], 0
    for i, p in enumerate(parts):
        fverts.append(p.faces + base)
        base += len(p.vertices)
        tri = p.vertices[p.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(cross, axis=1)
        tris.append(tri)
        locs.append(p.local[p.faces])
        tags.append(p.face_tag)
        owner.append(np.full(len(p.faces), i, dtype=np.int64))
        area += 0.5 * float(norm.sum())
        weights.append(0.5 * norm * p.density * jitter[i])
        normals.append(cross / np.maximum(norm, 1e-300)[:, None])
    tri = np.concatenate(tris)
    loc = np.concatenate(locs)
    w = np.concatenate(weights)
    cum = np.cumsum(w)
    if not cum[-1] > 0:
        raise ValueError("the parts have no surface area")
    face = np.searchsorted(cum, rng.random(num_points) * cum[-1], side="right")
    face = np.minimum(face, len(cum) - 1)
    r1 = np.sqrt(rng.random(num_points))[:, None]
    r2 = rng.random(num_points)[:, None]
    bary = np.concatenate([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)[:, :, None]
    points = (tri[face] * bary).sum(axis=1)
    local = (loc[face] * bary).sum(axis=1)
    return SurfaceSample(
        points=points,
        normals=np.concatenate(normals)[face],
        part=np.concatenate(owner)[face],
        local=local,
        tag=np.concatenate(tags)[face],
        face_vertices=np.concatenate(fverts)[face],
        area=area,
    )


def to_trimesh(parts: Sequence[Part]) -> trimesh.Trimesh:
    """One trimesh.Trimesh of all parts (not merged or repaired; for export and viewing)."""
    import trimesh

    verts, faces, base = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + base)
        base += len(p.vertices)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
