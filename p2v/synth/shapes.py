"""Solid primitives with exact (or near-exact) signed distances, and the procedural object.

Every primitive carries two descriptions of the same solid:

* ``sdf(points)``: signed distance, negative inside (exact for boxes, rounded boxes, capped
  cylinders/cones, capsules and tori; the usual first-order bound for ellipsoids, exact on the
  surface);
* ``mesh()``: a closed triangle mesh whose vertices lie *on* that surface (an inscribed
  polyhedron: curved parts are tessellated finely enough that the chordal error is < 0.3 % of
  the radius).

A :class:`ProceduralObject` is a union of primitives: its SDF is the minimum of the parts' SDFs
and its mesh the concatenation of the parts' meshes (overlaps are harmless for ray casting).
Objects are normalised like ShapeNet v1 models: +Y up, the mesh's bounding box centred at the
origin with diagonal 1, so everything lies inside ``[-0.5, 0.5]³``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from p2v.grid import GridPlacement
from p2v.synth.profiling import phase

# --------------------------------------------------------------------------- helpers


def rotation(axis: str | np.ndarray, angle: float) -> np.ndarray:
    """3×3 rotation by ``angle`` radians about a named (``"x"``, ``"y"``, ``"z"``) or given axis."""
    if isinstance(axis, str):
        axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[axis]
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = a
    return np.array(
        [
            [c + x * x * (1 - c), x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
            [y * x * (1 - c) + z * s, c + y * y * (1 - c), y * z * (1 - c) - x * s],
            [z * x * (1 - c) - y * s, z * y * (1 - c) + x * s, c + z * z * (1 - c)],
        ]
    )


def frame_from_y(direction: np.ndarray) -> np.ndarray:
    """A rotation whose second column (local +Y) is ``direction`` (normalised)."""
    y = np.asarray(direction, dtype=np.float64)
    y = y / np.linalg.norm(y)
    helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


def _orient_outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Flip all faces if the (closed, consistently wound) mesh has negative signed volume."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum()
    return f[:, ::-1].copy() if vol < 0 else f


def _lathe(profile: list[tuple[float, float]], sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Revolve a profile of ``(radius, y)`` points about +Y; radius-0 points become poles.

    The profile runs from one end of the solid to the other; ends with radius > 0 are capped.
    """
    ang = np.linspace(0.0, 2 * math.pi, sections, endpoint=False)
    ring = np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], axis=1)
    verts: list[np.ndarray] = []
    rings: list[np.ndarray | int] = []  # vertex index array of a ring, or a pole index
    n = 0
    for r, y in profile:
        if r <= 1e-12:
            verts.append(np.array([[0.0, y, 0.0]]))
            rings.append(n)
            n += 1
        else:
            verts.append(ring * r + np.array([0.0, y, 0.0]))
            rings.append(np.arange(n, n + sections))
            n += sections
    faces: list[np.ndarray] = []
    nxt = np.roll(np.arange(sections), -1)
    for a, b in zip(rings[:-1], rings[1:]):
        if isinstance(a, int) and isinstance(b, int):
            continue
        if isinstance(a, int):
            faces.append(np.stack([np.full(sections, a), b[nxt], b], axis=1))
        elif isinstance(b, int):
            faces.append(np.stack([a, a[nxt], np.full(sections, b)], axis=1))
        else:
            faces.append(np.stack([a, a[nxt], b[nxt]], axis=1))
            faces.append(np.stack([a, b[nxt], b], axis=1))
    v = np.concatenate(verts)
    # Caps for open ends.
    for end, y in ((rings[0], profile[0][1]), (rings[-1], profile[-1][1])):
        if not isinstance(end, int):
            c = len(v)
            v = np.concatenate([v, [[0.0, y, 0.0]]])
            faces.append(np.stack([end, end[nxt], np.full(sections, c)], axis=1))
    f = np.concatenate(faces).astype(np.int64)
    # Caps were wound independently of the side: orient each piece consistently by flipping
    # faces whose normal points toward the axis / the solid's centre.
    centre = v.mean(axis=0)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    nrm = np.cross(b - a, c - a)
    tri_c = (a + b + c) / 3
    out = tri_c - centre
    # Side faces: outward is radial; caps: outward is along ±y.
    radial = tri_c * np.array([1.0, 0.0, 1.0])
    is_cap = np.abs(nrm[:, 1]) > 0.999 * np.linalg.norm(nrm, axis=1)
    ref = np.where(is_cap[:, None], out * np.array([0.0, 1.0, 0.0]), radial + 1e-9 * out)
    flip = np.einsum("ij,ij->i", nrm, ref) < 0
    f[flip] = f[flip][:, ::-1]
    return v, f


