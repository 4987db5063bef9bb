"""Writing reconstructions: meshes, voxel files, pictures (all writes atomic, p2v.io).

Everything here works in the **object frame** of docs/conventions.md: a probability grid
``prob[x, y, z]`` sits where its :class:`~p2v.grid.GridPlacement` puts it, voxel ``i`` at
``translate + (i + 0.5) · scale / R``. Meshes come from marching cubes on the probabilities
at the IoU threshold (0.3 by default), so the surface written is the one the metrics score.
:func:`transform_mesh` moves a result into another frame (e.g. a COLMAP reconstruction's).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.io import atomic_open, atomic_path

log = logging.getLogger(__name__)

MESH_FORMATS = (".obj", ".ply", ".glb")
DEFAULT_LEVEL = 0.3
DEFAULT_VIEWS: tuple[tuple[float, float], ...] = ((30.0, 25.0), (120.0, 25.0), (210.0, 25.0), (300.0, 25.0))
"""(azimuth, elevation) in degrees, R2N2's camera placement (docs/conventions.md)."""


def _volume_numpy(prob, name: str = "prob") -> np.ndarray:
    try:
        import torch

        if isinstance(prob, torch.Tensor):
            prob = prob.detach().cpu().float().numpy()
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    v = np.asarray(prob)
    if v.ndim != 3 or len(set(v.shape)) != 1:
        raise ValueError(f"{name} must be a cubic (R, R, R) grid, got shape {v.shape}")
    return v.astype(np.float32, copy=False)


def _check_placement(v: np.ndarray, placement: GridPlacement) -> None:
    if placement.resolution != v.shape[0]:
        raise ValueError(f"placement resolution {placement.resolution} != grid size {v.shape[0]}")


# --------------------------------------------------------------------------- meshes


class SurfaceMesh:
    """A triangle mesh as arrays, written to .obj, .ply and .glb by numpy alone.

    What :meth:`p2v.Reconstruction.save` writes: importing trimesh costs half a second, most of
    what a one-photo reconstruction takes beside torch. ``vertices (N, 3)``, ``faces (M, 3)``
    (counter-clockwise seen from outside); :meth:`to_trimesh` for everything else.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def export(self, path, file_type: str) -> None:
        """Write to ``path`` as ``file_type`` (obj, ply or glb)."""
        writers = {"obj": self._obj, "ply": self._ply, "glb": self._glb}
        if file_type not in writers:
            raise ValueError(f"unsupported mesh format {file_type!r}")
        with open(path, "wb") as f:
            f.write(writers[file_type]())

    def _obj(self) -> bytes:
        lines = ["# p2v reconstruction"]
        lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in self.vertices.tolist()]
        lines += [f"f {a} {b} {c}" for a, b, c in (self.faces + 1).tolist()]
        return ("\n".join(lines) + "\n").encode()

    def _ply(self) -> bytes:
        head = (
            f"ply\nformat binary_little_endian 1.0\nelement vertex {len(self.vertices)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(self.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
        )
        face = np.zeros(len(self.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"], face["i"] = 3, self.faces
        return head.encode() + self.vertices.astype("<f4").tobytes() + face.tobytes()

    def _glb(self) -> bytes:
        """glTF 2.0 binary: one mesh of float32 positions and uint32 indices (no mesh when empty)."""
        import json
        import struct

        gltf: dict = {"asset": {"version": "2.0", "generator": "p2v"}, "scene": 0, "scenes": [{"nodes": []}]}
        binary = b""
        if len(self.faces):
            pos = self.vertices.astype("<f4")
            idx = self.faces.astype("<u4").reshape(-1)
            pb, ib = pos.tobytes(), idx.tobytes()
            binary = pb + ib
            gltf.update(
                scenes=[{"nodes": [0]}],
                nodes=[{"mesh": 0}],
                meshes=[{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
                accessors=[
                    {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3", "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                    {"bufferView": 1, "componentType": 5125, "count": len(idx), "type": "SCALAR"},
                ],
                bufferViews=[{"buffer": 0, "byteOffset": 0, "byteLength": len(pb), "target": 34962}, {"buffer": 0, "byteOffset": len(pb), "byteLength": len(ib), "target": 34963}],
                buffers=[{"byteLength": len(binary)}],
            )
        js = json.dumps(gltf, separators=(",", ":")).encode()
        js += b" " * (-len(js) % 4)
        binary += b"\0" * (-len(binary) % 4)
        chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
        if binary:
            chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
        return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def volume_to_surface(prob, placement: GridPlacement, level: float = DEFAULT_LEVEL) -> SurfaceMesh:
    """Marching-cubes surface of ``prob (R, R, R)`` at ``level`` as a :class:`SurfaceMesh` in the object frame.

    The grid is padded by one empty voxel so that the surface is closed even where the
    shape touches the border. A marching-cubes vertex at continuous index ``i`` (voxel
    centres at integers) goes to ``translate + (i + 0.5) · scale / R``. Faces are wound
    counter-clockwise seen from outside (positive volume, outward normals). When no voxel
    exceeds ``level`` the result is an empty mesh and a warning is logged.
    """
    from skimage.measure import marching_cubes

    v = _volume_numpy(prob)
    _check_placement(v, placement)
    vmax = float(v.max()) if v.size else 0.0
    if vmax <= level:
        log.warning("the reconstruction is empty: no voxel probability exceeds %.3g (max %.3g); writing an empty mesh", level, vmax)
        return SurfaceMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    verts, faces, _, _ = marching_cubes(np.pad(v, 1, mode="constant", constant_values=0.0), level=level)
    world = placement.index_to_world(verts.astype(np.float64) - 1.0)
    # skimage winds triangles so that their right-hand normals point into the solid
    # (high values); reverse them for outward normals.
    return SurfaceMesh(world, faces[:, ::-1].astype(np.int64))


def volume_to_mesh(prob, placement: GridPlacement, level: float = DEFAULT_LEVEL):
    """:func:`volume_to_surface` as a ``trimesh.Trimesh`` (object frame, closed, outward normals)."""
    return volume_to_surface(prob, placement, level).to_trimesh()


def save_mesh(mesh, path: str | os.PathLike) -> Path:
    """Write ``mesh`` to ``path`` (.obj, .ply or .glb, chosen by the extension), atomically."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_FORMATS:
        raise P2VError(f"unsupported mesh format {path.suffix!r}: use one of {', '.join(MESH_FORMATS)}", path)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=ext[1:])
    return path


