"""Photo-consistency of a camera set: do the views agree on the colour of the surface they share?

Silhouettes cannot tell apart camera sets that carve the same hull: a half turn of a box, the
turn of a bottle (:mod:`calib.coherence_poses`). The colours can, where the object has texture.
Under the right cameras a surface point seen by several views has one colour in all of them;
under wrong ones the views look at different parts of the object through the same point. This
is the colour test of space carving (Kutulakos and Seitz, IJCV 2000), used here to score whole
camera sets rather than to carve voxels:

1. the visual hull of the silhouettes under the cameras (a voxel is kept where its centre
   projects inside every silhouette, as :func:`calib.hull.visual_hull`) on a cube grid;
2. its surface voxels (occupied, with an empty 6-neighbour) and, per view, whether each is
   visible: within ``visibility_voxels`` of the nearest surface voxel in its cell of a
   z-buffer whose cells are a voxel's footprint;
3. the colour each view sees there where it is visible and not near the view's outline (the
   silhouette eroded by the blur's reach: nearer, a view sees the surface at a grazing angle
   or beside it): the image box-blurred inside the silhouette over about a voxel's footprint,
   sampled bilinearly, as *chromaticity* ``(r, g, b) / (r + g + b)``, which a change of light
   intensity between views (a light that moves with the camera, shading) leaves alone;
4. the score: over surface voxels seen by at least two views, the mean spread of their
   colours (root mean square distance from their mean), divided by the spread of every
   sample around the object's overall mean colour. 0: the views agree everywhere; about 1:
   no better than colours drawn at random from the object. An object of about one colour has
   no spread to divide by and scores ``nan``: the test does not apply.

:class:`PhotoScorer` prepares the images once and scores a batch of camera sets in one go
(what a pose search needs); :func:`photo_consistency` scores one. Pure geometry on tensors: no
networks, no category prior.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from calib.cameras import Cameras, pixel_to_grid_sample_coords, project_points
from p2v.grid import GridPlacement


@dataclass
class PhotoConsistencyOptions:
    """What :class:`PhotoScorer` measures on.

    Attributes:
        resolution: voxels per side of the cube grid.
        extent: side of the cube, centred at ``center`` (1.1: the unit-diagonal hull of
            :mod:`calib.coherence_poses`' normalised frame, with a margin).
        center: the cube's centre.
        blur_voxels: the images are box-blurred over this many voxel footprints before
            sampling: the hull's surface is not the object's, a colour taken over a
            neighbourhood forgives that.
        visibility_voxels: depth tolerance of the z-buffer test, in voxels.
        min_chroma_spread: below this overall spread of chromaticity the object counts as
            one colour (``nan``).
    """

    resolution: int = 32
    extent: float = 1.1
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    blur_voxels: float = 1.0
    visibility_voxels: float = 2.0
    min_chroma_spread: float = 0.02


def _box_blur(images: Tensor, radius: int) -> Tensor:
    """``(V, C, H, W)`` box-blurred over ``2·radius + 1`` pixels, edges replicated (OpenCV's box filter)."""
    if radius <= 0:
        return images
    import cv2

    k = 2 * radius + 1
    x = images.permute(0, 2, 3, 1).contiguous().numpy()
    out = [cv2.blur(im, (k, k), borderType=cv2.BORDER_REPLICATE).reshape(im.shape) for im in x]  # (H, W, C) also for one channel
    return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).contiguous()


class PhotoScorer:
    """Photo-consistency of camera sets for fixed images and silhouettes.

    Args:
        images: ``(V, H, W, 3)`` colours (uint8, or floats in [0, 1]).
        masks: ``(V, H, W)`` silhouettes of the same images.
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics of their pixels.
        footprint_px: a voxel's footprint in pixels (the blur and the z-buffer's cells); default:
            taken from the first camera set scored (its distance to the cube's centre).
        options: :class:`PhotoConsistencyOptions`.
    """

    def __init__(self, images: Tensor, masks: Tensor, K: Tensor, footprint_px: float | None = None, options: PhotoConsistencyOptions | None = None):
        self.options = options or PhotoConsistencyOptions()
        images = torch.as_tensor(images)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be (V, H, W, 3), got {tuple(images.shape)}")
        masks = torch.as_tensor(masks)
        if tuple(masks.shape) != tuple(images.shape[:3]):
            raise ValueError(f"masks {tuple(masks.shape)} must match the images {tuple(images.shape[:3])}")
        v, self.h, self.w = images.shape[:3]
        img = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        self.rgb = img.permute(0, 3, 1, 2).contiguous()  # (V, 3, H, W)
        self.masks = (masks.float() / 255.0 if masks.dtype == torch.uint8 else masks.float())[:, None]  # (V, 1, H, W)
        K = torch.as_tensor(K, dtype=torch.float32)
        self.K = K.expand(v, 3, 3) if K.ndim == 2 else K
        o = self.options
        r = o.resolution
        self.step = o.extent / r
        corner = tuple(c - o.extent / 2 for c in o.center)
        self.points = GridPlacement(r, corner, o.extent).centers().reshape(-1, 3)  # (N, 3) voxel centres, [x, y, z] order
        self.footprint: Tensor | None = None
        self.chroma: Tensor | None = None
        if footprint_px is not None:
            self._prepare(torch.full((v,), float(footprint_px)))

    def _prepare(self, footprint: Tensor) -> None:
        import cv2

        self.footprint = footprint.clamp_min(1.0)
        radius = round(float(self.options.blur_voxels * self.footprint.mean()) / 2)
        # the colours blurred inside the silhouette only (a normalised box filter: the background
        # does not bleed in), and the silhouette eroded by the blur's reach plus a pixel: nearer
        # the outline a view sees the surface at a grazing angle, or beside it
        m = (self.masks >= 0.5).float()
        num, den = _box_blur(self.rgb * m, radius), _box_blur(m, radius)
        rgb = num / den.clamp_min(1e-3)
        self.chroma = rgb / rgb.sum(1, keepdim=True).clamp_min(1e-3)
        k = 2 * (radius + 1) + 1
        inner = [cv2.erode(x[0].numpy(), np.ones((k, k), np.uint8)) for x in m]
        self.inner = torch.from_numpy(np.stack(inner))[:, None]  # (V, 1, H, W)

    def score(self, R: Tensor, t: Tensor) -> Tensor:
        """``(B,)`` photo-consistency (lower is better, ``nan`` where it cannot tell) of ``B``
        camera sets ``R (B, V, 3, 3)``, ``t (B, V, 3)`` (world→camera, the images' pixels)."""
        o = self.options
        spread, shared, total = self.spreads(R, t)
        n_shared = shared.sum(1)
        out = (spread * shared).sum(1) / n_shared.clamp_min(1.0) / total.clamp_min(1e-9)
        return torch.where((n_shared > 0) & (total >= o.min_chroma_spread), out, torch.full_like(out, float("nan")))

    def spreads(self, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per voxel of each camera set: the spread of its colours ``(B, N)``, whether it is a surface
        voxel seen by two views or more ``(B, N)`` float, and the overall spread ``(B,)``."""
        o = self.options
        R, t = R.float(), t.float()
        b, v = R.shape[:2]
        if self.chroma is None:
            centers = -(R[0].transpose(-1, -2) @ t[0][..., None])[..., 0]
            dist = (centers - torch.tensor(o.center)).norm(dim=-1).clamp_min(1e-6)
            self._prepare(self.step * self.K[:, 0, 0] / dist)
        uv, z = project_points(self.points, self.K, R, t)  # (B, V, N, 2), (B, V, N): the points broadcast over sets and views
        in_image = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < self.w) & (uv[..., 1] >= 0) & (uv[..., 1] < self.h)
        coords = pixel_to_grid_sample_coords(uv, self.w, self.h).transpose(0, 1).reshape(v, 1, -1, 2)  # (V, 1, B·N, 2)
        inside = F.grid_sample(self.masks, coords, mode="bilinear", padding_mode="zeros", align_corners=False)  # (V, 1, 1, B·N)
        inside = inside.view(v, b, -1).transpose(0, 1) >= 0.5  # (B, V, N)
        occ = (inside & in_image).all(dim=1)  # (B, N)
        r = o.resolution
        grid = F.pad(occ.view(b, 1, r, r, r).float(), (1, 1, 1, 1, 1, 1))
        inner = torch.ones(b, r, r, r, dtype=torch.bool)
        for dim in (2, 3, 4):
            for shift in (-1, 1):
                inner &= torch.roll(grid, shift, dim)[:, 0, 1:-1, 1:-1, 1:-1] > 0.5
        surf = occ & ~inner.view(b, -1)  # (B, N)
        # from here on the surface voxels alone, M of them over the camera sets: (M, V) each
        bi, ni = surf.nonzero(as_tuple=True)
        m = len(bi)
        uv_s, z_s, in_s = uv[bi, :, ni], z[bi, :, ni], in_image[bi, :, ni]  # (M, V, 2), (M, V), (M, V)
        # z-buffer per (camera set, view), cells of a voxel's footprint
        cell = self.footprint.view(1, v)
        nx, ny = math.ceil(self.w / float(self.footprint.min())), math.ceil(self.h / float(self.footprint.min()))
        ix = (uv_s[..., 0] / cell).floor().long().clamp(0, nx - 1)
        iy = (uv_s[..., 1] / cell).floor().long().clamp(0, ny - 1)
        idx = ((bi[:, None] * v + torch.arange(v)[None]) * (nx * ny) + iy * nx + ix).view(-1)
        zs = torch.where(in_s, z_s, torch.full_like(z_s, float("inf"))).view(-1)
        zbuf = torch.full((b * v * nx * ny,), float("inf")).scatter_reduce(0, idx, zs, reduce="amin")
        seen = in_s & (zs <= zbuf[idx] + o.visibility_voxels * self.step).view(m, v)  # (M, V)
        coords_s = pixel_to_grid_sample_coords(uv_s, self.w, self.h).transpose(0, 1)[:, None]  # (V, 1, M, 2)
        seen &= F.grid_sample(self.inner, coords_s, mode="nearest", padding_mode="zeros", align_corners=False)[:, 0, 0].T >= 0.5  # not near the outline
        col = F.grid_sample(self.chroma, coords_s, mode="bilinear", padding_mode="border", align_corners=False)[:, :, 0].permute(2, 0, 1)  # (M, V, 3)
        w = seen.float()
        count = w.sum(1)  # (M,)
        shared_s = (count >= 2).float()
        wn = w * shared_s[:, None]
        safe = count.clamp_min(1.0)
        mean = (wn[..., None] * col).sum(1) / safe[:, None]  # (M, 3)
        spread_s = ((wn[..., None] * (col - mean[:, None]) ** 2).sum((1, 2)) / safe).sqrt()  # (M,)
        total_w = torch.zeros(b).index_add_(0, bi, wn.sum(1)).clamp_min(1.0)
        overall = torch.zeros(b, 3).index_add_(0, bi, (wn[..., None] * col).sum(1)) / total_w[:, None]  # (B, 3)
        total = (torch.zeros(b).index_add_(0, bi, (wn[..., None] * (col - overall[bi][:, None]) ** 2).sum((1, 2))) / total_w).sqrt()
        spread, shared = torch.zeros(b, surf.shape[1]), torch.zeros(b, surf.shape[1])
        spread[bi, ni], shared[bi, ni] = spread_s, shared_s
        return spread, shared, total


def photo_consistency(images: Tensor, masks: Tensor, cameras: Cameras, options: PhotoConsistencyOptions | None = None) -> float:
    """How much the views disagree on the colours of the surface they share under ``cameras``
    (``(V,)``, in the frame of ``options``' cube): 0 not at all, about 1 as colours drawn at
    random from the object, ``nan`` where it cannot tell (one colour, no surface seen twice).
    Lower is better. ``images (V, H, W, 3)``, ``masks (V, H, W)``: as :class:`PhotoScorer`."""
    cams = cameras.to(torch.float32)
    scorer = PhotoScorer(images, masks, cams.K, options=options)
    return float(scorer.score(cams.R[None], cams.t[None])[0])
