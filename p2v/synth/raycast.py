"""Headless rendering of procedural objects by ray casting (open3d's Embree ``RaycastingScene``).

Camera model: docs/conventions.md. ``x_cam = R X + t``, OpenCV axes, K in pixels, pixel
``(i, j)``'s centre at ``(i + 0.5, j + 0.5)``. One primary ray per pixel (per sub-pixel
when super-sampling) through that centre; Blinn–Phong shading (ambient + diffuse +
specular) with one directional light and a shadow ray per lit hit. The texture and the normal
(the SDF gradient of the hit part, so curved parts look smooth despite the tessellation) are
evaluated at hit points only.

Anti-aliasing: ``supersample=s`` renders ``s·W × s·H`` with K scaled by ``s`` about the
corner origin (exactly the same camera), then averages ``s × s`` blocks; alpha is then the
fractional coverage and the colour is the coverage-weighted mean (straight, not
premultiplied alpha, like the R2N2 PNGs). :func:`area_resample` does the same for any size
ratio (a source pixel weighted by its overlap with the output pixel), which is how
:func:`render_with_copy` derives a 137² view from a 512² render of the same camera.

Cost: primary rays are cast only inside the object's projected bounding box, and there only
in the 8 × 8 tiles that the projected box of some part meets (conservative, so the image is
the one casting every pixel would give); the per-hit work (normals, solid texture, shading)
runs on ``(3, N)`` float32 rows with plain numpy element-wise operations (no BLAS, so no
threads competing with other worker processes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from p2v.synth.profiling import phase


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


_GRID_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}


def _pixel_grid(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Camera-axis directions through the pixel centres, in separable form (cached by K, size).

    Pixel ``(i, j)``'s centre ``(i + 0.5, j + 0.5)`` has the direction ``K⁻¹ [u, v, 1]`` =
    ``(x_i − s·y_j, y_j, 1)`` with ``x_i = (i + 0.5 − cx)/fx``, ``y_j = (j + 0.5 − cy)/fy``
    and ``s = skew/fx``. Returns ``(x (W,), y (H,), 1/|direction| (H, W) float32, s)``.
    """
    key = (tuple(np.round(np.asarray(K, dtype=np.float64).ravel(), 9)), int(width), int(height))
    g = _GRID_CACHE.get(key)
    if g is None:
        K = np.asarray(K, dtype=np.float64)
        fx, sk, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
        y = (np.arange(height) + 0.5 - cy) / fy
        x = (np.arange(width) + 0.5 - cx) / fx
        s = sk / fx
        xs = x[None, :] - s * y[:, None]
        inv = (1.0 / np.sqrt(xs * xs + (y * y)[:, None] + 1.0)).astype(np.float32)
        if len(_GRID_CACHE) > 8:
            _GRID_CACHE.clear()
        g = _GRID_CACHE[key] = (x, y, inv, float(s))
    return g


def _ray_terms(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, window: tuple[int, int, int, int]):
    """Per-column ``(3, w)`` and per-row ``(3, h)`` terms of the window's world ray directions,
    ``1/|d|`` ``(h, w)`` and the camera centre (see :func:`camera_rays`)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    x0, y0, x1, y1 = window
    x, y, inv, s = _pixel_grid(K, width, height)
    col = (R[0][:, None] * x[None, x0:x1]).astype(np.float32)
    row = ((R[1] - s * R[0])[:, None] * y[None, y0:y1] + R[2][:, None]).astype(np.float32)
    return col, row, inv[y0:y1, x0:x1], -R.T @ t


def camera_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Primary rays ``(h, w, 6)`` float32 ``[origin, unit direction]`` through pixel centres.

    ``window = (x0, y0, x1, y1)`` restricts them to columns ``x0..x1-1`` and rows ``y0..y1-1``.
    The world direction ``Rᵀ d_cam = x·R₀ + y·(R₁ − s·R₀) + R₂`` (rows ``R_k`` of R) is a sum
    of a per-column and a per-row term, so building the rays costs two passes.
    """
    x0, y0, x1, y1 = window or (0, 0, width, height)
    col, row, inv, origin = _ray_terms(K, R, t, width, height, (x0, y0, x1, y1))
    rays = np.empty((y1 - y0, x1 - x0, 6), dtype=np.float32)
    for k in range(3):  # one long-strided pass per component (an inner axis of 3 is slow)
        rays[..., k] = origin[k]
        d = rays[..., 3 + k]
        np.add(col[k][None, :], row[k][:, None], out=d)
        d *= inv
    return rays


