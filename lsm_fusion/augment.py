"""Random-yaw augmentation for the calibrated route.

A calibrated network sees the object only through the cameras, so rotating the whole scene
(object and cameras together) leaves every image unchanged but changes the world frame in
which the voxels must be predicted. Rotating each training scene by a random yaw about the
up axis keeps the network from learning the canonical orientation of each category (which
the uncalibrated Pix2Vox++ must rely on) and makes it use the geometry instead.

Derivation. Rotate the world about the grid's centre ``c`` by ``Y`` (a rotation by ``θ``
about +Y, right-handed): ``X' = Y (X - c) + c``. A camera sees the same image when
``R' X' + t' = R X + t`` for every ``X``. With ``X = Yᵀ (X' - c) + c`` this gives

    R' = R Yᵀ,        t' = t + R (I - Yᵀ) c,

(so the camera centre moves like the points, ``C' = Y (C - c) + c``); K is unchanged. The
occupancy moves with the object: ``occ'(X') = occ(Yᵀ (X' - c) + c)``. The grid's placement
(``translate``, ``scale``) stays the same: it is rotated in place about its centre.

Two modes for the voxels:

* ``quarter_turns=True`` (default): ``θ`` ∈ {0°, 90°, 180°, 270°}. A quarter turn about the
  grid's centre maps the voxel centres onto voxel centres, so the rotated grid is an exact
  permutation of the original.
* ``quarter_turns=False``: ``θ`` uniform in [0°, 360°); the occupancy is resampled
  trilinearly at the back-rotated voxel centres and thresholded at 0.5 (approximate: thin
  parts may gain or lose a voxel, and whatever rotates out of the cube is cut off — nothing
  does for ShapeNet-scaled objects, whose horizontal extent fits the cube's inscribed
  cylinder).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor


class YawAugmented(NamedTuple):
    """A batch after :func:`random_yaw` / :func:`apply_yaw` (unpacks as ``K, R, t, voxels``).

    Attributes:
        K: ``(B, V, 3, 3)``, unchanged. R: ``(B, V, 3, 3)``. t: ``(B, V, 3)``.
        voxels: ``(B, R, R, R)`` rotated occupancy, the input's dtype.

    The grid placement (``grid_translate``, ``grid_scale``) and the images are unchanged.
    """

    K: Tensor
    R: Tensor
    t: Tensor
    voxels: Tensor


def yaw_matrix(yaw: Tensor) -> Tensor:
    """Rotations about +Y, ``(B,) -> (B, 3, 3)``: ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    one, zero = torch.ones_like(yaw), torch.zeros_like(yaw)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c], dim=-1).reshape(*yaw.shape, 3, 3)


def rotate_cameras_yaw(R: Tensor, t: Tensor, yaw: Tensor, center: Tensor) -> tuple[Tensor, Tensor]:
    """World→camera ``(R, t)`` after rotating the world by ``yaw`` about ``center``.

    Args:
        R: ``(B, V, 3, 3)``; t: ``(B, V, 3)``; yaw: ``(B,)`` radians; center: ``(B, 3)``.

    Returns:
        ``(R Yᵀ, t + R (I - Yᵀ) c)`` with the shapes of ``R`` and ``t``.
    """
    Y = yaw_matrix(yaw.to(R.dtype))[:, None]  # (B, 1, 3, 3)
    c = center.to(R.dtype)[:, None, :, None]  # (B, 1, 3, 1)
    Yt = Y.transpose(-1, -2)
    R_new = R @ Yt
    t_new = t + (R @ (c - Yt @ c)).squeeze(-1)
    return R_new, t_new


