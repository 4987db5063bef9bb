"""Differentiable unprojection of 2D feature maps into a voxel grid (LSM, Kar et al. 2017).

Every voxel centre is projected into every view with the view's ``K, R, t``
(docs/conventions.md, "Cameras"), and the view's feature map is sampled bilinearly there.
Two geometric channels may follow the sampled features:

* **depth**: the voxel's camera depth ``z``, relative to the depth of the grid's centre and
  in units of the grid's side, ``(z - z_centre) / side``. LSM appends the raw depth; making
  it relative keeps the channel in about ``[-0.9, 0.9]`` for any camera distance or scene
  scale (COLMAP poses have an arbitrary scale), while keeping what the 3D network needs:
  the order of the voxels along each viewing ray.
* **validity**: 1 where the voxel lies in front of the camera (``z > 0``) and projects inside
  the image, else 0; the sampled features are zeroed where it is 0 (also when the channel
  itself is not appended). LSM instead clips the
  coordinates to the image border, which smears the border pixels along the rays of every
  voxel outside the view. With the mask, "not seen by this view" is explicit.

All functions are pure and batched; views are folded into the batch dimension (``B·V``,
view-major inside each sample: index ``b * V + v``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from calib.cameras import project_points


_OUTSIDE = 3.0  # grid_sample coordinate of invalid voxels: 1.5 map widths beyond the border, every tap in the zero padding


def grid_centers(translate: Tensor, scale: Tensor, resolution: int) -> Tensor:
    """Voxel centres of one grid per sample, as ``p2v.grid.GridPlacement.centers``.

    Voxel ``(i, j, k)`` of sample ``b`` sits at ``translate[b] + ((i, j, k) + 0.5) * scale[b] / R``.

    Args:
        translate: ``(B, 3)`` the grids' minimum corners (binvox ``translate``).
        scale: ``(B,)`` the grids' side lengths (binvox ``scale``).
        resolution: ``R``, voxels per side.

    Returns:
        ``(B, R, R, R, 3)`` world points, indexed ``[b, x, y, z]``.
    """
    if translate.ndim != 2 or translate.shape[-1] != 3:
        raise ValueError(f"translate must be (B, 3), got {tuple(translate.shape)}")
    if scale.shape != translate.shape[:1]:
        raise ValueError(f"scale must be (B,) with B = {translate.shape[0]}, got {tuple(scale.shape)}")
    if resolution < 1:
        raise ValueError(f"resolution must be positive, got {resolution}")
    unit = (torch.arange(resolution, dtype=translate.dtype, device=translate.device) + 0.5) / resolution
    gx, gy, gz = torch.meshgrid(unit, unit, unit, indexing="ij")
    cube = torch.stack([gx, gy, gz], dim=-1)  # (R, R, R, 3) in [0, 1]
    return translate[:, None, None, None, :] + scale[:, None, None, None, None] * cube


def pixels_to_grid_sample(uv: Tensor, image_size: Tensor) -> Tensor:
    """Corner-origin pixels ``(N, P, 2)`` → ``grid_sample`` coordinates (``align_corners=False``).

    ``x = 2u/W - 1``, ``y = 2v/H - 1``, with ``image_size (N, 2)`` = ``(W, H)`` of the image
    that ``K`` refers to. A feature map of any size covering that image (e.g. half
    resolution) is then sampled at the same place.
    """
    return 2.0 * uv / image_size[:, None, :] - 1.0


def unproject_features(
    features: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    image_size: Tensor,
    grid_centers: Tensor,
    *,
    depth_channel: bool = True,
    validity_channel: bool = True,
) -> Tensor:
    """Sample each view's feature map at the projections of the voxel centres.

    Args:
        features: ``(B·V, C, h, w)`` per-view feature maps covering the whole image (any
            ``h, w``; LSM's are half the image size).
        K, R: ``(B·V, 3, 3)`` intrinsics (pixels of the original image) and world→camera
            rotation; t: ``(B·V, 3)``.
        image_size: ``(B·V, 2)`` ``(W, H)`` in pixels of the image that ``K`` refers to.
        grid_centers: ``(B·V, R, R, R, 3)`` or ``(B, R, R, R, 3)`` world points (one grid per
            sample, shared by its ``V`` views), indexed ``[x, y, z]``.
        depth_channel: append the relative camera depth (module docstring).
        validity_channel: append the in-front-and-inside-the-image mask. The features are
            zeroed where the mask is 0 in either case.

    Returns:
        ``(B·V, C + depth_channel + validity_channel, R, R, R)``, channels in the order
        features, depth, validity; volume axes ``[x, y, z]``.
    """
    if features.ndim != 4:
        raise ValueError(f"features must be (B·V, C, h, w), got {tuple(features.shape)}")
    n = features.shape[0]
    if K.shape != (n, 3, 3) or R.shape != (n, 3, 3) or t.shape != (n, 3) or image_size.shape != (n, 2):
        raise ValueError(
            f"K, R must be ({n}, 3, 3), t ({n}, 3), image_size ({n}, 2); got "
            f"{tuple(K.shape)}, {tuple(R.shape)}, {tuple(t.shape)}, {tuple(image_size.shape)}"
        )
    if grid_centers.ndim != 5 or grid_centers.shape[-1] != 3 or len(set(grid_centers.shape[1:4])) != 1:
        raise ValueError(f"grid_centers must be (B or B·V, R, R, R, 3), got {tuple(grid_centers.shape)}")
    if n % grid_centers.shape[0] != 0:
        raise ValueError(f"{n} feature maps cannot be split into {grid_centers.shape[0]} samples")
    res = grid_centers.shape[1]
    views = n // grid_centers.shape[0]
    out_dtype = features.dtype
    # Geometry in at least float32: under bf16 autocast the features are bf16, and bf16
    # projections would be off by whole pixels.
    dtype = torch.promote_types(torch.promote_types(K.dtype, grid_centers.dtype), torch.float32)
    K, R, t, image_size, grid_centers = (x.to(dtype) for x in (K, R, t, image_size, grid_centers))
    features = features.to(dtype)
    if views > 1:
        # One grid per sample, shared by its views (views are the inner index of B·V).
        grid_centers = grid_centers.repeat_interleave(views, dim=0)

    points = grid_centers.reshape(n, res**3, 3)
    uv, z = project_points(points, K, R, t)  # (n, P, 2), (n, P)
    coords = pixels_to_grid_sample(uv, image_size)
    inside = (z > 0) & (coords.abs() <= 1.0).all(dim=-1)  # (n, P)
    # Features are zeroed outside the view whether or not the mask is appended: bilinear
    # zero padding alone would still let voxels behind the camera (meaningless, possibly huge
    # projections) or just beyond the border sample the image. Sending every invalid voxel
    # far outside the map (all four bilinear taps in the zero padding) zeroes exactly those
    # features, without a product over all channels and its backward.
    coords = torch.where(inside.unsqueeze(-1), coords, torch.full_like(coords, _OUTSIDE))
    sampled = F.grid_sample(features, coords.unsqueeze(1), mode="bilinear", padding_mode="zeros", align_corners=False)
    # (n, C, 1, P) -> [x, y, z], in the features' dtype (bf16 under autocast) before the concatenation
    channels = [sampled.reshape(n, features.shape[1], res, res, res).to(out_dtype)]
    valid = inside.to(out_dtype).reshape(n, 1, res, res, res)
    if depth_channel:
        # Depth relative to the grid centre's depth, in units of the grid side.
        center = grid_centers.reshape(n, res**3, 3).mean(dim=1, keepdim=True)  # (n, 1, 3)
        _, z_center = project_points(center, K, R, t)  # (n, 1)
        side = _grid_side(grid_centers)  # (n,)
        depth = (z - z_center) / side[:, None]
        channels.append(depth.reshape(n, 1, res, res, res).to(out_dtype))
    if validity_channel:
        channels.append(valid)
    return torch.cat(channels, dim=1)


def _grid_side(grid_centers: Tensor) -> Tensor:
    """Side length ``(N,)`` of axis-aligned cube grids ``(N, R, R, R, 3)`` from their centres."""
    res = grid_centers.shape[1]
    if res == 1:
        return torch.ones(grid_centers.shape[0], dtype=grid_centers.dtype, device=grid_centers.device)
    span = grid_centers[:, -1, 0, 0, 0] - grid_centers[:, 0, 0, 0, 0]  # (R - 1) voxel sizes
    return span * res / (res - 1)
