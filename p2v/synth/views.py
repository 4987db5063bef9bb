"""R2N2's view distribution and a one-call renderer of an object's views."""

from __future__ import annotations

import numpy as np

from calib.cameras import Cameras, r2n2_cameras
from p2v.synth.categories import make_object
from p2v.synth.raycast import random_light, render_view
from p2v.synth.shapes import ProceduralObject

R2N2_FOV_COLUMN = 25  # written, never used by the renderer (FACTS §1)


def sample_r2n2_metadata(rng: np.random.Generator, n_views: int = 24) -> np.ndarray:
    """``(V, 5)`` rows ``az el inplane ratio fov`` drawn like R2N2's renderer (FACTS §1):
    az ~ U[0, 360), el ~ U[25, 30), in-plane 0, distance ratio ~ U[0.65, 0.95), fov 25."""
    az = rng.uniform(0.0, 360.0, n_views)
    el = rng.uniform(25.0, 30.0, n_views)
    ratio = rng.uniform(0.65, 0.95, n_views)
    return np.stack([az, el, np.zeros(n_views), ratio, np.full(n_views, float(R2N2_FOV_COLUMN))], axis=1)


def format_metadata_line(row: np.ndarray) -> str:
    """One line of ``rendering_metadata.txt`` formatted like the real files (12 significant digits)."""
    az, el, ip, ratio, fov = (float(v) for v in row)

    def num(x: float) -> str:
        return str(int(x)) if x == int(x) else f"{x:.12g}"

    return f"{num(az)} {num(el)} {num(ip)} {num(ratio)} {num(fov)}"


def parse_metadata_line(line: str) -> np.ndarray:
    return np.array([float(v) for v in line.split()[:5]])


def render_object_views(
    category: str,
    seed: int,
    n_views: int = 24,
    size: int = 137,
    rng: np.random.Generator | None = None,
    supersample: int = 4,
) -> tuple[list[np.ndarray], Cameras, ProceduralObject]:
    """Render ``n_views`` R2N2-distributed views of ``make_object(category, seed)``.

    Returns ``(images, cameras, obj)``: ``images`` a list of ``(size, size, 4) uint8`` RGBA,
    ``cameras`` a batched :class:`calib.Cameras` (``V``) built from the metadata with
    :func:`calib.cameras.r2n2_cameras` after rounding it like the written file.
    """
    rng = np.random.default_rng(seed) if rng is None else rng
    obj = make_object(category, seed)
    meta = np.stack([parse_metadata_line(format_metadata_line(r)) for r in sample_r2n2_metadata(rng, n_views)])
    cams = r2n2_cameras(meta, size)
    images = []
    for v in range(n_views):
        K, R, t = (cams.K[v].double().numpy(), cams.R[v].double().numpy(), cams.t[v].double().numpy())
        images.append(render_view(obj, K, R, t, size, size, random_light(rng, R), supersample=supersample))
    return images, cams, obj
