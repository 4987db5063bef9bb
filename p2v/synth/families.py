"""Procedural shape families that teach multi-view geometry rather than categories.

The 13 categories (and the 5 held-out ones) of :mod:`p2v.synth.categories` are classes a
network can memorise: a chair is a seat, four legs and a back. These pseudo-categories are
not: each is a *geometric* situation that a reconstruction from several views has to get
right, drawn with enough randomness that no fixed template fits.

Training families (``p2v render --categories geometry``):

* ``90000001`` **geo-compose**: 3–10 random primitives (boxes, ellipsoids, cylinders,
  cones, capsules, the odd torus), each attached to an earlier one (it contains a point
  inside that one, so the object is one connected piece), random sizes, aspect ratios and
  orientations; sometimes mirrored about a plane.
* ``90000002`` **geo-thin**: rods (branching trees of thin cylinders and capsules), plates
  hinged at their edges, wire-frame cuboids with braces, wire-like capsule chains, and
  chunky bodies with thin attachments.
* ``90000003`` **geo-concave**: boxes open on one side, cups and bowls (walls of staves
  or stacked rings), U-, L- and channel shapes: their silhouettes do not reveal the inside.
* ``90000004`` **geo-holes**: tori, chains of fused rings, frames with one or several
  openings, bodies with handles, grilles: shapes with through holes.
* ``90000005`` **geo-blobs**: clusters of ellipsoids, stacked tilted ellipsoids, lathe-like
  solids of revolution (stacked frustums), bent chains of ellipsoids.

Out-of-distribution family, kept out of training (``p2v render --categories ood``):

* ``90000101`` **ood-knots**: torus knots, Lissajous knots, helices and conical spirals,
  as tubes of capsules; textured only with :data:`p2v.synth.textures.OOD_KINDS` ("wood"
  rings and "lines"), texture kinds no training object ever gets.

Validation family, kept out of training and of every test set (``p2v render --categories
validation``): a kind no model learnt, for choices made on a validation split (what to average
with the hull, the prior) to see what they cost on shapes outside the training distribution:

* ``90000201`` **val-clusters**: crystal clusters (prisms with pointed tips fanning out of a
  base), urchins (tapered spikes out of a ball), jacks (crossed rods with balls at the ends)
  and towers of slabs turned against each other: spikes and overhangs whose gaps the
  silhouettes do not show. Textured like the training families.

Like the category generators, every family draws in rough metric units and
:func:`p2v.synth.categories.make_object` normalises the result (bounding-box diagonal 1,
centred). Parts are grouped; every group gets a texture from :func:`family_texture` (the
training families: the categories' textures, plus plain and low-contrast parts so that a
network cannot rely on texture) or :func:`p2v.synth.textures.random_ood_texture`.
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import TYPE_CHECKING

import numpy as np

from p2v.synth.shapes import Box, Capsule, Ellipsoid, Frustum, Primitive, Torus, frame_from_y, rotation
from p2v.synth.textures import SolidTexture, random_ood_texture, random_palette, random_texture

if TYPE_CHECKING:
    from collections.abc import Callable

    from p2v.synth.categories import Parts

# Ids: 8 digits like ShapeNet's synsets (WordNet noun offsets start with 0), but no real one.
GEOMETRY_FAMILIES: list[tuple[str, str]] = [
    ("90000001", "geo-compose"),
    ("90000002", "geo-thin"),
    ("90000003", "geo-concave"),
    ("90000004", "geo-holes"),
    ("90000005", "geo-blobs"),
]
OOD_FAMILIES: list[tuple[str, str]] = [("90000101", "ood-knots")]
VALIDATION_FAMILIES: list[tuple[str, str]] = [("90000201", "val-clusters")]
FAMILIES: list[tuple[str, str]] = GEOMETRY_FAMILIES + OOD_FAMILIES + VALIDATION_FAMILIES

# --------------------------------------------------------------------------- fast meshes


class _FastCapsule(Capsule):
    """A :class:`Capsule` whose mesh is built from a cached template: the same vertices and triangles, bit for bit.

    The base class revolves its profile in Python per part (16 ms); the tubes of the
    families have dozens of capsules. Every capsule mesh has the same topology, and its
    vertices are the template's rings scaled by the profile (the same float operations).
    """

    _faces: np.ndarray | None = None
    _angles = np.linspace(-math.pi / 2, 0, 9)
    _ring = None

    def local_mesh(self):
        cls = _FastCapsule
        if cls._faces is None:
            cls._faces = Capsule(np.zeros(3), np.eye(3), 0.5, 0.1).local_mesh()[1]
            ang = np.linspace(0.0, 2 * math.pi, 32, endpoint=False)
            cls._ring = np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], axis=1)
        a = self._angles
        prof = [(self.radius * math.cos(t), -self.h + self.radius * math.sin(t)) for t in a]
        prof += [(self.radius * math.cos(t), self.h + self.radius * math.sin(t)) for t in -a[::-1]]
        radii = np.array([r for r, _ in prof[1:-1]])
        ys = np.array([y for _, y in prof[1:-1]])
        rings = cls._ring[None] * radii[:, None, None]
        rings[:, :, 1] += ys[:, None]
        v = np.concatenate([[[0.0, prof[0][1], 0.0]], rings.reshape(-1, 3), [[0.0, prof[-1][1], 0.0]]])
        return v, cls._faces


class _FastEllipsoid(Ellipsoid):
    """An :class:`Ellipsoid` whose unit icosphere is built once (the same mesh, bit for bit)."""

    _unit: tuple[np.ndarray, np.ndarray] | None = None

    def local_mesh(self):
        if _FastEllipsoid._unit is None:
            import trimesh

            s = trimesh.creation.icosphere(subdivisions=4)
            _FastEllipsoid._unit = (np.asarray(s.vertices), np.asarray(s.faces, dtype=np.int64))
        v, f = _FastEllipsoid._unit
        return v * self.radii, f


def fast_meshes(P: Parts) -> None:
    """Swap the capsules and ellipsoids of ``P`` for their cached-mesh twins (same solids, same meshes)."""
    for k, (prim, group) in enumerate(P.items):
        if type(prim) is Capsule:
            P.items[k] = (_FastCapsule(prim.center, prim.R, prim.h, prim.radius), group)
        elif type(prim) is Ellipsoid:
            P.items[k] = (_FastEllipsoid(prim.center, prim.R, prim.radii), group)


# --------------------------------------------------------------------------- helpers


def random_rotation(P: Parts) -> np.ndarray:
    """A uniformly random 3×3 rotation from ``P``'s stream."""
    q = P.rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.array([0.0, 1.0, 0.0])