def transform_mesh(mesh, matrix):
    """A copy of ``mesh`` with vertices mapped by the 4×4 ``matrix`` (``x' = M [x; 1]``).

    Use it to write a result into another frame, e.g. object → COLMAP world with the
    similarity found by aligning the cameras. Reflections keep outward normals (trimesh
    reverses the winding when ``det < 0``).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"transform_mesh: matrix must be a finite 4x4 array, got shape {m.shape}")
    out = mesh.copy()
    out.apply_transform(m)
    return out


# --------------------------------------------------------------------------- voxels


def save_voxels(prob, placement: GridPlacement, out_dir: str | os.PathLike, stem: str, threshold: float = DEFAULT_LEVEL) -> dict[str, Path]:
    """Write ``<stem>.binvox`` (``prob ≥ threshold``) and ``<stem>.npz`` (probabilities) into ``out_dir``.

    The ``.npz`` holds ``probabilities`` (float16 ``[x, y, z]``), ``translate`` (3,),
    ``scale``, ``resolution`` and ``threshold``; :func:`load_voxels` reads it back.
    Thresholding is inclusive, like the IoU. Returns ``{"binvox": path, "npz": path}``.
    """
    from p2v.data.binvox import write_binvox

    v = _volume_numpy(prob)
    _check_placement(v, placement)
    out_dir = Path(out_dir)
    paths = {"binvox": out_dir / f"{stem}.binvox", "npz": out_dir / f"{stem}.npz"}
    write_binvox(paths["binvox"], v >= threshold, placement)
    with atomic_open(paths["npz"], "wb") as f:
        np.savez_compressed(
            f,
            probabilities=v.astype(np.float16),
            translate=np.asarray(placement.translate, dtype=np.float64),
            scale=np.float64(placement.scale),
            resolution=np.int64(placement.resolution),
            threshold=np.float64(threshold),
        )
    return paths


def load_voxels(path: str | os.PathLike) -> tuple[np.ndarray, GridPlacement, float]:
    """Read a :func:`save_voxels` ``.npz``: ``(probabilities float32 (R, R, R), placement, threshold)``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            prob = z["probabilities"].astype(np.float32)
            placement = GridPlacement(int(z["resolution"]), tuple(float(t) for t in z["translate"]), float(z["scale"]))
            threshold = float(z["threshold"])
    except FileNotFoundError:
        raise P2VError("voxel file not found", path) from None
    except (OSError, KeyError, ValueError) as e:
        raise P2VError(f"not a p2v voxel .npz ({e})", path) from None
    if prob.ndim != 3 or prob.shape[0] != placement.resolution:
        raise P2VError(f"voxel .npz grid {prob.shape} does not match its resolution {placement.resolution}", path)
    return prob, placement, threshold