def camera_rays_at(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, window: tuple[int, int, int, int], pixels: np.ndarray) -> np.ndarray:
    """``camera_rays(...).reshape(-1, 6)[pixels]`` for flat (row-major) window ``pixels``, built directly."""
    col, row, inv, origin = _ray_terms(K, R, t, width, height, window)
    w = window[2] - window[0]
    r, c = np.divmod(pixels, w)
    scale = inv.reshape(-1)[pixels]
    rays = np.empty((len(pixels), 6), dtype=np.float32)
    for k in range(3):
        rays[:, k] = origin[k]
        d = rays[:, 3 + k]
        np.add(col[k][c], row[k][r], out=d)
        d *= scale
    return rays


def _tensor(a: np.ndarray):
    import open3d as o3d

    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def cast(scene, rays: np.ndarray) -> dict[str, np.ndarray]:
    """First hits of ``rays (…, 6)``: ``t_hit`` (``inf`` on a miss), ``geometry_ids``, ``primitive_ids``, ``primitive_uvs``."""
    ans = scene.cast_rays(_tensor(rays), nthreads=1)
    return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs")}


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of ``(3, N)`` arrays (or one of them a ``(3,)`` vector) → ``(N,)``."""
    if a.ndim == 1:
        a, b = b, a
    if b.ndim == 1:
        out = a[0] * np.float32(b[0])
        out += a[1] * np.float32(b[1])
        out += a[2] * np.float32(b[2])
        return out
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def shade_t(obj, points: np.ndarray, view_dirs: np.ndarray, normals: np.ndarray, part_ids: np.ndarray, light: Light, scene) -> np.ndarray:
    """Shaded colour ``(N, 3)`` float32 in [0, 1] of hit ``points`` seen along unit ``view_dirs``.

    ``points``, ``view_dirs`` and unit ``normals`` are rows ``(3, N)`` float32; ``normals``
    is modified (faced toward the viewer). Blinn–Phong: ambient + diffuse + specular, the
    latter two only where the shadow ray toward the light escapes.
    """
    n = normals
    # Face the normal toward the viewer (hits on inner faces of overlapping parts).
    n *= np.where(_dot3(n, view_dirs) > 0, np.float32(-1.0), np.float32(1.0))
    with phase("texture"):
        albedo = obj.color_t(points, part_ids)
    l = np.asarray(light.direction, dtype=np.float32)
    ndl = _dot3(n, l)
    lit = np.flatnonzero(ndl > 0)
    with phase("shadow rays"):
        if len(lit):
            srays = np.empty((len(lit), 6), dtype=np.float32)
            for k in range(3):
                o = srays[:, k]
                np.multiply(n[k, lit], np.float32(2e-4), out=o)
                o += points[k, lit]
                o += np.float32(l[k] * 1e-4)
            srays[:, 3:] = l
            occluded = scene.test_occlusions(_tensor(srays), tnear=0.0, tfar=100.0, nthreads=1).numpy()
            vis = lit[~occluded]
        else:
            vis = lit
    with phase("shading"):
        # rgb = albedo · (ambient + I·diffuse) + I·ks·specular, the last two on visible hits only.
        gain = np.full(points.shape[1], np.float32(light.ambient), dtype=np.float32)
        gain[vis] += np.float32(light.intensity) * ndl[vis]
        spec = np.zeros(points.shape[1], dtype=np.float32)
        if len(vis):
            h = l[:, None] - view_dirs[:, vis]  # half vector (unnormalised)
            hn = _dot3(n[:, vis], h)
            hn *= np.float32(1.0) / np.maximum(np.sqrt(_dot3(h, h)), np.float32(1e-12))
            np.maximum(hn, np.float32(0.0), out=hn)
            hn **= np.float32(light.shininess)
            hn *= np.float32(light.intensity * light.specular)
            spec[vis] = hn
        rgb = np.empty((points.shape[1], 3), dtype=np.float32)
        for c in range(3):
            col = albedo[c]
            col *= gain
            col += spec
            rgb[:, c] = col
        return np.clip(rgb, 0.0, 1.0, out=rgb)


def shade(obj, points: np.ndarray, view_dirs: np.ndarray, normals: np.ndarray, part_ids: np.ndarray, light: Light, scene) -> np.ndarray:
    """:func:`shade_t` for ``(N, 3)`` arrays."""
    rows = [np.ascontiguousarray(np.asarray(a, dtype=np.float32).T) for a in (points, view_dirs, normals)]
    return shade_t(obj, rows[0], rows[1], rows[2], part_ids, light, scene)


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


CULL_TILE = 8  # pixels per side of the tiles that primary-ray culling keeps or skips


def covered_tiles(boxes: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, window: tuple[int, int, int, int], tile: int = CULL_TILE) -> np.ndarray | None:
    """Tiles of ``window`` whose pixel-centre rays could hit one of the boxes ``(P, 8, 3)``.

    ``(ceil(h / tile), ceil(w / tile))`` bool: a tile is kept when it meets the bounding
    rectangle (grown by a pixel) of some box's projected corners. Conservative: a box is
    convex, so its image lies inside that rectangle. ``None`` when a corner is not in front
    of the camera (no culling).
    """
    x0, y0, x1, y1 = window
    K = np.asarray(K, dtype=np.float64)
    cam = boxes @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3)
    if (cam[..., 2] <= 1e-6).any():
        return None
    x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
    # Pixel index i has its centre at i + 0.5: shift so that floor() gives the index.
    u = K[0, 0] * x + K[0, 1] * y + (K[0, 2] - 0.5 - x0)
    v = K[1, 1] * y + (K[1, 2] - 0.5 - y0)
    ntx, nty = -(-(x1 - x0) // tile), -(-(y1 - y0) // tile)
    a0 = np.clip(np.floor((u.min(axis=1) - 1.0) / tile), 0, ntx).astype(np.int64)
    a1 = np.clip(np.floor((u.max(axis=1) + 1.0) / tile) + 1, 0, ntx).astype(np.int64)
    b0 = np.clip(np.floor((v.min(axis=1) - 1.0) / tile), 0, nty).astype(np.int64)
    b1 = np.clip(np.floor((v.max(axis=1) + 1.0) / tile) + 1, 0, nty).astype(np.int64)
    keep = np.zeros((nty, ntx), dtype=bool)
    for i in range(len(boxes)):
        keep[b0[i] : b1[i], a0[i] : a1[i]] = True
    return keep


@dataclass
class Traced:
    """One sample per pixel centre of a window ``(x0, y0, x1, y1)`` of a ``width × height`` image.

    Attributes:
        window: the pixel window that was cast.
        rgba: ``(h, w, 4)`` premultiplied float32 RGBA of the window (alpha 0 or 1).
        hits: flat indices (row-major in the window) of the pixels whose ray hit.
        rgb: ``(N, 3)`` float32 shaded colour of those pixels, in [0, 1].
        depth: ``(h, w)`` depth along the optical axis (``inf`` on a miss), with ``buffers``.
        ids: ``(h, w) int32`` hit part (``-1`` on a miss), with ``buffers``.
    """

    window: tuple[int, int, int, int]
    rgba: np.ndarray
    hits: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray | None = None
    ids: np.ndarray | None = None


def trace(obj, K, R, t, width: int, height: int, light: Light, scene=None, window=None, buffers: bool = False) -> Traced:
    """Cast and shade one sample per pixel centre inside ``window`` (default: the projected
    bounding box of ``obj``); returns the window's pixels only (:class:`Traced`)."""
    R = np.asarray(R, dtype=np.float64)
    scene = obj.raycasting_scene() if scene is None else scene
    if window is None:
        window = projected_window(obj.bounds, K, R, t, width, height)
    x0, y0, x1, y1 = window
    hw = (max(y1 - y0, 0), max(x1 - x0, 0))
    sub = np.zeros((hw[0] * hw[1], 4), dtype=np.float32)
    depth = np.full(hw[0] * hw[1], np.inf, dtype=np.float32) if buffers else None
    ids = np.full(hw[0] * hw[1], -1, dtype=np.int32) if buffers else None
    idx = np.zeros(0, dtype=np.int64)
    rgb = np.zeros((0, 3), dtype=np.float32)
    if hw[0] and hw[1]:
        with phase("primary rays"):
            tiles = covered_tiles(obj.part_boxes, K, R, t, window) if hasattr(obj, "part_boxes") else None
            if tiles is not None:  # cast only the tiles that can see a part (same result, fewer misses)
                pix = np.flatnonzero(tiles.repeat(CULL_TILE, 0).repeat(CULL_TILE, 1)[: hw[0], : hw[1]])
                rays = camera_rays_at(K, R, t, width, height, window, pix)
            else:
                rays = camera_rays(K, R, t, width, height, window).reshape(-1, 6)
            ans = cast(scene, rays)
            t_hit = ans["t_hit"]
            sel = np.flatnonzero(np.isfinite(t_hit))
            idx = pix[sel] if tiles is not None else sel  # hit pixels, flat in the window
        if len(idx):
            with phase("hit points"):
                hit = rays[sel]  # (N, 6)
                th = t_hit[sel]
                d = np.ascontiguousarray(hit[:, 3:].T)  # (3, N)
                p = np.ascontiguousarray(hit[:, :3].T)
                p += d * th
                gid = ans["geometry_ids"][sel].astype(np.int64)
            with phase("normals"):
                nrm = obj.interpolated_normals_t(gid, ans["primitive_ids"][sel].astype(np.int64), ans["primitive_uvs"][sel])
            rgb = shade_t(obj, p, d, nrm, gid, light, scene)
            with phase("compositing"):
                rgba = np.ones((len(idx), 4), dtype=np.float32)
                rgba[:, :3] = rgb
                sub[idx] = rgba
                if buffers:
                    depth[idx] = th * _dot3(d, R[2].astype(np.float32))
                    ids[idx] = gid
    return Traced(
        window,
        sub.reshape(hw + (4,)),
        idx,
        rgb,
        depth.reshape(hw) if buffers else None,
        ids.reshape(hw) if buffers else None,
    )