def _random_direction(P: Parts) -> np.ndarray:
    return _unit(P.rng.normal(size=3))


def _log_u(P: Parts, lo: float, hi: float) -> float:
    """Log-uniform in ``[lo, hi]``."""
    return float(math.exp(P.u(math.log(lo), math.log(hi))))


def inside_point(P: Parts, prim: Primitive, shell: float = 0.0) -> np.ndarray:
    """A random point inside ``prim`` (world frame, ``(3,)``).

    ``shell`` in [0, 1) pushes the point towards the surface (0: anywhere in the inner 70 %,
    0.6: in the outer part of that), so that parts attached there stick out.
    """

    def radial() -> float:
        return 0.7 * (shell + (1.0 - shell) * P.u(0.0, 1.0))

    if isinstance(prim, Torus):
        a = P.u(0, 2 * math.pi)
        q = np.array([math.cos(a) * prim.major, 0.0, math.sin(a) * prim.major]) + _random_direction(P) * prim.minor * 0.5 * P.u(0, 1)
    elif isinstance(prim, Box):
        d = _random_direction(P)
        q = prim.half * d / np.abs(d).max() * radial()
        if prim.sdf(q[None] @ prim.R.T + prim.center)[0] >= 0:  # a rounded corner
            q *= 0.3
    elif isinstance(prim, Ellipsoid):
        q = prim.radii * _random_direction(P) * radial()
    elif isinstance(prim, Capsule):
        q = np.array([0.0, prim.h * P.u(-1, 1), 0.0])
        q[[0, 2]] = _random_direction(P)[[0, 2]] * prim.radius * 0.5
    elif isinstance(prim, Frustum):
        q = np.array([0.0, prim.h * P.u(-0.7, 0.7), 0.0])
        q[[0, 2]] = _random_direction(P)[[0, 2]] * min(prim.r1, prim.r2) * 0.5
    else:
        q = np.zeros(3)
    return prim.R @ q + prim.center


def _support(prim: Primitive, n: np.ndarray) -> float:
    """Extent of ``prim`` from its centre along unit ``n`` (its support function, roughly for the round ones)."""
    m = prim.R.T @ n
    if isinstance(prim, Box):
        return float(np.abs(m) @ prim.half)
    if isinstance(prim, Ellipsoid):
        return float(np.linalg.norm(prim.radii * m))
    if isinstance(prim, Capsule):
        return float(abs(m[1]) * prim.h + prim.radius)
    if isinstance(prim, Frustum):
        return float(abs(m[1]) * prim.h + math.hypot(m[0], m[2]) * max(prim.r1, prim.r2))
    if isinstance(prim, Torus):
        return float(math.hypot(m[0], m[2]) * prim.major + prim.minor)
    return 0.0


def attach(P: Parts, make: Callable[[np.ndarray], Primitive], anchor: np.ndarray, out: np.ndarray, group: str, reach: float = 0.6) -> Primitive:
    """Add the part ``make(centre)`` so that it contains ``anchor``, pushed out along unit ``out``.

    The centre moves from ``anchor`` by up to ``reach`` × the part's extent along ``out``
    (less where the part would not contain ``anchor`` any more): the new part overlaps the
    one ``anchor`` lies in, so the object stays one connected piece.
    """
    probe = make(np.zeros(3))
    ext = _support(probe, out)
    for f in (1.0, 0.7, 0.45, 0.25, 0.1, 0.0):
        prim = make(anchor + out * ext * reach * f)
        if prim.sdf(anchor[None])[0] < -0.2 * prim.thickness / 2:
            return P.add(prim, group)
    if isinstance(probe, Torus):  # the centre is outside a torus: put the anchor on its ring
        prim = make(anchor - probe.R @ np.array([probe.major, 0.0, 0.0]))
        return P.add(prim, group)
    return P.add(make(anchor), group)


def _random_primitive(P: Parts, scale: float, allow_torus: bool = True) -> Callable[[np.ndarray], Primitive]:
    """A maker ``centre → Primitive`` of a random kind, size around ``scale``, non-uniform aspect, random orientation."""
    kinds = ["box", "box", "ellipsoid", "ellipsoid", "cyl", "cone", "capsule"] + (["torus"] if allow_torus else [])
    kind = P.pick(kinds)
    R = random_rotation(P)
    dims = np.array([scale * math.exp(P.u(-0.8, 0.8)) for _ in range(3)])
    if kind == "box":
        r = P.u(0.0, 0.4) * dims.min() / 2 if P.chance(0.4) else 0.0
        return lambda c: Box(c, R, dims / 2, r)
    if kind == "ellipsoid":
        return lambda c: Ellipsoid(c, R, dims / 2)
    if kind == "cyl":
        return lambda c: Frustum(c, R, dims[1] / 2, dims[0] / 2, dims[0] / 2)
    if kind == "cone":
        r2 = dims[0] / 2 * P.u(0.0, 0.7)
        return lambda c: Frustum(c, R, dims[1] / 2, dims[0] / 2, r2)
    if kind == "capsule":
        return lambda c: Capsule(c, R, dims[1] / 2, min(dims[0], dims[2]) / 2)
    major = scale * P.u(0.3, 0.6)
    minor = major * P.u(0.15, 0.45)
    return lambda c: Torus(c, R, major, minor)