def save_reconstruction(
    prob,
    placement: GridPlacement,
    out_dir: str | os.PathLike,
    stem: str = "reconstruction",
    threshold: float = DEFAULT_LEVEL,
    mesh_formats: Sequence[str] = (".obj",),
    transform=None,
) -> dict[str, Path]:
    """Write the voxels (.binvox, .npz) and the mesh in each of ``mesh_formats``.

    With ``transform`` (4×4), the meshes are written in that frame instead of the object
    frame (the voxel files keep the object-frame placement). Returns ``{kind: path}``.
    """
    paths = save_voxels(prob, placement, out_dir, stem, threshold)
    mesh = volume_to_mesh(prob, placement, threshold)
    if transform is not None:
        mesh = transform_mesh(mesh, transform)
    for ext in mesh_formats:
        ext = ext if ext.startswith(".") else f".{ext}"
        paths[ext[1:]] = save_mesh(mesh, Path(out_dir) / f"{stem}{ext}")
    return paths


# --------------------------------------------------------------------------- pictures


def _view_camera(center: np.ndarray, radius: float, azimuth: float, elevation: float, size: int):
    """(K, R, t) of a camera on R2N2's orbit around ``center`` framing a sphere of ``radius``."""
    from calib.cameras import look_at, r2n2_intrinsics

    K = r2n2_intrinsics(size)
    half_fov = math.atan(size / 2.0 / K[0, 0])
    dist = 1.08 * radius / math.sin(half_fov)
    az, el = math.radians(azimuth), math.radians(elevation)
    eye = center + dist * np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    R, t = look_at(eye, center)
    return K, R, t, eye


GREY = (0.62, 0.64, 0.68)


def _pixel_grid(size: int) -> np.ndarray:
    """``(size², 3)`` homogeneous pixel centres at ``i + 0.5`` (docs/conventions.md), row-major."""
    j, i = np.mgrid[0:size, 0:size].astype(np.float64) + 0.5
    return np.stack([i, j, np.ones_like(i)], -1).reshape(-1, 3)


def _view_rays(center: np.ndarray, radius: float, azimuth: float, elevation: float, size: int, pix: np.ndarray):
    """``(R, eye, dirs)``: the orbit camera's rotation, centre and unit world rays ``(size², 3)`` through ``pix``."""
    K, R, _, eye = _view_camera(center, radius, azimuth, elevation, size)
    dirs = pix @ np.linalg.inv(K).T @ R  # camera rays in world coordinates (Rᵀ d)
    return R, eye, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def _shade(normals: np.ndarray, dirs: np.ndarray, R: np.ndarray, color=GREY) -> np.ndarray:
    """``(N, 3)`` RGB in [0, 1]: Lambert from a light above-left of the camera plus ambient, normals turned to face it."""
    n = normals * -np.sign(np.sum(normals * dirs, 1, keepdims=True) + 1e-12)  # face the camera (inside walls too)
    # Light from above-left of the camera: the shape reads better than with a pure headlight.
    light = -(0.85 * R[2] + 0.35 * R[1] + 0.35 * R[0])
    light /= np.linalg.norm(light)
    return (0.28 + 0.72 * np.clip(n @ light, 0.0, 1.0))[:, None] * np.asarray(color)