def _length(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


# --------------------------------------------------------------------------- primitives


@dataclass
class Primitive:
    """A solid in its local frame, placed by ``world = R @ local + center``."""

    center: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64)
        self.R = np.asarray(self.R, dtype=np.float64)

    def to_local(self, p: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` in the local frame, ``(p − center) R`` (written out: no BLAS threads)."""
        q = p - self.center
        R = self.R
        out = np.empty_like(q)
        for k in range(3):  # column by column: long inner loops
            col = q[:, 0] * R[0, k]
            col += q[:, 1] * R[1, k]
            col += q[:, 2] * R[2, k]
            out[:, k] = col
        return out

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance at world points ``(N, 3)`` → ``(N,)``."""
        return self.local_sdf(self.to_local(p))

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V, 3), triangles (F, 3))`` in the world frame, outward wound."""
        v, f = self.local_mesh()
        return v @ self.R.T + self.center, f

    def transformed(self, offset: np.ndarray, scale: float) -> "Primitive":
        """The primitive after ``x → (x - offset) · scale``."""
        raise NotImplementedError

    def local_sdf(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def local_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @property
    def thickness(self) -> float:
        """The part's smallest dimension (the diameter of a rod, the thickness of a plate)."""
        raise NotImplementedError


@dataclass
class Box(Primitive):
    """Box of half extents ``half`` with edges rounded by ``radius`` (≤ min half extent)."""

    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))
    radius: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.half = np.asarray(self.half, dtype=np.float64)
        self.radius = float(min(self.radius, self.half.min() * 0.999))

    def local_sdf(self, q: np.ndarray) -> np.ndarray:
        d = np.abs(q) - (self.half - self.radius)
        dmax = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])
        return _length(np.maximum(d, 0.0)) + np.minimum(dmax, 0.0) - self.radius

    def local_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        h, r = self.half, self.radius
        # Per-axis vertex coordinates: flat faces need only the band edges, the rounded bands
        # get angular steps of ≤ 15°. Vertices are then pushed onto the rounded surface.
        steps = 6 if r > 0 else 0
        axes = []
        for i in range(3):
            inner = h[i] - r
            band = inner + r * np.sin(np.linspace(0, math.pi / 2, steps + 1)) if r > 0 else np.array([h[i]])
            axes.append(np.unique(np.concatenate([-band, band])))
        verts, faces = [], []
        n = 0
        for ax in range(3):
            u, w = [a for a in range(3) if a != ax]
            cu, cw = axes[u], axes[w]
            gu, gw = np.meshgrid(cu, cw, indexing="ij")
            for sign in (-1.0, 1.0):
                p = np.zeros(gu.shape + (3,))
                p[..., ax] = sign * h[ax]
                p[..., u] = gu
                p[..., w] = gw
                nu, nw = gu.shape
                idx = np.arange(nu * nw).reshape(nu, nw) + n
                a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
                quads = np.stack([a, b, c, d], axis=-1).reshape(-1, 4)
                tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
                # (u, w, ax) right-handed iff ax is the axis completing u→w; flip for -sign.
                handed = (u, w, ax) in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
                if handed != (sign > 0):
                    tri = tri[:, ::-1]
                verts.append(p.reshape(-1, 3))
                faces.append(tri)
                n += nu * nw
        v = np.concatenate(verts)
        f = np.concatenate(faces)
        if r > 0:
            inner = np.clip(v, -(h - r), h - r)
            d = v - inner
            v = inner + r * d / np.maximum(_length(d), 1e-12)[:, None]
        # Merge the duplicated edge vertices so the mesh is closed.
        key = np.round(v / (h.max() * 1e-7)).astype(np.int64)
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        v = v[first]
        f = inv.reshape(-1)[f]
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        return v, f[keep]

    def transformed(self, offset, scale):
        return Box((self.center - offset) * scale, self.R, self.half * scale, self.radius * scale)

    @property
    def thickness(self) -> float:
        return 2.0 * float(self.half.min())


@dataclass
class Frustum(Primitive):
    """Capped cone along local Y, ``y ∈ [-h, h]``, radius ``r1`` at ``-h`` and ``r2`` at ``+h`` (cylinder if equal)."""

    h: float = 0.5
    r1: float = 0.5
    r2: float = 0.5

    def local_sdf(self, p: np.ndarray) -> np.ndarray:
        h, r1, r2 = self.h, self.r1, self.r2
        qx = np.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2)
        qy = p[:, 1]
        k1 = np.array([r2, h])
        k2 = np.array([r2 - r1, 2.0 * h])
        cax = qx - np.minimum(qx, np.where(qy < 0.0, r1, r2))
        cay = np.abs(qy) - h
        tt = np.clip(((k1[0] - qx) * k2[0] + (k1[1] - qy) * k2[1]) / (k2 @ k2), 0.0, 1.0)
        cbx = qx - k1[0] + k2[0] * tt
        cby = qy - k1[1] + k2[1] * tt
        s = np.where((cbx < 0.0) & (cay < 0.0), -1.0, 1.0)
        return s * np.sqrt(np.minimum(cax**2 + cay**2, cbx**2 + cby**2))

    def local_mesh(self):
        sections = 48
        return _lathe([(0.0, -self.h), (self.r1, -self.h), (self.r2, self.h), (0.0, self.h)], sections)

    def transformed(self, offset, scale):
        return Frustum((self.center - offset) * scale, self.R, self.h * scale, self.r1 * scale, self.r2 * scale)

    @property
    def thickness(self) -> float:
        return 2.0 * min(self.h, max(self.r1, self.r2))


@dataclass
class Capsule(Primitive):
    """Capsule along local Y: segment ``y ∈ [-h, h]`` swept by a sphere of ``radius``."""

    h: float = 0.5
    radius: float = 0.1

    def local_sdf(self, p):
        q = p.copy()
        q[:, 1] -= np.clip(q[:, 1], -self.h, self.h)
        return _length(q) - self.radius

    def local_mesh(self):
        k = 8
        a = np.linspace(-math.pi / 2, 0, k + 1)
        lower = [(self.radius * math.cos(t), -self.h + self.radius * math.sin(t)) for t in a]
        upper = [(self.radius * math.cos(t), self.h + self.radius * math.sin(t)) for t in -a[::-1]]
        return _lathe(lower + upper, 32)

    def transformed(self, offset, scale):
        return Capsule((self.center - offset) * scale, self.R, self.h * scale, self.radius * scale)

    @property
    def thickness(self) -> float:
        return 2.0 * self.radius


@dataclass
class Ellipsoid(Primitive):
    """Axis-aligned (in the local frame) ellipsoid with semi-axes ``radii``."""

    radii: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))

    def __post_init__(self) -> None:
        super().__post_init__()
        self.radii = np.asarray(self.radii, dtype=np.float64)

    def local_sdf(self, p):
        # Inigo Quilez's bound k0 (k0 - 1) / k1: exact on the surface, within a few percent
        # near it for the moderate axis ratios used here.
        k0 = _length(p / self.radii)
        k1 = _length(p / self.radii**2)
        out = k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
        return np.where(k1 < 1e-12, -self.radii.min(), out)

    def local_mesh(self):
        import trimesh

        s = trimesh.creation.icosphere(subdivisions=4)
        v = np.asarray(s.vertices) * self.radii
        return v, np.asarray(s.faces, dtype=np.int64)

    def transformed(self, offset, scale):
        return Ellipsoid((self.center - offset) * scale, self.R, self.radii * scale)

    @property
    def thickness(self) -> float:
        return 2.0 * float(self.radii.min())


@dataclass
class Torus(Primitive):
    """Torus in the local XZ plane: ring radius ``major``, tube radius ``minor``."""

    major: float = 0.4
    minor: float = 0.1

    def local_sdf(self, p):
        qx = np.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2) - self.major
        return np.sqrt(qx**2 + p[:, 1] ** 2) - self.minor

    def local_mesh(self):
        n, m = 48, 16
        u = np.linspace(0, 2 * math.pi, n, endpoint=False)
        w = np.linspace(0, 2 * math.pi, m, endpoint=False)
        uu, ww = np.meshgrid(u, w, indexing="ij")
        rr = self.major + self.minor * np.cos(ww)
        v = np.stack([rr * np.cos(uu), self.minor * np.sin(ww), rr * np.sin(uu)], axis=-1).reshape(-1, 3)
        idx = np.arange(n * m).reshape(n, m)
        a = idx
        b = np.roll(idx, -1, axis=0)
        c = np.roll(b, -1, axis=1)
        d = np.roll(idx, -1, axis=1)
        f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        return v, _orient_outward(v, f)

    def transformed(self, offset, scale):
        return Torus((self.center - offset) * scale, self.R, self.major * scale, self.minor * scale)

    @property
    def thickness(self) -> float:
        return 2.0 * self.minor


# --------------------------------------------------------------------------- the object


class ProceduralObject:
    """A union of textured primitives, normalised like a ShapeNet v1 model.

    Attributes:
        category: synset id.
        seed: the seed it was generated from.
        parts: the primitives (object frame, normalised).
        textures: one :class:`p2v.synth.textures.SolidTexture` per part.
        vertices: ``(N, 3) float32`` concatenated part meshes.
        triangles: ``(M, 3) int32``.
        triangle_part: ``(M,) int32`` part index of each triangle.
    """

    def __init__(self, category: str, seed: int, parts: list[Primitive], textures: list, normalize: bool = True):
        if not parts:
            raise ValueError("an object needs at least one part")
        self.category = category
        self.seed = int(seed)
        meshes = [p.mesh() for p in parts]
        if normalize:
            allv = np.concatenate([m[0] for m in meshes])
            lo, hi = allv.min(axis=0), allv.max(axis=0)
            offset = (lo + hi) / 2
            scale = 1.0 / float(np.linalg.norm(hi - lo))
            parts = [p.transformed(offset, scale) for p in parts]
            meshes = [((v - offset) * scale, f) for v, f in meshes]
        self.parts = parts
        self.textures = list(textures)
        self.part_meshes = [(v.astype(np.float32), f.astype(np.int32)) for v, f in meshes]
        counts = np.cumsum([0] + [len(v) for v, _ in meshes])
        self.vertices = np.concatenate([v for v, _ in self.part_meshes])
        self.triangles = np.concatenate([f + counts[i] for i, (_, f) in enumerate(self.part_meshes)]).astype(np.int32)
        self.triangle_part = np.concatenate([np.full(len(f), i, np.int32) for i, (_, f) in enumerate(self.part_meshes)])
        self._scene = None
        self._corner_normals = None
        self._corner_normals_t = None
        self._texture_index = None
        self._texture_list = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_scene"] = None  # open3d scenes do not pickle; rebuilt on demand
        return state

    def __repr__(self) -> str:
        return f"ProceduralObject(category={self.category!r}, seed={self.seed}, parts={len(self.parts)}, triangles={len(self.triangles)})"

    def part_sdfs(self, points: np.ndarray) -> np.ndarray:
        """Signed distance to every part, ``(P, N)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.stack([part.sdf(p) for part in self.parts])

    def sdf(self, points: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
        """Signed distance of the union (negative inside) at ``points (N, 3)`` → ``(N,)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(p))
        for s in range(0, len(p), chunk):
            q = p[s : s + chunk]
            d = np.full(len(q), np.inf)
            for part in self.parts:
                np.minimum(d, part.sdf(q), out=d)
            out[s : s + chunk] = d
        return out

    def offset_sdf(self, points: np.ndarray, offsets: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
        """``min_p (sdf_p − offsets[p])`` at ``points (N, 3)``: the union of the parts each grown by its offset."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(p))
        for s in range(0, len(p), chunk):
            q = p[s : s + chunk]
            d = np.full(len(q), np.inf)
            for part, off in zip(self.parts, offsets):
                np.minimum(d, part.sdf(q) - off, out=d)
            out[s : s + chunk] = d
        return out

    def nearest_part(self, points: np.ndarray) -> np.ndarray:
        """Index of the part with the smallest signed distance, ``(N,)``."""
        return np.argmin(self.part_sdfs(points), axis=0)

    def color(self, points: np.ndarray, part_ids: np.ndarray | None = None) -> np.ndarray:
        """Albedo of the solid texture at ``points (N, 3)`` → ``(N, 3)`` in [0, 1].

        Each part has its own texture; ``part_ids`` (e.g. from a ray cast) skips finding the
        part by SDF.
        """
        p = np.asarray(points).reshape(-1, 3)
        ids = self.nearest_part(p) if part_ids is None else np.asarray(part_ids).reshape(-1)
        return np.ascontiguousarray(self.color_t(np.ascontiguousarray(p.T, dtype=np.float32), ids).T)

    def color_t(self, pt: np.ndarray, part_ids: np.ndarray) -> np.ndarray:
        """:meth:`color` at points given as rows ``pt (3, N)`` float32 → rows ``(3, N)`` float32.

        Parts sharing a texture are evaluated together (a texture is a function of the
        position only, so grouping does not change the result).
        """
        tex_ids = self.texture_index[np.asarray(part_ids).reshape(-1)]
        n = pt.shape[1]
        if len(self.texture_list) == 1 or (n and (tex_ids == tex_ids[0]).all()):
            k = int(tex_ids[0]) if n else 0
            return self.texture_list[k].eval_t(pt)
        out = np.empty((3, n), dtype=np.float32)
        for k in np.flatnonzero(np.bincount(tex_ids, minlength=len(self.texture_list))):
            sel = np.flatnonzero(tex_ids == k)
            out[:, sel] = self.texture_list[int(k)].eval_t(np.ascontiguousarray(pt[:, sel]))
        return out

    @property
    def texture_index(self) -> np.ndarray:
        """``(P,) int64``: index of each part's texture in :attr:`texture_list` (distinct textures)."""
        if getattr(self, "_texture_index", None) is None or len(self._texture_index) != len(self.textures):
            distinct: dict[int, int] = {}
            self._texture_index = np.array([distinct.setdefault(id(t), len(distinct)) for t in self.textures], dtype=np.int64)
            self._texture_list = list({id(t): t for t in self.textures}.values())
        return self._texture_index

    @property
    def texture_list(self) -> list:
        """The distinct texture objects of :attr:`textures`, in order of first use."""
        self.texture_index  # noqa: B018  (builds both)
        return self._texture_list

    def normals(self, points: np.ndarray, part_ids: np.ndarray, eps: float = 2e-4) -> np.ndarray:
        """Unit outward normals ``(N, 3)`` float32: the SDF gradient of the given parts."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(p.shape, dtype=np.float64)
        for i, sel in _groups(np.asarray(part_ids).reshape(-1)):
            out[sel] = _sdf_gradient(self.parts[i], p[sel], eps)
        n = np.sqrt(np.einsum("ij,ij->i", out, out))
        return (out / np.maximum(n, 1e-12)[:, None]).astype(np.float32)

    @property
    def corner_normals(self) -> np.ndarray:
        """``(M, 3, 3) float32``: the surface normal at each triangle's three corners.

        The SDF gradient of the triangle's part at each corner pulled 2 % toward the
        centroid, so a corner on a sharp edge takes the normal of its own face: shading
        interpolates these with the hit's barycentrics (smooth curved parts, crisp edges).
        """
        if self._corner_normals is None:
            self._corner_normals = self._compute_corner_normals()
        return self._corner_normals

    def _compute_corner_normals(self) -> np.ndarray:
        with phase("scene build"):
            out = np.empty((len(self.triangles), 3, 3), dtype=np.float32)
            start = 0
            for part, (v, f) in zip(self.parts, self.part_meshes):
                tri = v[f].astype(np.float64)  # (F, 3, 3)
                q = tri + 0.02 * (tri.mean(axis=1, keepdims=True) - tri)
                g = _sdf_gradient(part, q.reshape(-1, 3), 1e-5).reshape(-1, 3, 3)
                g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
                out[start : start + len(f)] = g
                start += len(f)
            return out

    @property
    def triangle_offsets(self) -> np.ndarray:
        """``(P,) int64``: index of each part's first triangle in :attr:`triangles`."""
        if getattr(self, "_triangle_offsets", None) is None:
            self._triangle_offsets = np.cumsum([0] + [len(f) for _, f in self.part_meshes[:-1]]).astype(np.int64)
        return self._triangle_offsets

    def interpolated_normals(self, part_ids: np.ndarray, primitive_ids: np.ndarray, uvs: np.ndarray) -> np.ndarray:
        """Normals ``(N, 3)`` at ray hits from the hit part, triangle and barycentrics ``(N, 2)``."""
        return np.ascontiguousarray(self.interpolated_normals_t(part_ids, primitive_ids, uvs).T)

    def interpolated_normals_t(self, part_ids: np.ndarray, primitive_ids: np.ndarray, uvs: np.ndarray) -> np.ndarray:
        """:meth:`interpolated_normals` as rows ``(3, N)`` float32 (unit length)."""
        if self._corner_normals_t is None:
            # (9, M): corner-major rows [c0x, c0y, c0z, c1x, …] for one gather per hit.
            self._corner_normals_t = np.ascontiguousarray(self.corner_normals.reshape(-1, 9).T)
        tri = self.triangle_offsets[np.asarray(part_ids, dtype=np.int64)] + primitive_ids
        cn = np.take(self._corner_normals_t, tri, axis=1)  # (9, N)
        u = np.ascontiguousarray(uvs[:, 0], dtype=np.float32)
        v = np.ascontiguousarray(uvs[:, 1], dtype=np.float32)
        w = np.float32(1.0) - u - v
        n = cn[0:3] * w
        n += cn[3:6] * u
        n += cn[6:9] * v
        norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        n *= np.float32(1.0) / np.maximum(norm, np.float32(1e-12))
        return n

    def raycasting_scene(self):
        """The open3d Embree scene of this object (one geometry per part), built once."""
        if self._scene is None:
            import open3d as o3d

            with phase("scene build"):
                scene = o3d.t.geometry.RaycastingScene(nthreads=1)
                for v, f in self.part_meshes:
                    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
                self._scene = scene
        return self._scene

    @property
    def part_boxes(self) -> np.ndarray:
        """``(P, 8, 3)``: corners of each part's mesh bounding box in the part's own frame (an oriented box around it)."""
        if getattr(self, "_part_boxes", None) is None:
            boxes = []
            for part, (v, _) in zip(self.parts, self.part_meshes):
                local = (v.astype(np.float64) - part.center) @ part.R
                lo, hi = local.min(axis=0), local.max(axis=0)
                c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                boxes.append(c @ part.R.T + part.center)
            self._part_boxes = np.stack(boxes)
        return self._part_boxes

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` min and max corner of the mesh."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


def _groups(ids: np.ndarray):
    """``(value, indices)`` for each distinct value of ``ids`` (one sort instead of a mask per value)."""
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    cuts = np.flatnonzero(np.diff(sorted_ids)) + 1
    for sel in np.split(order, cuts):
        if len(sel):
            yield int(ids[sel[0]]), sel


def _sdf_gradient(part: Primitive, q: np.ndarray, eps: float) -> np.ndarray:
    """Forward-difference gradient of ``part.sdf`` at ``q (N, 3)`` (not normalised)."""
    f0 = part.sdf(q)
    g = np.empty_like(q)
    for ax in range(3):
        q2 = q.copy()
        q2[:, ax] += eps
        g[:, ax] = part.sdf(q2) - f0
    return g


# --------------------------------------------------------------------------- voxelization

VOXEL_RULES = ("touch", "solid")
TOUCH_MAX_RESOLUTION = 32  # the "touch" rule up to this resolution, "solid" above
THIN_MARGIN = 1e-3  # "solid": thin parts grow to (1 + this) voxels, so a layer of centres always falls inside


def voxel_rule(resolution: int) -> str:
    """The project's occupancy rule at a resolution (docs/conventions.md, "Voxel grid").

    ``"touch"`` up to :data:`TOUCH_MAX_RESOLUTION` (binvox-like, as ShapeNetVox32),
    ``"solid"`` above.
    """
    return "touch" if int(resolution) <= TOUCH_MAX_RESOLUTION else "solid"


def part_offsets(obj: ProceduralObject, voxel_size: float, rule: str) -> np.ndarray:
    """Per-part growth ``(P,)`` in object units that a voxel centre may lie outside a part.

    ``"touch"``: half a voxel for every part (the voxel's centre within half a voxel of the
    surface). ``"solid"``: 0 (the centre inside), except for parts thinner than a voxel,
    which grow to a hair over one voxel (half the missing thickness on each side), so that
    they keep at least one layer of voxels instead of vanishing between the centres.
    """
    if rule == "touch":
        return np.full(len(obj.parts), 0.5 * voxel_size)
    if rule == "solid":
        target = voxel_size * (1.0 + THIN_MARGIN)
        return np.array([max(0.0, 0.5 * (target - p.thickness)) for p in obj.parts])
    raise ValueError(f"rule must be one of {VOXEL_RULES}, got {rule!r}")


def voxelize(obj: ProceduralObject, placement: GridPlacement, rule: str | None = None, lipschitz: float = 1.5) -> np.ndarray:
    """Occupancy ``[x, y, z]`` (bool, ``R³``) of ``obj`` on ``placement``'s grid.

    A voxel is occupied when its centre lies within :func:`part_offsets` of some part:
    ``rule="touch"`` (the solid touches the voxel: signed distance at the centre below half
    a voxel), ``rule="solid"`` (the centre inside the solid, every part at least one voxel
    thick), or ``None`` for the project's rule at that resolution (:func:`voxel_rule`).

    Coarse to fine: cells of a coarse grid whose centre's distance is farther from the
    threshold than ``lipschitz × (distance to the farthest fine centre)`` are filled (or left
    empty) wholesale; only cells near the surface are refined. ``lipschitz`` > 1 covers the
    ellipsoid bound's slack; the result equals dense evaluation (tested).
    """
    res = int(placement.resolution)
    vs = placement.voxel_size
    rule = voxel_rule(res) if rule is None else rule
    offsets = part_offsets(obj, vs, rule)
    if rule == "touch":
        thr, dist = 0.5 * vs, obj.sdf  # the same test as sdf − offset < 0, one subtraction fewer
    else:
        thr, dist = 0.0, lambda q: obj.offset_sdf(q, offsets)
    t0 = np.asarray(placement.translate, dtype=np.float64)
    # Coarsest level: res / 2^k ≥ 8 (exact when res is not a power of two times that).
    r0 = res
    while r0 % 2 == 0 and r0 > 16:
        r0 //= 2
    f0 = res // r0  # fine voxels per coarse cell along an axis
    idx = np.stack(np.meshgrid(*[np.arange(r0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    occ = np.zeros((res, res, res), dtype=bool)
    cells = idx  # integer cell coordinates at the current level
    size = f0  # fine voxels per cell side at the current level
    sub = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    while True:
        # Cell centre in world units; every fine voxel centre inside is within `reach` of it.
        centres = t0 + (cells * size + size / 2.0) * vs
        d = dist(centres)
        if size == 1:
            c = cells[d < thr]
            occ[c[:, 0], c[:, 1], c[:, 2]] = True
            break
        reach = lipschitz * math.sqrt(3) * (size - 1) / 2.0 * vs
        full = cells[d < thr - reach]
        if len(full):
            # Fill whole cells at once: mark them on this level's grid, then upsample.
            lvl = np.zeros((res // size,) * 3, dtype=bool)
            lvl[full[:, 0], full[:, 1], full[:, 2]] = True
            occ |= lvl.repeat(size, 0).repeat(size, 1).repeat(size, 2)
        near = cells[np.abs(d - thr) <= reach]
        if len(near) == 0:
            break
        cells = (near[:, None, :] * 2 + sub[None]).reshape(-1, 3)
        size //= 2
    return occ