def _mirror(P: Parts, start: int = 1) -> None:
    """Add the mirror image (about x = 0) of the parts from index ``start`` on.

    Every primitive is symmetric under its local x → −x, so the mirror of ``R q + c`` is the
    primitive with centre ``M c`` and rotation ``M R M`` (``M = diag(−1, 1, 1)``).
    """
    M = np.diag([-1.0, 1.0, 1.0])
    for prim, group in list(P.items[start:]):
        twin = _copy(prim)
        twin.center = M @ prim.center
        twin.R = M @ prim.R @ M
        P.add(twin, group)


def _copy(prim: Primitive) -> Primitive:
    return copy.deepcopy(prim)


def rotate_all(P: Parts, R: np.ndarray) -> None:
    """Rotate every part collected so far about the origin by ``R``."""
    for prim, _ in P.items:
        prim.center = R @ prim.center
        prim.R = R @ prim.R


def _chain(P: Parts, points: list[np.ndarray], radius: float | list[float], group: str | list[str]) -> None:
    """Capsules through consecutive ``points`` (one tube); radius and group per segment or shared."""
    for k in range(len(points) - 1):
        r = radius[k] if isinstance(radius, list) else radius
        g = group[k] if isinstance(group, list) else group
        P.capsule(points[k], points[k + 1], r, g)


# --------------------------------------------------------------------------- training families