def render_mesh_views(
    mesh,
    views: Sequence[tuple[float, float]] = DEFAULT_VIEWS,
    size: int = 256,
    center=None,
    radius: float | None = None,
    color: tuple[float, float, float] = GREY,
) -> list[np.ndarray]:
    """Shaded pictures ``(size, size, 3) uint8`` of a mesh, grey on white, one per ``(az, el)``.

    Cameras orbit ``center`` (default: the mesh's bounding-box centre) as R2N2's renderer
    places them (+Y up, ``C = d (cos el cos az, sin el, cos el sin az)``), with R2N2's
    intrinsics, far enough to see a sphere of ``radius`` (default: the mesh's extent).
    Rays are cast with open3d's ``RaycastingScene`` (CPU, no display); shading is Lambert
    from a light near the camera plus ambient light.
    """
    import open3d as o3d

    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if center is None:
        center = 0.5 * (verts.min(0) + verts.max(0)) if len(verts) else np.zeros(3)
    center = np.asarray(center, dtype=np.float64)
    if radius is None:
        radius = float(np.linalg.norm(verts - center, axis=1).max()) if len(verts) else 0.5
    radius = max(float(radius), 1e-6)
    scene = None
    if len(faces):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    pix = _pixel_grid(size)
    images = []
    for az, el in views:
        img = np.ones((size * size, 3))
        if scene is not None:
            R, eye, dirs = _view_rays(center, radius, az, el, size, pix)
            rays = np.concatenate([np.broadcast_to(eye, dirs.shape), dirs], 1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))
            mask = np.isfinite(hit["t_hit"].numpy())
            img[mask] = _shade(hit["primitive_normals"].numpy().astype(np.float64)[mask], dirs[mask], R, color)
        images.append((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3))
    return images


def render_volume_views(
    prob,
    placement: GridPlacement,
    views: Sequence[tuple[float, float]] = DEFAULT_VIEWS,
    size: int = 256,
    level: float = DEFAULT_LEVEL,
    radius: float | None = None,
    center=None,
) -> list[np.ndarray]:
    """Pictures ``(size, size, 3) uint8`` of a reconstruction ``prob (R, R, R)`` from ``views``.

    The surface at ``level`` (the iso-surface of the trilinear interpolation of ``prob``,
    empty beyond the grid, as :func:`volume_to_mesh` closes its mesh) is ray-cast directly in
    torch: every pixel's ray is sampled at half a voxel through the occupied voxels' box, the first
    crossing refined linearly, and shaded like :func:`render_mesh_views` (the same cameras,
    light and grey) with the field's gradient as the normal. No mesh and no open3d: about a
    second less per ``p2v reconstruct``. ``radius`` defaults to the cube's half-diagonal (so
    every reconstruction in the same grid is drawn at the same scale), ``center`` to the
    cube's centre. An empty reconstruction gives white pictures.
    """
    import torch
    import torch.nn.functional as F

    v = _volume_numpy(prob)
    _check_placement(v, placement)
    lo = np.asarray(placement.translate, dtype=np.float64)
    center = lo + placement.scale / 2.0 if center is None else np.asarray(center, dtype=np.float64)
    if radius is None:
        radius = placement.scale * math.sqrt(3.0) / 2.0
    r = v.shape[0]
    vol = torch.from_numpy(np.ascontiguousarray(v)).float()[None, None]  # (1, 1, X, Y, Z)
    # d/dx, d/dy, d/dz of the field (index units), sampled with it: the outward normal is -grad.
    padded = F.pad(vol, (1, 1, 1, 1, 1, 1))
    grad = torch.cat([
        (padded[:, :, 2:, 1:-1, 1:-1] - padded[:, :, :-2, 1:-1, 1:-1]),
        (padded[:, :, 1:-1, 2:, 1:-1] - padded[:, :, 1:-1, :-2, 1:-1]),
        (padded[:, :, 1:-1, 1:-1, 2:] - padded[:, :, 1:-1, 1:-1, :-2]),
    ], dim=1)
    pix = _pixel_grid(size)
    vs = placement.scale / r
    step = vs / 2.0
    occupied = np.argwhere(v >= level)
    images = []
    for az, el in views:
        img = np.ones((size * size, 3))
        if len(occupied):
            # Rays through the box of the occupied voxels, one voxel wider (the surface lies inside it).
            blo = lo + (occupied.min(0) - 0.5) * vs
            bhi = lo + (occupied.max(0) + 1.5) * vs
            R, eye, dirs = _view_rays(center, radius, az, el, size, pix)
            with np.errstate(divide="ignore", invalid="ignore"):  # slab test
                inv = 1.0 / dirs
                t0, t1 = (blo - eye) * inv, (bhi - eye) * inv
            tnear = np.nanmax(np.minimum(t0, t1), axis=1).clip(0)
            tfar = np.nanmin(np.maximum(t0, t1), axis=1)
            rays = np.flatnonzero(tfar > tnear)
            if len(rays):
                n = int(math.ceil(float((tfar[rays] - tnear[rays]).max()) / step)) + 2
                d = torch.from_numpy(dirs[rays]).float()
                origin = torch.from_numpy((eye - lo) * (2.0 / placement.scale) - 1.0).float()  # normalised grid coordinates
                ts = torch.from_numpy(tnear[rays]).float()[:, None] + step * torch.arange(n, dtype=torch.float32)[None]
                scale = 2.0 / placement.scale
                pts = origin[None, None] + (ts * scale)[..., None] * d[:, None]  # (N, S, 3)
                val = F.grid_sample(vol, pts.flip(-1)[None, :, :, None], align_corners=False, padding_mode="zeros")[0, 0, :, :, 0]  # (N, S)
                inside = val >= level
                hit = inside.any(1)
                first = inside.float().argmax(1)
                k = first.clamp_min(1)
                rows = torch.arange(len(rays))
                a, b = val[rows, k - 1], val[rows, k]
                frac = torch.where(first > 0, ((level - a) / (b - a).clamp_min(1e-6)).clamp(0, 1), torch.zeros_like(a))
                th = ts[rows, k - 1] + frac * step
                p_hit = origin[None] + (th * scale)[:, None] * d
                g = F.grid_sample(grad, p_hit.flip(-1)[None, :, None, None], align_corners=False, padding_mode="border")[0, :, :, 0, 0].T
                normal = -g.double().numpy()
                normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
                hit = hit.numpy()
                img[rays[hit]] = _shade(normal[hit], dirs[rays][hit], R)
        images.append((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3))
    return images


