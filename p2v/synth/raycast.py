"""Headless rendering of procedural objects by ray casting (open3d's Embree ``RaycastingScene``).

Camera model: docs/conventions.md. ``x_cam = R X + t``, OpenCV axes, K in pixels, pixel
``(i, j)``'s centre at ``(i + 0.5, j + 0.5)``. One primary ray per pixel (per sub-pixel
when super-sampling) through that centre; Blinn–Phong shading (ambient + diffuse +
specular) with one directional light and a shadow ray per hit. The texture and the normal
(the SDF gradient of the hit part, so curved parts look smooth despite the tessellation) are
evaluated at hit points only.

Anti-aliasing: ``supersample=s`` renders ``s·W × s·H`` with K scaled by ``s`` about the
corner origin (exactly the same camera), then averages ``s × s`` blocks; alpha is then the
fractional coverage and the colour is the coverage-weighted mean (straight, not
premultiplied alpha, like the R2N2 PNGs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Light:
    """A directional light.

    Attributes:
        direction: unit vector from the surface *toward* the light, world frame.
        intensity: diffuse/specular scale.
        ambient: ambient term.
        specular: specular strength.
        shininess: Blinn–Phong exponent.
    """

    direction: np.ndarray
    intensity: float = 0.9
    ambient: float = 0.3
    specular: float = 0.25
    shininess: float = 24.0


def random_light(rng: np.random.Generator, R: np.ndarray) -> Light:
    """A light from the camera's side and above, random direction and power, for camera ``R``."""
    # In camera axes (+X right, +Y down, +Z forward): toward the viewer is -Z, up is -Y.
    d_cam = np.array([rng.uniform(-1.0, 1.0), -rng.uniform(0.2, 1.2), -rng.uniform(0.3, 1.0)])
    d = np.asarray(R).T @ d_cam
    d = d / np.linalg.norm(d)
    return Light(d, intensity=float(rng.uniform(0.7, 1.1)), ambient=float(rng.uniform(0.3, 0.45)), specular=float(rng.uniform(0.1, 0.4)), shininess=float(rng.uniform(8, 48)))


_DIR_CACHE: dict[tuple, np.ndarray] = {}