def geo_compose(P: Parts) -> None:
    """3–10 random primitives, each attached to an earlier one; sometimes mirror-symmetric."""
    n = int(P.rng.integers(3, 11))
    mirror = P.chance(0.3)
    root = P.add(_random_primitive(P, P.u(0.35, 0.6), allow_torus=False)(np.zeros(3)), "p0")
    parts, groups = [root], ["p0"]
    for k in range(1, n if not mirror else max(2, (n + 1) // 2)):
        i = int(P.rng.integers(len(parts)))
        parent = parts[i]
        anchor = inside_point(P, parent, shell=0.6)
        out = _unit(_unit(anchor - parent.center) + 0.5 * _random_direction(P))
        groups.append(groups[i] if P.chance(0.25) else f"p{k}")  # sometimes the parent's texture
        parts.append(attach(P, _random_primitive(P, _log_u(P, 0.1, 0.45)), anchor, out, groups[-1]))
    if mirror:
        _mirror(P, start=1)
    if P.chance(0.7):
        rotate_all(P, random_rotation(P))


def _rod_tree(P: Parts, start: np.ndarray, direction: np.ndarray, length: float, radius: float, depth: int, group: str) -> None:
    end = start + direction * length
    if P.chance(0.5):
        P.capsule(start, end, radius, group)
    else:
        P.cyl(start, end, radius, group)
        P.sphere(end, radius * P.u(1.0, 2.2), "joints")
    if depth <= 0:
        return
    for _ in range(int(P.rng.integers(1, 4))):
        if P.chance(0.25):
            continue
        d = _unit(direction + P.u(0.5, 1.5) * _random_direction(P))
        at = start + (end - start) * P.u(0.5, 1.0)
        _rod_tree(P, at, d, length * P.u(0.45, 0.8), radius * P.u(0.6, 1.0), depth - 1, group)


def _hinged_plates(P: Parts, n: int, thick: float) -> None:
    """``n`` thin plates, each hinged on an edge of an earlier one at a random angle."""
    w, d = P.u(0.3, 0.9), P.u(0.2, 0.7)
    plates = [(np.zeros(3), np.eye(3), np.array([w, thick, d]))]
    P.box(plates[0][0], plates[0][2], "plate0", R=plates[0][1], r=thick * 0.3 if P.chance(0.3) else 0.0)
    for k in range(1, n):
        c, R, size = plates[int(P.rng.integers(len(plates)))]
        axis = P.pick([0, 2])  # the hinge runs along local x (edge at ±z) or along local z (edge at ±x)
        edge_ax = 2 - axis
        sign = P.pick([-1.0, 1.0])
        edge = np.zeros(3)
        edge[edge_ax] = sign * size[edge_ax] / 2
        edge[axis] = P.u(-0.25, 0.25) * size[axis]
        hinge_world = c + R @ edge
        ang = P.pick([-1.0, 1.0]) * P.u(math.radians(25), math.radians(155))
        # Rotate the parent frame about its hinge axis; the new plate extends beyond the edge.
        Rn = R @ rotation("xyz"[axis], ang)
        ln, wn = P.u(0.2, 0.7), min(size[axis], P.u(0.2, 0.9))
        sz = np.zeros(3)
        sz[axis], sz[1], sz[edge_ax] = wn, thick, ln
        local = np.zeros(3)
        local[edge_ax] = sign * (ln / 2 - thick / 2)
        cn = hinge_world + Rn @ local
        P.box(cn, sz, f"plate{k % 3}", R=Rn)
        plates.append((cn, Rn, sz))


def _wire_frame(P: Parts) -> None:
    """The 12 edges of a cuboid (up to 2 missing), rods of one radius, maybe braces and corner balls."""
    a, b, c = (P.u(0.3, 1.0) for _ in range(3))
    r = P.u(0.012, 0.03)
    corners = [np.array([sx * a / 2, sy * b / 2, sz * c / 2]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if (i ^ j).bit_count() == 1]
    drop = set(P.rng.choice(len(edges), size=int(P.rng.integers(0, 3)), replace=False).tolist())
    round_ = P.chance(0.5)
    for k, (i, j) in enumerate(edges):
        if k in drop:
            continue
        if round_:
            P.capsule(corners[i], corners[j], r, "frame")
        else:
            d = corners[j] - corners[i]
            size = np.where(np.abs(d) > 1e-9, np.abs(d) + 2 * r, 2 * r)
            P.box((corners[i] + corners[j]) / 2, size, "frame")
    for _ in range(int(P.rng.integers(0, 4))):  # face diagonals
        i = int(P.rng.integers(8))
        flip = P.pick([3, 5, 6])
        P.capsule(corners[i], corners[i ^ flip], r * P.u(0.6, 1.0), "braces")
    if P.chance(0.4):
        rb = r * P.u(1.5, 3.0)
        for p in corners:
            P.sphere(p, rb, "joints")


def _wire_chain(P: Parts, start: np.ndarray, n: int, radius: float, group: str) -> None:
    """A random walk of ``n`` capsules with a smoothly turning direction."""
    p, d = start, _random_direction(P)
    turn = P.u(0.3, 1.0)
    pts = [p]
    for _ in range(n):
        d = _unit(d + turn * _random_direction(P))
        p = p + d * P.u(0.08, 0.22)
        pts.append(p)
    _chain(P, pts, radius, group)


def geo_thin(P: Parts) -> None:
    """Rods, plates, wire frames, wire chains, or a body with thin attachments."""
    kind = P.pick(["rods", "plates", "frame", "wire", "mixed"])
    if kind == "rods":
        hub = P.u(0.03, 0.08)
        P.sphere([0, 0, 0], hub, "joints") if P.chance(0.5) else P.box([0, 0, 0], [hub * 2] * 3, "joints")
        for _ in range(int(P.rng.integers(2, 6))):
            _rod_tree(P, np.zeros(3), _random_direction(P), P.u(0.3, 0.7), P.u(0.008, 0.025), int(P.rng.integers(0, 3)), "rods")
    elif kind == "plates":
        _hinged_plates(P, int(P.rng.integers(2, 6)), P.u(0.01, 0.035))
    elif kind == "frame":
        _wire_frame(P)
    elif kind == "wire":
        _wire_chain(P, np.zeros(3), int(P.rng.integers(8, 26)), P.u(0.01, 0.025), "wire")
    else:  # a chunky body with antennae, fins and wires
        body = P.add(_random_primitive(P, P.u(0.3, 0.55), allow_torus=False)(np.zeros(3)), "body")
        for k in range(int(P.rng.integers(2, 7))):
            anchor = inside_point(P, body, shell=0.7)
            out = _unit(_unit(anchor - body.center) + 0.4 * _random_direction(P))
            t = P.pick(["rod", "rod", "fin", "wire"])
            if t == "rod":
                L, r = P.u(0.25, 0.7), P.u(0.006, 0.02)
                Rr = frame_from_y(out)
                attach(P, lambda c, Rr=Rr, L=L, r=r: Capsule(c, Rr, L / 2, r), anchor, out, f"thin{k % 2}", reach=0.9)
            elif t == "fin":
                Rf = frame_from_y(out) @ rotation("y", P.u(0, math.pi))
                size = np.array([P.u(0.15, 0.5), P.u(0.15, 0.5), P.u(0.01, 0.03)])
                attach(P, lambda c, Rf=Rf, size=size: Box(c, Rf, size / 2), anchor, out, f"thin{k % 2}", reach=0.9)
            else:
                _wire_chain(P, anchor, int(P.rng.integers(4, 12)), P.u(0.008, 0.018), f"thin{k % 2}")
    if P.chance(0.8):
        rotate_all(P, random_rotation(P))


def _staves(P: Parts, radius_at: Callable[[float], float], y0: float, y1: float, n: int, t: float, group: str, rows: int = 1) -> None:
    """A wall of revolution of ``n`` boxes per row around +Y, from ``y0`` to ``y1`` (``rows`` rows), radius ``radius_at(y)``."""
    ys = np.linspace(y0, y1, rows + 1)
    for lo, hi in itertools.pairwise(ys):
        ra, rb = radius_at(lo), radius_at(hi)
        rm = (ra + rb) / 2
        slant = math.atan2(rb - ra, hi - lo)
        length = math.hypot(rb - ra, hi - lo) + t * 0.5
        width = 2 * math.pi * (rm + t / 2) / n * 1.08
        for k in range(n):
            a = 2 * math.pi * k / n
            Rk = rotation("y", -a) @ rotation("z", -slant)  # local x outward, tilted by the slant
            c = np.array([math.cos(a) * (rm + t / 2), (lo + hi) / 2, math.sin(a) * (rm + t / 2)])
            P.box(c, [t, length, width], group, R=Rk)


def geo_concave(P: Parts) -> None:
    """Open boxes, cups, bowls, U-, L- and channel shapes (walls thin against the object)."""
    kind = P.pick(["open_box", "open_box", "cup", "bowl", "u", "l", "channel"])
    if kind == "open_box":
        a, b, c = P.u(0.4, 1.0), P.u(0.3, 0.9), P.u(0.4, 1.0)
        t = P.u(0.03, 0.08) * max(a, b, c)
        P.box([0, t / 2, 0], [a, t, c], "bottom")
        for s in (-1, 1):
            P.box([s * (a / 2 - t / 2), b / 2, 0], [t, b, c], "walls")
            P.box([0, b / 2, s * (c / 2 - t / 2)], [a, b, t], "walls")
        if P.chance(0.35):  # a partition inside
            P.box([P.u(-0.25, 0.25) * a, b * P.u(0.3, 0.9) / 2, 0], [t, b * P.u(0.3, 0.9), c - t], "inner")
        if P.chance(0.3):  # a lid folded open
            hinge = np.array([0, b, -c / 2])
            Rl = rotation("x", -P.u(0.6, 1.9))
            P.box(hinge + Rl @ np.array([0, t / 2, c / 2]), [a, t, c], "lid", R=Rl)
    elif kind == "cup":
        r, h = P.u(0.2, 0.45), P.u(0.3, 1.0)
        flare = P.u(0.7, 1.4)
        t = P.u(0.04, 0.1) * max(r, h)
        P.cyl([0, 0, 0], [0, t, 0], r + t * 0.5, "bottom")
        _staves(P, lambda y: r + (flare - 1) * r * y / h, 0.0, h, int(P.rng.integers(16, 28)), t, "walls")
    elif kind == "bowl":
        a, b = P.u(0.3, 0.5), P.u(0.2, 0.5)
        t = P.u(0.035, 0.06) * max(a, b)
        th0 = P.u(0.15, 0.45)
        th1 = P.u(math.pi / 2 - 0.1, math.pi / 2 + 0.2)
        k = max(6, math.ceil((th1 - th0) * max(a, b) / (1.3 * t)))
        for th in np.linspace(th0, th1, k):
            P.torus([0, -b * math.cos(th), 0], a * math.sin(th), t, "walls")
        P.cyl([0, -b * math.cos(th0) - t, 0], [0, -b * math.cos(th0) + t, 0], a * math.sin(th0) + t * 0.5, "bottom")
    elif kind == "u":
        w, h, d = P.u(0.5, 1.0), P.u(0.4, 1.0), P.u(0.15, 0.8)
        t = P.u(0.06, 0.25) * min(w, h)
        P.box([0, t / 2, 0], [w, t, d], "base")
        h2 = h * P.u(0.5, 1.0) if P.chance(0.3) else h
        P.box([-w / 2 + t / 2, h / 2, 0], [t, h, d], "arms")
        P.box([w / 2 - t / 2, h2 / 2, 0], [t, h2, d], "arms")
    elif kind == "l":
        w, h, d = P.u(0.5, 1.0), P.u(0.5, 1.0), P.u(0.15, 0.8)
        t1, t2 = P.u(0.08, 0.25) * h, P.u(0.08, 0.25) * w
        P.box([0, t1 / 2, 0], [w, t1, d], "base")
        P.box([-w / 2 + t2 / 2, h / 2, 0], [t2, h, d], "arms")
        if P.chance(0.4):  # a second L on the other side: a step or a Z
            P.box([w / 2 - t2 / 2, -h / 2 + t1, 0], [t2, h, d], "arms")
    else:  # channel or tray: a plate with rims on 2–4 sides
        a, c = P.u(0.5, 1.0), P.u(0.5, 1.0)
        t, hr = P.u(0.02, 0.06), P.u(0.1, 0.4)
        P.box([0, t / 2, 0], [a, t, c], "base")
        sides = [(1, 0), (-1, 0), (0, 1), (0, -1)][: int(P.rng.integers(2, 5))]
        for sx, sz in sides:
            if sx:
                P.box([sx * (a / 2 - t / 2), hr / 2, 0], [t, hr, c], "rims")
            else:
                P.box([0, hr / 2, sz * (c / 2 - t / 2)], [a, hr, t], "rims")
    if P.chance(0.5):
        rotate_all(P, random_rotation(P))


def _frame(P: Parts, a: float, b: float, bar: float, depth: float, group: str, panes: tuple[int, int] = (1, 1)) -> None:
    """A rectangular frame in the XY plane, outer ``a × b``, bars ``bar`` wide, ``panes`` openings across × up."""
    P.box([0, b / 2 - bar / 2, 0], [a, bar, depth], group)
    P.box([0, -b / 2 + bar / 2, 0], [a, bar, depth], group)
    P.box([a / 2 - bar / 2, 0, 0], [bar, b, depth], group)
    P.box([-a / 2 + bar / 2, 0, 0], [bar, b, depth], group)
    nx, ny = panes
    for i in range(1, nx):
        P.box([-a / 2 + a * i / nx, 0, 0], [bar * 0.7, b, depth * 0.8], group)
    for j in range(1, ny):
        P.box([0, -b / 2 + b * j / ny, 0], [a, bar * 0.7, depth * 0.8], group)


def _handle(P: Parts, x0: float, y: float, height: float, out: float, t: float, group: str, side: float = 1.0) -> None:
    """A half-ellipse handle of capsules in the XY plane, from ``(x0, y ± height/2)``, reaching ``out`` beyond ``x0``."""
    angles = np.linspace(-math.pi / 2, math.pi / 2, 9)
    pts = [np.array([x0 + side * (-t + (out + t) * math.cos(a)), y + height / 2 * math.sin(a), 0.0]) for a in angles]
    _chain(P, pts, t, group)


def geo_holes(P: Parts) -> None:
    """Tori, chains of fused rings, frames with openings, bodies with handles, grilles."""
    kind = P.pick(["torus", "rings", "frame", "frame", "handle", "grille"])
    if kind == "torus":
        R0 = P.u(0.3, 0.5)
        P.torus([0, 0, 0], R0, R0 * P.u(0.12, 0.4), "ring", R=rotation("x", math.pi / 2))
        if P.chance(0.4):  # on a stand
            P.box([0, -R0 - R0 * 0.3, 0], [R0 * 1.2, R0 * 0.15, R0 * 0.6], "stand")
            P.cyl([0, -R0 - R0 * 0.25, 0], [0, -R0 * 0.9, 0], R0 * 0.08, "stand")
    elif kind == "rings":
        n = int(P.rng.integers(2, 5))
        Rk = rotation("x", math.pi / 2)
        c = np.zeros(3)
        major = P.u(0.2, 0.4)
        prev = P.torus(c, major, major * P.u(0.15, 0.3), "ring0", R=Rk)
        for k in range(1, n):
            a = P.u(0, 2 * math.pi)
            radial = prev.R @ np.array([math.cos(a), 0.0, math.sin(a)])
            on_ring = prev.center + radial * prev.major
            major = prev.major * P.u(0.7, 1.3)
            # A ring whose core passes through the previous ring's core: the tubes intersect.
            tilt = _unit(np.cross(radial, _random_direction(P)))
            Rn = np.stack([radial, tilt, np.cross(radial, tilt)], axis=1)
            prev = P.torus(on_ring + radial * major * P.u(0.75, 0.95), major, major * P.u(0.15, 0.3), f"ring{k % 2}", R=Rn)
    elif kind == "frame":
        a, b = P.u(0.5, 1.0), P.u(0.5, 1.0)
        bar = P.u(0.06, 0.16) * min(a, b)
        panes = (int(P.rng.integers(1, 3)), int(P.rng.integers(1, 3)))
        _frame(P, a, b, bar, P.u(0.03, 0.2), "frame", panes)
        if P.chance(0.4):  # feet
            for s in (-1, 1):
                P.box([s * a * 0.3, -b / 2 - bar / 2, 0], [bar, bar, P.u(0.2, 0.4)], "feet")
    elif kind == "handle":
        if P.chance(0.5):
            w, h, d = P.u(0.3, 0.6), P.u(0.3, 0.7), P.u(0.2, 0.5)
            P.box([0, 0, 0], [w, h, d], "body", r=P.u(0, 0.2) * min(w, h, d))
            x0 = w / 2
        else:
            w, h = P.u(0.15, 0.3), P.u(0.3, 0.8)
            P.cyl([0, -h / 2, 0], [0, h / 2, 0], w, "body")
            x0 = w * 0.97
        t = P.u(0.02, 0.05)
        hh = h * P.u(0.5, 0.85)
        out = max(P.u(0.12, 0.3), 3 * t)
        _handle(P, x0, P.u(-0.1, 0.1) * h, hh, out, t, "handle")
        if P.chance(0.4):
            _handle(P, -x0, 0.0, hh, out, t, "handle", side=-1.0)
        if P.chance(0.3):  # a handle on top
            pts = [np.array([math.cos(a2) * x0 * 0.6, h / 2 - t + math.sin(a2) * out, 0.0]) for a2 in np.linspace(0, math.pi, 9)]
            _chain(P, pts, t, "handle")
    else:  # grille: bars across bars, several holes
        a, b = P.u(0.5, 1.0), P.u(0.5, 1.0)
        nx, ny = int(P.rng.integers(2, 5)), int(P.rng.integers(1, 4))
        bar = min(a / nx, b / (ny + 1)) * P.u(0.15, 0.3)
        _frame(P, a, b, bar, bar * P.u(1.0, 3.0), "frame", (nx, ny + 1))
    if P.chance(0.7):
        rotate_all(P, random_rotation(P))


def geo_blobs(P: Parts) -> None:
    """Ellipsoid clusters, stacked tilted ellipsoids, lathe-like solids, bent chains of ellipsoids."""
    kind = P.pick(["cluster", "stack", "lathe", "caterpillar"])
    if kind == "cluster":
        blobs = [P.ellipsoid([0, 0, 0], [P.u(0.15, 0.4) for _ in range(3)], "b0", R=random_rotation(P))]
        for k in range(1, int(P.rng.integers(3, 9))):
            parent = blobs[int(P.rng.integers(len(blobs)))]
            anchor = inside_point(P, parent, shell=0.5)
            out = _unit(anchor - parent.center)
            radii = np.array([_log_u(P, 0.06, 0.35) for _ in range(3)])
            Rb = random_rotation(P)
            blobs.append(attach(P, lambda c, Rb=Rb, radii=radii: Ellipsoid(c, Rb, radii), anchor, out, f"b{k % 3}"))
    elif kind == "stack":
        y, prev_r = 0.0, P.u(0.15, 0.35)
        x = np.zeros(3)
        for k in range(int(P.rng.integers(3, 7))):
            r = np.array([prev_r * P.u(0.6, 1.3), prev_r * P.u(0.35, 0.9), prev_r * P.u(0.6, 1.3)])
            tilt = rotation(_random_direction(P), P.u(0, 0.6))
            c = x + np.array([0.0, y + r[1] * 0.8, 0.0])
            P.ellipsoid(c, r, f"s{k % 2}", R=tilt)
            y += r[1] * 1.5
            x = x + np.array([P.u(-0.3, 0.3), 0.0, P.u(-0.3, 0.3)]) * r[0]
            prev_r = float(r[[0, 2]].mean())
    elif kind == "lathe":
        H = P.u(0.5, 1.0)
        n = int(P.rng.integers(10, 20))
        base = P.u(0.1, 0.3)
        terms = [(P.u(0.02, 0.12), P.u(0.5, 3.0), P.u(0, 2 * math.pi)) for _ in range(3)]

        def prof(y: float) -> float:
            return max(0.03, base + sum(a * math.sin(f * 2 * math.pi * y / H + ph) for a, f, ph in terms))

        ys = np.linspace(0, H, n + 1)
        for k in range(n):
            P.cone([0, ys[k], 0], [0, ys[k + 1], 0], prof(ys[k]), prof(ys[k + 1]), "body" if k < n * 0.6 else "top")
        if P.chance(0.5):  # a knob
            P.sphere([0, H, 0], prof(H) * P.u(0.6, 1.2), "top")
        if P.chance(0.4):  # an off-axis bulge
            P.ellipsoid([prof(H * 0.4) * 0.7, H * 0.4, 0], [prof(H * 0.4) * 0.6] * 3, "body")
    else:  # caterpillar: ellipsoids along a bent curve, radii varying smoothly
        n = int(P.rng.integers(5, 12))
        p, d = np.zeros(3), _random_direction(P)
        r0, dr = P.u(0.08, 0.18), P.u(-0.4, 0.4)
        turn = P.u(0.1, 0.5)
        for k in range(n):
            r = r0 * (1 + dr * math.sin(math.pi * k / max(n - 1, 1)))
            Rk = frame_from_y(d)
            P.ellipsoid(p, [r, r * P.u(1.1, 1.6), r * P.u(0.7, 1.0)], f"c{k % 2}", R=Rk)
            d = _unit(d + turn * _random_direction(P))
            p = p + d * r * P.u(0.8, 1.3)
    if P.chance(0.6):
        rotate_all(P, random_rotation(P))


# --------------------------------------------------------------------------- out of distribution


def _tube(P: Parts, curve: np.ndarray, radius: float, n_groups: int) -> None:
    """A closed or open tube of capsules through the points ``curve (N, 3)``, in ``n_groups`` texture groups."""
    n = len(curve) - 1
    _chain(P, list(curve), radius, [f"tube{min(k * n_groups // n, n_groups - 1)}" for k in range(n)])


def _safe_radius(curve: np.ndarray, wanted: float, skip: int) -> float:
    """``wanted``, capped below half the smallest distance between points ``skip`` or more apart along the curve."""
    d = np.linalg.norm(curve[:, None, :] - curve[None, :, :], axis=-1)
    n = len(curve)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    gap = np.minimum(np.abs(i - j), n - np.abs(i - j))
    far = d[gap >= skip]
    return float(min(wanted, 0.4 * far.min())) if far.size else wanted


def ood_knots(P: Parts) -> None:
    """Torus knots, Lissajous knots, helices and conical spirals, as tubes of capsules."""
    kind = P.pick(["torus_knot", "torus_knot", "lissajous", "helix", "spiral"])
    if kind == "torus_knot":
        p, q = P.pick([(2, 3), (2, 5), (3, 4), (3, 5), (2, 7), (3, 2), (5, 2)])
        R0, a = 1.0, P.u(0.3, 0.55)
        t = np.linspace(0, 2 * math.pi, 12 * max(p, q) + 1)
        curve = np.stack([(R0 + a * np.cos(q * t)) * np.cos(p * t), a * np.sin(q * t) * P.u(0.6, 1.4), (R0 + a * np.cos(q * t)) * np.sin(p * t)], 1)
        wanted, closed = P.u(0.08, 0.2), True
    elif kind == "lissajous":
        nx, ny, nz = P.pick([(3, 2, 5), (3, 2, 7), (3, 4, 5), (4, 3, 5)])
        t = np.linspace(0, 2 * math.pi, 12 * max(nx, ny, nz) + 1)
        scale = np.array([P.u(0.7, 1.0) for _ in range(3)])
        best = -1.0
        for _ in range(12):  # phases whose strands stay apart (some nearly cross)
            px, py = P.u(0, 2 * math.pi), P.u(0, 2 * math.pi)
            c = np.stack([np.cos(nx * t + px), np.cos(ny * t + py), np.cos(nz * t)], 1) * scale
            gap = _safe_radius(c[:-1], 1.0, skip=6)
            if gap > best:
                best, curve = gap, c
        wanted, closed = P.u(0.05, 0.12), True
    elif kind == "helix":
        turns = P.u(2.0, 6.0)
        t = np.linspace(0, 2 * math.pi * turns, int(12 * turns) + 1)
        r, pitch = P.u(0.3, 0.6), P.u(0.15, 0.4)
        curve = np.stack([r * np.cos(t), pitch * t / (2 * math.pi), r * np.sin(t)], 1)
        wanted, closed = P.u(0.03, 0.08), False
    else:  # conical or flat spiral
        turns = P.u(2.0, 5.0)
        t = np.linspace(0, 2 * math.pi * turns, int(14 * turns) + 1)
        r = 0.1 + 0.5 * t / t[-1]
        rise = P.u(0.0, 0.6)
        curve = np.stack([r * np.cos(t), rise * t / t[-1], r * np.sin(t)], 1)
        wanted, closed = P.u(0.02, 0.05), False
    if closed:
        curve[-1] = curve[0]
    radius = _safe_radius(curve[:-1] if closed else curve, wanted, skip=6)
    _tube(P, curve, radius, int(P.rng.integers(1, 4)))
    if kind == "spiral" and P.chance(0.5):  # an axle through the centre
        P.cyl([0, -0.05, 0], [0, float(curve[:, 1].max()) + 0.05, 0], 0.1 + radius * 0.5, "axle")  # holds the inner end
    rotate_all(P, random_rotation(P))


# --------------------------------------------------------------------------- validation


def _spread_directions(P: Parts, n: int, max_angle: float) -> list[np.ndarray]:
    """``n`` unit vectors within ``max_angle`` (radians) of +Y, spread by a jittered golden spiral."""
    out = []
    for k in range(n):
        cos_t = 1 - (1 - math.cos(max_angle)) * (k + P.u(0.2, 0.8)) / n
        phi = k * math.pi * (3 - math.sqrt(5)) + P.u(-0.3, 0.3)
        sin_t = math.sqrt(max(1 - cos_t * cos_t, 0.0))
        out.append(np.array([sin_t * math.cos(phi), cos_t, sin_t * math.sin(phi)]))
    return out


def val_clusters(P: Parts) -> None:
    """Crystal clusters, urchins, jacks and towers of turned slabs: spikes and overhangs."""
    kind = P.pick(["crystals", "urchin", "jack", "tower"])
    if kind == "crystals":
        P.ellipsoid([0, 0, 0], [P.u(0.25, 0.45), P.u(0.08, 0.15), P.u(0.25, 0.45)], "base")
        for k, d in enumerate(_spread_directions(P, int(P.rng.integers(5, 13)), P.u(0.35, 1.2))):
            w, length = P.u(0.07, 0.16), P.u(0.4, 1.1)
            R = frame_from_y(d) @ rotation([0, 1, 0], P.u(0, math.pi))
            P.box(d * length / 2, [w, length, w * P.u(0.6, 1.0)], f"prism{k % 3}", R=R)
            P.cone(d * length, d * (length + w * P.u(0.8, 2.0)), w * 0.55, w * 0.08, f"prism{k % 3}")
    elif kind == "urchin":
        r = P.u(0.2, 0.35)
        P.sphere([0, 0, 0], r, "body")
        for k, d in enumerate(_spread_directions(P, int(P.rng.integers(8, 21)), math.pi)):
            length = r + P.u(0.3, 0.8)
            P.cone(d * r * 0.5, d * length, P.u(0.05, 0.1), P.u(0.02, 0.04), f"spike{k % 2}")
    elif kind == "jack":
        R0 = random_rotation(P)
        n_axes = int(P.rng.integers(3, 5))
        axes = [np.eye(3)[i] for i in range(3)] + [_unit(np.ones(3))]
        for k in range(n_axes):
            d = _unit(R0 @ axes[k] + 0.25 * _random_direction(P))
            half, rad = P.u(0.5, 0.9), P.u(0.05, 0.11)
            P.capsule(-d * half, d * half, rad, f"rod{k % 2}")
            for end in (-1, 1):
                P.sphere(end * d * half, rad * P.u(1.4, 2.4), "balls")
    else:  # tower of slabs, each turned about +Y and shifted against the one below
        # Centres move by at most 0.08 per axis: the midpoint of two neighbours lies within
        # both slabs (half sizes ≥ 0.075), so the tower stays one piece, posts included.
        y, n = 0.0, int(P.rng.integers(4, 9))
        c = np.zeros(3)
        for k in range(n):
            h = P.u(0.06, 0.18)
            P.box([c[0], y + h / 2, c[2]], [P.u(0.3, 0.9), h, P.u(0.15, 0.5)], f"slab{k % 3}", R=rotation([0, 1, 0], P.u(0, math.pi)))
            y += h
            step = np.array([P.u(-0.08, 0.08), 0.0, P.u(-0.08, 0.08)])
            if k < n - 1 and P.chance(0.5):  # a post between slabs: a gap under the next one
                post, m = P.u(0.1, 0.3), c + step / 2
                P.cyl([m[0], y - 0.01, m[2]], [m[0], y + post + 0.01, m[2]], P.u(0.05, 0.1), "posts")
                y += post
            c = c + step
    if P.chance(0.6):
        rotate_all(P, random_rotation(P))


def _with_fast_meshes(gen: Callable[[Parts], None]) -> Callable[[Parts], None]:
    def run(P: Parts) -> None:
        gen(P)
        fast_meshes(P)

    run.__name__, run.__doc__ = gen.__name__, gen.__doc__
    return run


FAMILY_GENERATORS: dict[str, Callable[[Parts], None]] = {
    sid: _with_fast_meshes(gen)
    for sid, gen in (
        ("90000001", geo_compose),
        ("90000002", geo_thin),
        ("90000003", geo_concave),
        ("90000004", geo_holes),
        ("90000005", geo_blobs),
        ("90000101", ood_knots),
        ("90000201", val_clusters),
    )
}
OOD_SYNSETS = frozenset(s for s, _ in OOD_FAMILIES)


def family_texture(synset: str, rng: np.random.Generator) -> SolidTexture:
    """The texture of one part group of a family object, drawn from ``rng``.

    The OOD family gets only the kept-out kinds (:func:`random_ood_texture`). The training
    families get, per group: a plain single colour (15 %), a low-contrast two-colour noise
    (15 %) or a texture of the categories (:func:`random_texture`, 70 %).
    """
    if synset in OOD_SYNSETS:
        return random_ood_texture(rng)
    u = float(rng.random())
    if u < 0.15:  # plain: one colour, the faintest grain
        return SolidTexture("noise", random_palette(rng, 1), 8.0, detail=float(rng.uniform(0.0, 0.08)), detail_frequency=60.0, salt=int(rng.integers(0, 2**31)))
    if u < 0.30:  # low contrast: two close shades
        base = random_palette(rng, 1)[0]
        other = np.clip(base * rng.uniform(0.8, 1.2) + rng.uniform(-0.06, 0.06, 3), 0.0, 1.0)
        return SolidTexture(
            "noise",
            np.stack([base, other]),
            float(rng.uniform(2, 6)),
            offset=rng.uniform(-100, 100, size=3),
            detail=float(rng.uniform(0.03, 0.15)),
            detail_frequency=float(rng.uniform(40, 80)),
            salt=int(rng.integers(0, 2**31)),
        )
    return random_texture(rng)