def _occupied_radius(v: np.ndarray, placement: GridPlacement, level: float, center: np.ndarray) -> float | None:
    """The distance from ``center`` of the farthest voxel at ``level`` or above, plus half a voxel; None if none is."""
    idx = np.argwhere(v >= level)
    if not len(idx):
        return None
    vs = placement.scale / v.shape[0]
    pts = np.asarray(placement.translate) + (idx + 0.5) * vs
    return float(np.linalg.norm(pts - center, axis=1).max() + vs / 2.0)


def _to_rgb(img) -> np.ndarray:
    """uint8 RGB (H, W, 3) from gray, RGB or RGBA (composited over white)."""
    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = np.clip(a * (255.0 if a.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"input image must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[-1] == 4:
        alpha = a[..., 3:].astype(np.float64) / 255.0
        a = (a[..., :3] * alpha + 255.0 * (1 - alpha) + 0.5).astype(np.uint8)
    return a


def preview_size(n_inputs: int, n_views: int, has_gt: bool, tile: int = 192, title: bool = False, max_inputs: int = 8) -> tuple[int, int]:
    """``(width, height)`` in pixels of the :func:`save_preview` picture."""
    cols = max(min(n_inputs, max_inputs), n_views, 1)
    rows = (1 if n_inputs else 0) + 1 + (1 if has_gt else 0)
    return _MARGIN + cols * (tile + _MARGIN), (_TITLE_H if title else 0) + rows * (_LABEL_H + tile + _MARGIN) + _MARGIN


_MARGIN = 8
_LABEL_H = 20
_TITLE_H = 30


def _font(size: int):
    """DejaVu Sans from matplotlib (wide Unicode coverage: °, —, é), else PIL's default font."""
    from PIL import ImageFont

    try:
        import importlib.util

        # matplotlib ships DejaVu Sans; found by path (importing its font manager costs ~0.5 s).
        spec = importlib.util.find_spec("matplotlib")
        path = Path(next(iter(spec.submodule_search_locations))) / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
        if path.is_file():
            return ImageFont.truetype(str(path), size)
        from matplotlib import font_manager

        return ImageFont.truetype(font_manager.findfont("DejaVu Sans", fallback_to_default=True), size)
    except Exception:  # noqa: BLE001 - any font problem: fall back, a caption is not worth a crash
        try:
            return ImageFont.load_default(size=size)
        except TypeError:  # Pillow without FreeType: the bitmap font takes no size
            return ImageFont.load_default()


def save_preview(
    path: str | os.PathLike,
    input_images: Sequence[np.ndarray],
    prob,
    placement: GridPlacement,
    gt=None,
    title: str | None = None,
    views: Sequence[tuple[float, float]] = DEFAULT_VIEWS,
    tile: int = 192,
    level: float = DEFAULT_LEVEL,
    max_inputs: int = 8,
) -> Path:
    """One PNG: the input views in a row, the reconstruction from each of ``views`` below,
    and the ground truth (``gt (R', R', R')`` in the same cube, e.g. a binvox) in a third row.

    Every row is named and every tile is ``tile`` pixels square, tagged with its input
    number or viewing angle; at most ``max_inputs`` inputs are shown (the row's name says
    how many there were). The size is :func:`preview_size`.
    Reconstruction and ground truth are drawn at the same scale from the same cameras.
    """
    from PIL import Image, ImageDraw, ImageFont

    path = Path(path)
    n_in = len(input_images)
    shown = list(input_images[:max_inputs])
    width, height = preview_size(n_in, len(views), gt is not None, tile, title is not None, max_inputs)
    canvas = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(canvas)
    font, big = _font(14), _font(18)
    y = _MARGIN // 2
    if title is not None:
        draw.text((_MARGIN, y + 2), title, fill=(0, 0, 0), font=big)
        y += _TITLE_H
    else:
        y = 0

    small = _font(max(9, min(13, tile // 12)))

    def put_row(heading: str, images: list[np.ndarray], tags: list[str], y0: int) -> int:
        # The row's name goes in the band above it; each tile carries a short tag in its
        # bottom-left corner, so captions never run into the next tile.
        draw.text((_MARGIN, y0 + 3), heading, fill=(30, 30, 30), font=font)
        for c, (img, tag) in enumerate(zip(images, tags)):
            x0, t0 = _MARGIN + c * (tile + _MARGIN), y0 + _LABEL_H
            im = Image.fromarray(_to_rgb(img))
            im.thumbnail((tile, tile), Image.Resampling.LANCZOS)
            if im.width < tile and im.height < tile:  # small inputs (137 px) are enlarged to fill
                s = tile / max(im.width, im.height)
                im = im.resize((max(1, round(im.width * s)), max(1, round(im.height * s))), Image.Resampling.LANCZOS)
            canvas.paste(im, (x0 + (tile - im.width) // 2, t0 + (tile - im.height) // 2))
            draw.rectangle([x0 - 1, t0 - 1, x0 + tile, t0 + tile], outline=(200, 200, 200))
            bbox = draw.textbbox((0, 0), tag, font=small)
            tx, ty = x0 + 3, t0 + tile - (bbox[3] - bbox[1]) - 7
            draw.rectangle([tx - 2, ty - 1, tx + bbox[2] + 2, ty + bbox[3] + 1], fill=(255, 255, 255))
            draw.text((tx, ty - bbox[1] + 1), tag, fill=(90, 90, 90), font=small)
        return y0 + _LABEL_H + tile + _MARGIN

    if n_in:
        heading = f"input views ({n_in})" if n_in <= len(shown) else f"input views (first {len(shown)} of {n_in})"
        y = put_row(heading, shown, [str(k + 1) for k in range(len(shown))], y)
    v = _volume_numpy(prob)
    _check_placement(v, placement)
    grids = {f"reconstruction (surface at p = {level:g})": (v, placement, level)}
    if gt is not None:
        g = _volume_numpy(gt, "gt")
        grids["ground truth"] = (g, placement.with_resolution(g.shape[0]), 0.5)
    # One centre and radius for both rows, so that they are drawn at the same scale.
    center = np.asarray(placement.translate, dtype=np.float64) + placement.scale / 2.0
    extents = [e for e in (_occupied_radius(*item, center) for item in grids.values()) if e is not None]
    radius = max(extents) if extents else placement.scale / 2.0
    tags = [f"az {az:g}° el {el:g}°" for az, el in views]
    for name, (grid, place, lev) in grids.items():
        heading = name + (": empty, no voxel above the threshold" if not (grid >= lev).any() else "")
        y = put_row(heading, render_volume_views(grid, place, views, tile, lev, radius, center), tags, y)
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return path