def render_linear(obj, K, R, t, width: int, height: int, light: Light, scene=None, window=None, buffers: bool = False):
    """One sample per pixel through each pixel centre: premultiplied ``rgba float32 (H, W, 4)``.

    Only rays inside ``window = (x0, y0, x1, y1)`` (default: the projected bounding box of
    ``obj``) are cast; everything else is transparent. With ``buffers=True`` also returns the
    depth along the optical axis ``(H, W)`` (``inf`` on a miss) and the hit part (geometry id)
    ``(H, W) int32`` (``-1`` on a miss): ``(rgba, depth, ids)``.
    """
    tr = trace(obj, K, R, t, width, height, light, scene, window, buffers)
    x0, y0, x1, y1 = tr.window
    img = np.zeros((height, width, 4), dtype=np.float32)
    img[y0:y1, x0:x1] = tr.rgba
    if not buffers:
        return img
    depth = np.full((height, width), np.inf, dtype=np.float32)
    ids = np.full((height, width), -1, dtype=np.int32)
    depth[y0:y1, x0:x1] = tr.depth
    ids[y0:y1, x0:x1] = tr.ids
    return img, depth, ids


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


def area_resample(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-resample a premultiplied ``(H, W, C)`` float image to ``(height, width, C)``.

    Output pixel ``(i, j)`` is the mean of the source over its footprint
    ``[i·W/width, (i+1)·W/width) × [j·H/height, (j+1)·H/height)`` (source pixels weighted by
    their overlap), which is the same image under the corner-origin pixel convention: a camera
    K for the source becomes ``diag(width/W, height/H, 1) · K``.
    """
    import cv2

    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def _area_taps(lo: int, hi: int, src: int, dst: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Area-filter taps along one axis for source pixels ``lo..hi-1`` (all others zero).

    Output pixel ``i`` covers ``[i·r, (i+1)·r)`` source units, ``r = src / dst``; returns the
    output range ``(o0, o1)`` that meets ``[lo, hi)``, and for each of those pixels the first
    tap's source index ``(n,)`` and the tap weights ``(n, taps)`` (overlap / r; taps past the
    window get weight 0).
    """
    r = src / dst
    o0 = int(math.floor(lo / r))
    o1 = min(dst, int(math.ceil(hi / r)))
    i = np.arange(o0, o1, dtype=np.float64)
    a, b = i * r, (i + 1) * r
    first = np.floor(a).astype(np.int64)
    taps = int(math.ceil(r)) + 1
    k = first[:, None] + np.arange(taps)[None, :]
    w = np.clip(np.minimum(k + 1, b[:, None]) - np.maximum(k, a[:, None]), 0.0, None) / r
    w[(k < lo) | (k >= hi)] = 0.0
    return o0, o1, first, w.astype(np.float32)


def area_resample_window(sub: np.ndarray, window: tuple[int, int, int, int], src: tuple[int, int], dst: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """:func:`area_resample` of an image that is zero outside ``window``, given only the window.

    ``sub (h, w, C)`` holds the pixels of ``window = (x0, y0, x1, y1)`` of a ``src = (W, H)``
    image; returns the output pixels ``(h', w', C)`` that the window touches and their window
    in the ``dst = (width, height)`` image (separable: rows, then columns; equal to OpenCV's
    ``INTER_AREA`` on the whole image).
    """
    x0, y0, x1, y1 = window
    ox0, ox1, fx, wx = _area_taps(x0, x1, src[0], dst[0])
    oy0, oy1, fy, wy = _area_taps(y0, y1, src[1], dst[1])
    extra = (1,) * (sub.ndim - 2)
    rows = None
    for j in range(wy.shape[1]):  # whole source rows: contiguous gathers
        k = np.clip(fy + j - y0, 0, sub.shape[0] - 1)
        term = sub[k] * wy[:, j].reshape((-1, 1) + extra)
        rows = term if rows is None else rows.__iadd__(term)
    out = None
    for j in range(wx.shape[1]):
        k = np.clip(fx + j - x0, 0, sub.shape[1] - 1)
        term = rows[:, k] * wx[:, j].reshape((1, -1) + extra)
        out = term if out is None else out.__iadd__(term)
    return out, (ox0, oy0, ox1, oy1)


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


def to_rgba8(premultiplied: np.ndarray, order: str = "rgba") -> np.ndarray:
    """Premultiplied float RGBA ``(H, W, 4)`` → straight-alpha ``uint8`` RGBA (or BGRA, ``order="bgra"``)."""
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
    # Un-premultiply: 1/a is 1 where coverage is full; background, and coverage that rounds
    # to alpha 0 (slivers of an area filter), stays 0.
    inv = np.float32(255.0) / np.maximum(ac, np.float32(1.0 / 512.0))
    inv[ac < np.float32(0.5 / 255.0)] = 0.0
    rgb = src[..., 2::-1] if order == "bgra" else src[..., :3]
    np.multiply(rgb, inv[..., None], out=tmp[..., :3])
    tmp[..., 3] = ac * np.float32(255.0)
    tmp += np.float32(0.5)
    np.clip(tmp, 0.0, 255.0, out=tmp)
    out[y0:y1, x0:x1] = tmp.astype(np.uint8)
    return out


def _align(window: tuple[int, int, int, int], factor: int) -> tuple[int, int, int, int]:
    """Grow a pixel window outward to multiples of ``factor``."""
    x0, y0, x1, y1 = window
    return (x0 // factor * factor, y0 // factor * factor, -(-x1 // factor) * factor, -(-y1 // factor) * factor)


def _supersampled(obj, K, R, t, width: int, height: int, light: Light, s: int, scene, full: bool):
    """Render at ``s×`` and box-filter down: ``(premultiplied (H, W, 4) float32, s× image or None)``.

    Only the object's projected bounding box (aligned to whole output pixels) is cast and
    filtered; with ``full=True`` the super-sampled image is also returned in full.
    """
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[:2] *= s
    W, H = width * s, height * s
    window = _align(projected_window(obj.bounds, Ks, R, t, W, H), s)
    tr = trace(obj, Ks, R, t, W, H, light, scene, window)
    sub, (x0, y0, x1, y1) = tr.rgba, tr.window
    with phase("downsampling"):
        lo = np.zeros((height, width, 4), dtype=np.float32)
        if sub.size:
            lo[y0 // s : y1 // s, x0 // s : x1 // s] = box_downsample(sub, s) if s > 1 else sub
        hi = None
        if full:
            hi = np.zeros((H, W, 4), dtype=np.float32)
            hi[y0:y1, x0:x1] = sub
    return lo, hi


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
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be ≥ 1, got {supersample}")
    for size in extra_sizes:
        if size > width * s or size > height * s:
            raise ValueError(f"extra size {size} exceeds the super-sampled render {width * s}×{height * s}")
    light = resolve_light(light, R)
    lo, hi = _supersampled(obj, K, R, t, width, height, light, s, scene, full=bool(extra_sizes))
    with phase("to uint8"):
        out = to_rgba8(lo)
    if not extra_sizes:
        return out
    copies = []
    for size in extra_sizes:
        with phase("downsampling"):
            c = resample_square(hi, size)
        with phase("to uint8"):
            copies.append(to_rgba8(c))
    return out, copies


def hr_render_size(size: int, hr_size: int, supersample: int) -> int:
    """Resolution :func:`render_with_copy` casts at: ``hr_size`` when that super-samples
    ``size`` at least ``supersample − ½`` times per axis, else ``supersample · size``."""
    return hr_size if hr_size and hr_size >= (supersample - 0.5) * size else supersample * size


def render_with_copy(
    obj,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size: int,
    light: Light,
    supersample: int,
    hr_size: int = 0,
    K_hr: np.ndarray | None = None,
    scene=None,
    order: str = "rgba",
) -> tuple[np.ndarray, np.ndarray | None]:
    """A ``size²`` view and its ``hr_size²`` copy (same camera) from one render, ``uint8`` RGBA/BGRA.

    When the copy is large enough (:func:`hr_render_size`) the scene is cast once at
    ``hr_size`` with ``K_hr``, which is the copy, and the ``size²`` image is its area
    resampling (``hr_size / size`` samples per output pixel and axis); otherwise it is cast at
    ``supersample × size``, box-filtered to ``size`` and area-resampled to ``hr_size``. Both
    are the same camera under the corner-origin convention: ``K_hr = (hr_size / size) · K``
    in its first two rows (checked).
    """
    s = int(supersample)
    base = hr_render_size(size, hr_size, s)
    if hr_size:
        K_hr = np.asarray(K_hr if K_hr is not None else np.diag([hr_size / size, hr_size / size, 1.0]) @ K, dtype=np.float64)
        scaled = np.asarray(K, dtype=np.float64).copy()
        scaled[:2] *= hr_size / size
        if not np.allclose(K_hr, scaled, rtol=1e-9, atol=1e-9):
            raise ValueError("K_hr must be K scaled by hr_size / size (the same camera)")
    if hr_size and base == hr_size:
        tr = trace(obj, K_hr, R, t, hr_size, hr_size, light, scene)
        x0, y0, x1, y1 = tr.window
        with phase("downsampling"):
            lo = np.zeros((size, size, 4), dtype=np.float32)
            small, (a0, b0, a1, b1) = area_resample_window(tr.rgba, tr.window, (hr_size, hr_size), (size, size))
            lo[b0:b1, a0:a1] = small
        with phase("to uint8"):
            img = to_rgba8(lo, order)
            # One sample per pixel: alpha is 0 or 1, so the copy is the hits' colours rounded
            # (what to_rgba8 gives, without scanning the whole image).
            hi = np.zeros((hr_size * hr_size, 4), dtype=np.uint8)
            w = x1 - x0
            flat = (tr.hits // w + y0) * hr_size + tr.hits % w + x0
            c = tr.rgb * np.float32(255.0)
            c += np.float32(0.5)
            hi[flat, :3] = (c[:, ::-1] if order == "bgra" else c).astype(np.uint8)
            hi[flat, 3] = 255
            return img, hi.reshape(hr_size, hr_size, 4)
    lo, hi = _supersampled(obj, K, R, t, size, size, light, s, scene, full=bool(hr_size))
    with phase("to uint8"):
        img = to_rgba8(lo, order)
    if not hr_size:
        return img, None
    with phase("downsampling"):
        c = resample_square(hi, hr_size)
    with phase("to uint8"):
        return img, to_rgba8(c, order)
