"""The project's one camera type and the R2N2 camera (docs/conventions.md, "Cameras").

Convention (OpenCV / COLMAP):

* world → camera: ``x_cam = R @ X + t``; camera axes +X right, +Y down, +Z forward.
* pixels: ``u = fx * x/z + cx``, ``v = fy * y/z + cy`` in continuous pixel coordinates
  whose origin is the top-left *corner* of the image, so the centre of pixel ``(i, j)``
  (column i, row j) is ``(i + 0.5, j + 0.5)`` and the image centre is ``(W/2, H/2)``
  (COLMAP's convention). ``grid_sample(..., align_corners=False)`` uses the same one.
* K in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.

Everything is batched over leading dimensions: ``K (..., 3, 3)``, ``R (..., 3, 3)``,
``t (..., 3)``, ``size (..., 2)`` as ``(width, height)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# Blender's default camera: 35 mm lens on a 32 mm sensor (FACTS §1). R2N2's `fov` column
# (always 25) is not what the renderer used.
BLENDER_FOCAL_MM = 35.0
BLENDER_SENSOR_MM = 32.0
R2N2_DISTANCE_SCALE = 1.75


@dataclass
class Cameras:
    """A batch of pinhole cameras in the project's convention.

    Attributes:
        K: intrinsics in pixels, ``(..., 3, 3)``.
        R: world→camera rotation, ``(..., 3, 3)``.
        t: world→camera translation, ``(..., 3)``.
        size: image ``(width, height)`` in pixels, ``(..., 2)``.
    """

    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    size: torch.Tensor

    def __post_init__(self) -> None:
        self.K = torch.as_tensor(self.K)
        self.R = torch.as_tensor(self.R, dtype=self.K.dtype)
        self.t = torch.as_tensor(self.t, dtype=self.K.dtype)
        self.size = torch.as_tensor(self.size, dtype=self.K.dtype)
        batch = self.K.shape[:-2]
        if self.K.shape[-2:] != (3, 3) or self.R.shape != batch + (3, 3):
            raise ValueError(f"K and R must be (..., 3, 3) with the same batch, got {tuple(self.K.shape)}, {tuple(self.R.shape)}")
        if self.t.shape != batch + (3,) or self.size.shape != batch + (2,):
            raise ValueError(f"t must be (..., 3) and size (..., 2), got {tuple(self.t.shape)}, {tuple(self.size.shape)}")

    @property
    def batch_shape(self) -> torch.Size:
        return self.K.shape[:-2]

    def __len__(self) -> int:
        return self.K.shape[0]

    def __getitem__(self, idx) -> "Cameras":
        return Cameras(self.K[idx], self.R[idx], self.t[idx], self.size[idx])

    def to(self, *args, **kwargs) -> "Cameras":
        return Cameras(self.K.to(*args, **kwargs), self.R.to(*args, **kwargs), self.t.to(*args, **kwargs), self.size.to(*args, **kwargs))

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in the world frame, ``C = -Rᵀ t``, shape ``(..., 3)``."""
        return -(self.R.transpose(-1, -2) @ self.t.unsqueeze(-1)).squeeze(-1)

    def world_to_camera(self) -> torch.Tensor:
        """4×4 world→camera matrices, ``(..., 4, 4)``."""
        m = torch.zeros(self.batch_shape + (4, 4), dtype=self.K.dtype, device=self.K.device)
        m[..., :3, :3] = self.R
        m[..., :3, 3] = self.t
        m[..., 3, 3] = 1
        return m

    def projection(self) -> torch.Tensor:
        """3×4 projection matrices ``K [R | t]``, ``(..., 3, 4)``."""
        return self.K @ self.world_to_camera()[..., :3, :]

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points ``(..., N, 3)`` → pixels ``(..., N, 2)`` and depth ``(..., N)``."""
        return project_points(points, self.K, self.R, self.t)

    def resized(self, width: int, height: int) -> "Cameras":
        """Cameras for the same images resized to ``width × height`` (K scaled about the corner origin)."""
        sx = width / self.size[..., 0]
        sy = height / self.size[..., 1]
        K = self.K.clone()
        K[..., 0, :] = K[..., 0, :] * sx.unsqueeze(-1)
        K[..., 1, :] = K[..., 1, :] * sy.unsqueeze(-1)
        K[..., 2, :] = self.K[..., 2, :]
        size = torch.stack([torch.full_like(sx, width), torch.full_like(sy, height)], dim=-1)
        return Cameras(K, self.R, self.t, size)

    def cropped(self, left: float, top: float, width: float, height: float) -> "Cameras":
        """Cameras for the crop ``[left, left+width) × [top, top+height)`` of the images."""
        K = self.K.clone()
        K[..., 0, 2] = K[..., 0, 2] - left
        K[..., 1, 2] = K[..., 1, 2] - top
        size = torch.zeros_like(self.size)
        size[..., 0] = width
        size[..., 1] = height
        return Cameras(K, self.R, self.t, size)

    @staticmethod
    def stack(cams: list["Cameras"], dim: int = 0) -> "Cameras":
        return Cameras(
            torch.stack([c.K for c in cams], dim),
            torch.stack([c.R for c in cams], dim),
            torch.stack([c.t for c in cams], dim),
            torch.stack([c.size for c in cams], dim),
        )


def project_points(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into cameras.

    Args:
        points: ``(..., N, 3)`` world points.
        K, R: ``(..., 3, 3)``; t: ``(..., 3)``.

    Returns:
        ``(uv, depth)``: pixels ``(..., N, 2)`` (corner-origin convention) and camera-frame
        depth ``z`` ``(..., N)``. Points with ``z <= 0`` get non-finite-free but meaningless
        ``uv``; callers mask them with ``depth > 0``.

    Hand-written: ``kornia.geometry.camera.project_points`` drops K's skew and adds its eps to ``z``.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must be (..., N, 3), got {tuple(points.shape)}")
    cam = points @ R.transpose(-1, -2) + t.unsqueeze(-2)
    z = cam[..., 2]
    safe = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    xy = cam[..., :2] / safe.unsqueeze(-1)
    uv = xy @ K[..., :2, :2].transpose(-1, -2) + K[..., :2, 2].unsqueeze(-2)
    return uv, z


def look_at(center: np.ndarray, target: np.ndarray = (0.0, 0.0, 0.0), up: np.ndarray = (0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World→camera ``(R, t)`` of a camera at ``center`` looking at ``target`` with no roll.

    Rows of R are the camera's right (+X), down (+Y) and forward (+Z) axes in world
    coordinates.
    """
    center = np.asarray(center, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    n = np.linalg.norm(right)
    if n < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    right /= n
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ center


def r2n2_intrinsics(width: int, height: int | None = None) -> np.ndarray:
    """K of R2N2's renderer (Blender default camera) for a ``width × height`` image."""
    height = width if height is None else height
    f = BLENDER_FOCAL_MM / BLENDER_SENSOR_MM * width  # = 2.1875 * W/2
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def r2n2_camera_center(azimuth_deg: float, elevation_deg: float, distance_ratio: float) -> np.ndarray:
    """Camera centre in the ShapeNet object frame (+Y up), FACTS §1."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    d = distance_ratio * R2N2_DISTANCE_SCALE
    return d * np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])


def r2n2_camera(azimuth_deg: float, elevation_deg: float, in_plane_deg: float, distance_ratio: float, width: int, height: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K, R, t)`` for one line of ``rendering_metadata.txt`` and an image of the given size.

    The in-plane rotation (always 0 in R2N2) rolls the camera about its optical axis.
    """
    height = width if height is None else height
    R, t = look_at(r2n2_camera_center(azimuth_deg, elevation_deg, distance_ratio))
    if in_plane_deg:
        a = math.radians(in_plane_deg)
        roll = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        R, t = roll @ R, roll @ t
    return r2n2_intrinsics(width, height), R, t


def r2n2_cameras(metadata: np.ndarray, width: int, height: int | None = None) -> Cameras:
    """Cameras for rows of R2N2 metadata ``(V, 5)``: az, el, in-plane, distance ratio, fov."""
    height = width if height is None else height
    Ks, Rs, ts = zip(*(r2n2_camera(r[0], r[1], r[2], r[3], width, height) for r in np.asarray(metadata, dtype=np.float64)))
    v = len(Ks)
    return Cameras(
        torch.tensor(np.stack(Ks), dtype=torch.float32),
        torch.tensor(np.stack(Rs), dtype=torch.float32),
        torch.tensor(np.stack(ts), dtype=torch.float32),
        torch.tensor([[width, height]] * v, dtype=torch.float32),
    )


def unproject_pixels(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Lift pixels with camera-frame depth back to world points (the inverse of :func:`project_points`).

    Args:
        uv: ``(..., N, 2)`` pixel coordinates (corner origin, pixel centres at ``i + 0.5``).
        depth: ``(..., N)`` camera-frame depth ``z`` (not the distance along the ray).
        K, R: ``(..., 3, 3)``; t: ``(..., 3)`` (world→camera).

    Returns:
        ``(..., N, 3)`` world points ``X = Rᵀ (z · K⁻¹ [u, v, 1]ᵀ − t)``. Differentiable in
        every argument.

    Hand-written: ``kornia.geometry.camera.unproject_points`` (camera frame, tested equal
    without skew) drops K's skew.
    """
    if uv.shape[-1] != 2 or depth.shape != uv.shape[:-1]:
        raise ValueError(f"uv must be (..., N, 2) and depth (..., N), got {tuple(uv.shape)}, {tuple(depth.shape)}")
    fx, fy = K[..., 0, 0].unsqueeze(-1), K[..., 1, 1].unsqueeze(-1)
    s, cx, cy = K[..., 0, 1].unsqueeze(-1), K[..., 0, 2].unsqueeze(-1), K[..., 1, 2].unsqueeze(-1)
    # Invert the upper-triangular K in closed form (skew allowed) instead of a batched inverse.
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    cam = torch.stack([x * depth, y * depth, depth], dim=-1)
    return (cam - t.unsqueeze(-2)) @ R


def pixel_to_grid_sample_coords(uv: torch.Tensor, width: float | torch.Tensor, height: float | torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(..., 2)`` → normalised ``[-1, 1]`` coordinates for ``grid_sample(align_corners=False)``.

    ``x = 2u/W − 1``, ``y = 2v/H − 1``: the image's left edge (``u = 0``) maps to −1, its
    right edge (``u = W``) to +1, and the centre of pixel ``i`` (``u = i + 0.5``) to the texel
    that ``grid_sample(..., align_corners=False)`` reads for column ``i``.

    kornia's ``normalize_pixel_coordinates(p, H, W)`` (``x = 2p/(W−1) − 1``) instead puts
    pixel centres at integers and pairs with ``align_corners=True``; both sample the same
    value when ``p = u − 0.5``.

    ``width``/``height`` are numbers or tensors broadcastable to ``uv[..., 0]``.
    Hand-written because kornia has only the corner-aligned normalisation.
    """
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must be (..., 2), got {tuple(uv.shape)}")
    w = torch.as_tensor(width, dtype=uv.dtype, device=uv.device)
    h = torch.as_tensor(height, dtype=uv.dtype, device=uv.device)
    return torch.stack([2.0 * uv[..., 0] / w - 1.0, 2.0 * uv[..., 1] / h - 1.0], dim=-1)