def rotate_voxels_yaw(voxels: Tensor, yaw: Tensor, quarter_turns: bool) -> Tensor:
    """Rotate occupancy grids ``(B, R, R, R)`` ``[x, y, z]`` by ``yaw (B,)`` about their centres.

    ``quarter_turns=True`` requires multiples of 90° and permutes voxels exactly; otherwise
    trilinear resampling and a 0.5 threshold. Returns the input's dtype.
    """
    if voxels.ndim != 4 or len(set(voxels.shape[1:])) != 1:
        raise ValueError(f"voxels must be (B, R, R, R), got {tuple(voxels.shape)}")
    b, res = voxels.shape[0], voxels.shape[1]
    device = voxels.device
    # Doubled centred indices 2q = 2i - (R - 1): integers, symmetric about the grid centre.
    q2 = 2 * torch.arange(res, device=device) - (res - 1)
    qx, qy, qz = torch.meshgrid(q2, q2, q2, indexing="ij")
    if quarter_turns:
        turns = torch.round(yaw / (math.pi / 2)).long() % 4
        if not torch.allclose(turns.to(yaw.dtype) * (math.pi / 2), torch.remainder(yaw, 2 * math.pi), atol=1e-6):
            raise ValueError("quarter_turns=True needs yaw angles that are multiples of 90°")
        # Exact integer cos/sin of k·90°.
        c = torch.tensor([1, 0, -1, 0], device=device)[turns.to(device)].view(b, 1, 1, 1)
        s = torch.tensor([0, 1, 0, -1], device=device)[turns.to(device)].view(b, 1, 1, 1)
        # Source of each output voxel: Yᵀ q (Yᵀ = [[c, 0, -s], [0, 1, 0], [s, 0, c]]).
        sx = (c * qx - s * qz + res - 1) // 2
        sz = (s * qx + c * qz + res - 1) // 2
        sy = ((qy + res - 1) // 2).expand_as(sx)
        bi = torch.arange(b, device=device).view(b, 1, 1, 1).expand_as(sx)
        return voxels[bi, sx, sy, sz]
    cos = torch.cos(yaw.float()).to(device).view(b, 1, 1, 1)
    sin = torch.sin(yaw.float()).to(device).view(b, 1, 1, 1)
    qx, qy, qz = (q.float() / res for q in (qx, qy, qz))  # = 2q / R: grid_sample's normalised coords
    src_x = cos * qx - sin * qz
    src_z = sin * qx + cos * qz
    src_y = qy.expand_as(src_x)
    # grid_sample's last axis is (W, H, D) = our (z, y, x).
    grid = torch.stack([src_z, src_y, src_x], dim=-1)
    occ = F.grid_sample(voxels.float()[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]
    return (occ >= 0.5).to(voxels.dtype)


def sample_yaw(batch: int, generator: torch.Generator | None = None, quarter_turns: bool = True) -> Tensor:
    """``(batch,)`` float64 angles in radians: k·90° (k uniform in 0..3) or uniform in [0, 2π)."""
    if quarter_turns:
        return torch.randint(0, 4, (batch,), generator=generator).double() * (math.pi / 2)
    return torch.rand((batch,), generator=generator, dtype=torch.float64) * (2 * math.pi)


def apply_yaw(
    K: Tensor,
    R: Tensor,
    t: Tensor,
    voxels: Tensor,
    grid_translate: Tensor,
    grid_scale: Tensor,
    yaw: Tensor,
    *,
    quarter_turns: bool = True,
) -> YawAugmented:
    """Rotate each scene by ``yaw (B,)`` (radians) about its grid's centre; see :func:`random_yaw`."""
    yaw = yaw.to(device=R.device)
    center = grid_translate.to(R.dtype) + 0.5 * grid_scale.to(R.dtype)[:, None]
    R_new, t_new = rotate_cameras_yaw(R, t, yaw.to(R.dtype), center)
    return YawAugmented(K=K, R=R_new, t=t_new, voxels=rotate_voxels_yaw(voxels, yaw, quarter_turns))


def random_yaw(
    K: Tensor,
    R: Tensor,
    t: Tensor,
    voxels: Tensor,
    grid_translate: Tensor,
    grid_scale: Tensor,
    generator: torch.Generator | None = None,
    *,
    quarter_turns: bool = True,
) -> YawAugmented:
    """Rotate each scene of a batch by its own random yaw about the grid's centre.

    Args:
        K, R: ``(B, V, 3, 3)``; t: ``(B, V, 3)`` the views' cameras.
        voxels: ``(B, R, R, R)`` ground-truth occupancy ``[x, y, z]`` (bool or float).
        grid_translate: ``(B, 3)``, grid_scale: ``(B,)`` the grids' placements.
        generator: a CPU ``torch.Generator`` for reproducible angles.
        quarter_turns: draw from {0°, 90°, 180°, 270°} (exact) rather than [0°, 360°)
            (resampled); see the module docstring.

    Returns:
        :class:`YawAugmented` ``(K, R, t, voxels)``; images and grid placement are unchanged.
    """
    yaw = sample_yaw(voxels.shape[0], generator, quarter_turns)
    return apply_yaw(K, R, t, voxels, grid_translate, grid_scale, yaw, quarter_turns=quarter_turns)