def _camera_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions in camera axes through every pixel centre, ``(H, W, 3)`` float32 (cached by K, size)."""
    key = (tuple(np.round(np.asarray(K, dtype=np.float64).ravel(), 9)), int(width), int(height))
    d = _DIR_CACHE.get(key)
    if d is None:
        K = np.asarray(K, dtype=np.float64)
        fx, sk, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
        y = (np.arange(height) + 0.5 - cy) / fy
        x = (np.arange(width)[None, :] + 0.5 - cx - sk * y[:, None]) / fx  # K⁻¹ [u, v, 1] with skew
        d = np.stack([x, np.broadcast_to(y[:, None], x.shape), np.ones_like(x)], axis=-1)
        d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
        if len(_DIR_CACHE) > 8:
            _DIR_CACHE.clear()
        _DIR_CACHE[key] = d
    return d


def camera_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Primary rays ``(h, w, 6)`` float32 ``[origin, unit direction]`` through pixel centres.

    ``window = (x0, y0, x1, y1)`` restricts them to columns ``x0..x1-1`` and rows ``y0..y1-1``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    x0, y0, x1, y1 = window or (0, 0, width, height)
    d_cam = _camera_directions(K, width, height)[y0:y1, x0:x1]
    rays = np.empty(d_cam.shape[:2] + (6,), dtype=np.float32)
    rays[..., :3] = (-R.T @ t).astype(np.float32)
    np.matmul(d_cam, R.astype(np.float32), out=rays[..., 3:])  # world direction = Rᵀ d_cam
    return rays


def cast(scene, rays: np.ndarray) -> dict[str, np.ndarray]:
    """First hits of ``rays (…, 6)``: ``t_hit`` (``inf`` on a miss), ``geometry_ids``, ``primitive_ids``, ``primitive_uvs``."""
    import open3d as o3d

    ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)), nthreads=1)
    return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs")}


def shade(obj, points: np.ndarray, view_dirs: np.ndarray, normals: np.ndarray, part_ids: np.ndarray, light: Light, scene) -> np.ndarray:
    """Shaded colour ``(N, 3)`` float32 in [0, 1] of hit ``points`` seen along unit ``view_dirs``."""
    import open3d as o3d

    n = normals
    # Face the normal toward the viewer (hits on inner faces of overlapping parts).
    n = np.where((np.einsum("ij,ij->i", n, view_dirs) > 0)[:, None], -n, n)
    albedo = obj.color(points, part_ids)
    l = np.asarray(light.direction, dtype=np.float32)
    ndl = n @ l
    lit = np.flatnonzero(ndl > 0)
    vis = np.zeros(len(points), dtype=bool)
    if len(lit):
        srays = np.empty((len(lit), 6), dtype=np.float32)
        srays[:, :3] = points[lit] + n[lit] * 2e-4 + l * 1e-4
        srays[:, 3:] = l
        occluded = scene.test_occlusions(o3d.core.Tensor(srays), tnear=0.0, tfar=100.0, nthreads=1).numpy()
        vis[lit] = ~occluded
    diffuse = np.where(vis, ndl, np.float32(0.0))
    h = l[None, :] - view_dirs
    h *= (1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", h, h)), 1e-12))[:, None]
    spec = np.where(vis, np.maximum(np.einsum("ij,ij->i", n, h), 0.0) ** np.float32(light.shininess), np.float32(0.0))
    rgb = albedo * (light.ambient + light.intensity * diffuse)[:, None]
    rgb += (light.intensity * light.specular * spec)[:, None]
    return np.clip(rgb, 0.0, 1.0, out=rgb)


def projected_window(vertices_bounds: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, margin: int = 2) -> tuple[int, int, int, int]:
    """Pixel rectangle ``(x0, y0, x1, y1)`` that contains the projection of a ``(2, 3)`` box.

    Falls back to the whole image when a corner is behind the camera.
    """
    lo, hi = np.asarray(vertices_bounds, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = corners @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3)
    if (cam[:, 2] <= 1e-6).any():
        return 0, 0, width, height
    uv = (cam @ np.asarray(K, dtype=np.float64).T)
    uv = uv[:, :2] / uv[:, 2:]
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - margin, 0, width))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + margin, 0, width))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - margin, 0, height))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + margin, 0, height))
    return x0, y0, x1, y1


def render_linear(obj, K, R, t, width: int, height: int, light: Light, scene=None, window=None, buffers: bool = False):
    """One sample per pixel through each pixel centre: premultiplied ``rgba float32 (H, W, 4)``.

    Only rays inside ``window = (x0, y0, x1, y1)`` (default: the projected bounding box of
    ``obj``) are cast; everything else is transparent. With ``buffers=True`` also returns the
    depth along the optical axis ``(H, W)`` (``inf`` on a miss) and the hit part (geometry id)
    ``(H, W) int32`` (``-1`` on a miss): ``(rgba, depth, ids)``.
    """
    R = np.asarray(R, dtype=np.float64)
    scene = obj.raycasting_scene() if scene is None else scene
    if window is None:
        window = projected_window(obj.bounds, K, R, t, width, height)
    x0, y0, x1, y1 = window
    img = np.zeros((height, width, 4), dtype=np.float32)
    depth = np.full((height, width), np.inf, dtype=np.float32) if buffers else None
    ids = np.full((height, width), -1, dtype=np.int32) if buffers else None
    if x1 > x0 and y1 > y0:
        rays = camera_rays(K, R, t, width, height, window).reshape(-1, 6)
        ans = cast(scene, rays)
        t_hit = ans["t_hit"]
        idx = np.flatnonzero(np.isfinite(t_hit))
        if len(idx):
            hw = (y1 - y0, x1 - x0)
            d = rays[idx, 3:]
            p = rays[idx, :3] + d * t_hit[idx, None]
            gid = ans["geometry_ids"][idx].astype(np.int64)
            nrm = obj.interpolated_normals(gid, ans["primitive_ids"][idx].astype(np.int64), ans["primitive_uvs"][idx])
            sub = np.zeros((hw[0] * hw[1], 4), dtype=np.float32)
            sub[idx, :3] = shade(obj, p, d, nrm, gid, light, scene)
            sub[idx, 3] = 1.0
            img[y0:y1, x0:x1] = sub.reshape(hw + (4,))
            if buffers:
                dsub = np.full(hw[0] * hw[1], np.inf, dtype=np.float32)
                dsub[idx] = t_hit[idx] * (d @ R[2].astype(np.float32))
                isub = np.full(hw[0] * hw[1], -1, dtype=np.int32)
                isub[idx] = gid
                depth[y0:y1, x0:x1] = dsub.reshape(hw)
                ids[y0:y1, x0:x1] = isub.reshape(hw)
    return (img, depth, ids) if buffers else img


def resolve_light(light, R) -> Light:
    if light is None:
        d = np.array([0.4, -0.8, -0.5])
        return Light(np.asarray(R, dtype=np.float64).T @ (d / np.linalg.norm(d)))
    if isinstance(light, np.random.Generator):
        return random_light(light, R)
    return light


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor × factor`` blocks of a premultiplied ``(H, W, C)`` float image."""
    import cv2

    h, w = img.shape[0] // factor, img.shape[1] // factor
    # INTER_AREA with an integer factor is exactly the block mean (and 10× faster than numpy).
    return cv2.resize(img[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)


def resample_square(img: np.ndarray, size: int) -> np.ndarray:
    """Area-resample a square premultiplied image ``(N, N, C)`` to ``(size, size, C)``.

    Only the blocks that hold content are resampled: crops aligned to the common grid of
    both resolutions (every ``N / gcd`` source pixels = ``size / gcd`` output pixels) give
    exactly the full-image result, because an area filter only mixes pixels that overlap.
    """
    import cv2

    n = img.shape[0]
    g = math.gcd(n, size)
    bs, bd = n // g, size // g
    out = np.zeros((size, size) + img.shape[2:], dtype=img.dtype)
    a = img[..., 3] if img.ndim == 3 else img
    rows = np.flatnonzero(a.max(axis=1) > 0)
    if not len(rows):
        return out
    cols = np.flatnonzero(a[rows[0] : rows[-1] + 1].max(axis=0) > 0)
    r0, r1 = rows[0] // bs, rows[-1] // bs + 1
    c0, c1 = cols[0] // bs, cols[-1] // bs + 1
    crop = np.ascontiguousarray(img[r0 * bs : r1 * bs, c0 * bs : c1 * bs])
    out[r0 * bd : r1 * bd, c0 * bd : c1 * bd] = cv2.resize(crop, ((c1 - c0) * bd, (r1 - r0) * bd), interpolation=cv2.INTER_AREA)
    return out


def to_rgba8(premultiplied: np.ndarray) -> np.ndarray:
    """Premultiplied float RGBA ``(H, W, 4)`` → straight-alpha ``uint8`` RGBA."""
    out = np.zeros(premultiplied.shape, dtype=np.uint8)
    a = premultiplied[..., 3]
    rows = np.flatnonzero(a.max(axis=1) > 0)
    if not len(rows):
        return out
    cols = np.flatnonzero(a[rows[0] : rows[-1] + 1].max(axis=0) > 0)
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    src = premultiplied[y0:y1, x0:x1]
    ac = src[..., 3]
    tmp = np.empty(src.shape, dtype=np.float32)
    # Un-premultiply: 1/a is 1 where coverage is full; background stays 0.
    inv = np.float32(255.0) / np.maximum(ac, np.float32(1.0 / 512.0))
    np.multiply(src[..., :3], inv[..., None], out=tmp[..., :3])
    tmp[..., 3] = ac * np.float32(255.0)
    tmp += np.float32(0.5)
    np.clip(tmp, 0.0, 255.0, out=tmp)
    out[y0:y1, x0:x1] = tmp.astype(np.uint8)
    return out


def render_view(
    obj,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    light: Light | np.random.Generator | None = None,
    supersample: int = 1,
    scene=None,
    extra_sizes: tuple[int, ...] = (),
):
    """Render ``obj`` through camera ``(K, R, t)`` as ``(H, W, 4) uint8`` RGBA (alpha = coverage).

    Args:
        obj: a :class:`~p2v.synth.shapes.ProceduralObject`.
        K: ``(3, 3)`` intrinsics of the ``width × height`` output image.
        R, t: world→camera rotation ``(3, 3)`` and translation ``(3,)``.
        light: a :class:`Light`, a generator to draw one from, or ``None`` (a fixed light).
        supersample: render at ``s×`` resolution and box-filter down (anti-aliasing).
        scene: the ray-casting scene (default ``obj.raycasting_scene()``, built once per object).
        extra_sizes: also return square copies of these sizes resampled (area filter) from the
            super-sampled render — the same camera with K scaled about the corner origin
            (docs/conventions.md). Each must be ≤ ``supersample × width``.

    Returns:
        the RGBA image, or ``(image, [copies])`` when ``extra_sizes`` is given.
    """
    import cv2

    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be ≥ 1, got {supersample}")
    light = resolve_light(light, R)
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[:2] *= s
    hi = render_linear(obj, Ks, R, t, width * s, height * s, light, scene)
    out = to_rgba8(box_downsample(hi, s) if s > 1 else hi)
    if not extra_sizes:
        return out
    copies = []
    for size in extra_sizes:
        if size > width * s or size > height * s:
            raise ValueError(f"extra size {size} exceeds the super-sampled render {width * s}×{height * s}")
        copies.append(to_rgba8(resample_square(hi, size)))
    return out, copies
