"""Silhouette carving: the visual hull of a set of calibrated silhouettes on a voxel grid.

The visual hull (Laurentini 1994) is the largest shape whose projections stay inside every
silhouette: a voxel belongs to it when its centre projects inside the silhouette of every
view. It is the classical anchor of calibrated reconstruction (no learning, the same masks
and cameras as the learned route) and an upper bound of the true shape wherever the masks
are right: concavities that no silhouette reveals stay filled.

Every function here is pure geometry on tensors (no networks): masks are sampled bilinearly
at the projections of the voxel centres (:func:`silhouette_samples`, the same sampling as
LSM's unprojection), and the per-view samples are combined into

* ``fraction``: the mean over views of the sampled silhouette value (1 inside every
  silhouette, ``k/V`` inside ``k`` of them): a soft hull, what a network can start from;
* ``hull``: the product over views (1 only where every view sees object), thresholded at
  ``threshold`` for the carved occupancy.

A voxel that projects outside an image, or lies behind its camera, counts as outside that
silhouette: the views are assumed to show the whole object (object-centred captures).

:func:`silhouette_fill` is the other half of the hull's condition, for a reconstruction: every
silhouette pixel's ray must pass through an occupied voxel; where one does not, the voxel on it
the reconstruction finds likeliest is raised.

Shapes follow the calibrated route: views folded into the batch, ``(B·V, …)``, view-major
inside a sample (index ``b * V + v``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from calib.cameras import Cameras, project_points

_OUTSIDE = 3.0  # grid_sample coordinate of voxels behind the camera: every tap in the zero padding


def silhouette_samples(masks: Tensor, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, points: Tensor) -> Tensor:
    """The silhouette value at the projection of each point, per view.

    Args:
        masks: ``(N, 1, h, w)`` silhouettes in [0, 1] covering the whole image that ``K``
            refers to (any ``h, w``: a half-resolution mask is sampled at the same place).
        K, R: ``(N, 3, 3)``; t: ``(N, 3)``: world→camera, corner-origin pixels.
        image_size: ``(N, 2)`` ``(W, H)`` of the image ``K`` refers to.
        points: ``(N, P, 3)`` world points (or ``(B, P, 3)`` shared by the ``N / B`` views of
            each sample).

    Returns:
        ``(N, P)`` values in [0, 1]; 0 behind the camera and outside the image.
    """
    if masks.ndim != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must be (N, 1, h, w), got {tuple(masks.shape)}")
    return _sample(masks, _mask_coords(masks.shape[0], K, R, t, image_size, points))[:, 0]


def _mask_coords(n: int, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, points: Tensor) -> Tensor:
    """``grid_sample`` coordinates ``(N, P, 2)`` of the points' projections; points behind the camera sent outside."""
    if points.ndim != 3 or points.shape[-1] != 3 or n % points.shape[0]:
        raise ValueError(f"points must be (N or B, P, 3) with B dividing N = {n}, got {tuple(points.shape)}")
    if points.shape[0] != n:
        points = points.repeat_interleave(n // points.shape[0], dim=0)
    dtype = torch.promote_types(torch.promote_types(K.dtype, points.dtype), torch.float32)
    K, R, t, image_size, points = (x.to(dtype) for x in (K, R, t, image_size, points))
    uv, z = project_points(points, K, R, t)
    coords = 2.0 * uv / image_size[:, None, :] - 1.0
    return torch.where((z > 0).unsqueeze(-1), coords, torch.full_like(coords, _OUTSIDE))


def _sample(masks: Tensor, coords: Tensor) -> Tensor:
    """``(N, C, h, w)`` masks sampled bilinearly at ``coords`` ``(N, P, 2)`` → ``(N, C, P)``."""
    return F.grid_sample(masks.to(coords.dtype), coords.unsqueeze(1), mode="bilinear", padding_mode="zeros", align_corners=False)[:, :, 0]


def footprint_samples(
    masks: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    image_size: Tensor,
    points: Tensor,
    center: Tensor,
    voxel_size: Tensor,
    fractions: tuple[float, ...] | list[float],
) -> Tensor:
    """:func:`silhouette_samples` of the silhouettes grown by each of ``fractions`` of a voxel's
    footprint (:func:`dilate_to_footprint`; 0: as they are), with one projection of the points
    and one sampling for all: ``(N, len(fractions), P)``.

    The same values as sampling each grown silhouette on its own: growing by a larger
    fraction starts from the silhouette grown by the next smaller one (square max filters
    compose), so each further level costs only the difference of the radii.
    """
    if masks.ndim != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must be (N, 1, h, w), got {tuple(masks.shape)}")
    if not fractions or min(fractions) < 0:
        raise ValueError(f"fractions must be one or more values >= 0, got {tuple(fractions)}")
    coords = _mask_coords(masks.shape[0], K, R, t, image_size, points)
    pixels = _footprint_pixels(masks, K, R, t, image_size, center, voxel_size)
    grown, current, radius = {}, masks, torch.zeros(masks.shape[0], dtype=torch.long, device=masks.device)
    for f in sorted(set(float(f) for f in fractions)):
        r = _radius(pixels, f)
        current = _grow(current, r - radius)
        grown[f], radius = current, r
    return _sample(torch.cat([grown[float(f)] for f in fractions], dim=1), coords)


def _footprint_pixels(masks: Tensor, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, center: Tensor, voxel_size: Tensor) -> Tensor:
    """Per view ``(N,)``: a voxel's image footprint at the grid centre's depth, in mask pixels."""
    z = (R.float() @ center.float().unsqueeze(-1)).squeeze(-1)[:, 2] + t.float()[:, 2]
    return voxel_size.float() * K.float()[:, 0, 0].abs() / z.clamp_min(1e-6) * (masks.shape[-1] / image_size.float()[:, 0])


def _radius(pixels: Tensor, fraction: float) -> Tensor:
    """The max filter's radius ``(N,)`` for ``fraction`` of the footprint ``pixels`` (at most 32)."""
    return torch.round(pixels * fraction).clamp(0, 32).long()


def _footprint_radius(masks: Tensor, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, center: Tensor, voxel_size: Tensor, fraction: float) -> Tensor:
    """Per-view radius ``(N,)`` in mask pixels of ``fraction`` of a voxel's footprint at the grid centre's depth (at most 32)."""
    return _radius(_footprint_pixels(masks, K, R, t, image_size, center, voxel_size), fraction)


def _max_filter_1d(x: Tensor, r: int, dim: int) -> Tensor:
    """The maximum over the window ``[i − r, i + r]`` along ``dim`` (outside: 0, as for masks ≥ 0).

    A sparse table: maxima over windows of 1, 2, 4, … samples by doubling, and the window of
    ``2r + 1`` as the maximum of two overlapping ones of the largest power of two in it. ⌈log₂⌉
    elementwise maxima instead of ``max_pool2d``, whose CPU kernel takes 0.5 ms for one 224²
    mask (with indices); the same values.
    """
    w = 2 * r + 1
    n = x.shape[dim]
    pad = [0, 0] * (x.dim() - 1 - dim % x.dim()) + [r, r]
    m = F.pad(x, pad)  # (…, n + 2r, …) along dim
    span = 1
    while 2 * span <= w:
        m = torch.maximum(m.narrow(dim, 0, m.shape[dim] - span), m.narrow(dim, span, m.shape[dim] - span))
        span *= 2
    # m[i] = max over padded [i, i + span); the window of w at i (padded) = m[i] ∨ m[i + w − span]
    return torch.maximum(m.narrow(dim, 0, n), m.narrow(dim, w - span, n))


def _grow(masks: Tensor, radius: Tensor) -> Tensor:
    """Each view's ``(1, h, w)`` mask under a ``(2r + 1)²`` max filter, ``r = radius[view]``: as two 1-D
    max filters (a square's maximum is the maximum over rows of the maxima over columns)."""
    out = masks
    for r in radius.unique().tolist():
        if r > 0:
            if out is masks:
                out = masks.clone()
            pick = (radius == r).nonzero()[:, 0]
            out[pick] = _max_filter_1d(_max_filter_1d(masks[pick], r, -2), r, -1)
    return out


def dilate_to_footprint(
    masks: Tensor, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, center: Tensor, voxel_size: Tensor, fraction: float = 0.5
) -> Tensor:
    """Silhouettes grown by half a voxel's image footprint, so that sampling them at voxel centres
    tests whether the voxel's projection *touches* the silhouette.

    Carving by centres alone removes every voxel whose centre falls outside a silhouette,
    including voxels the object occupies in part (thin parts, the rim of every shape): on
    the project's renders that leaves out about a quarter of the true voxels at 8 views. A
    voxel of side ``s`` at depth ``z`` covers about ``s·|fx|/z`` pixels; growing the
    silhouette by half of that (a max pool, per view) keeps every voxel the object touches,
    which is the visual hull of the voxelised object (it contains the object's voxels).

    Args:
        masks: ``(N, 1, h, w)`` silhouettes of images of size ``image_size`` ``(N, 2)``.
        K, R: ``(N, 3, 3)``; t: ``(N, 3)``.
        center: ``(N, 3)`` the grid's centre in world coordinates (its depth sets the footprint).
        voxel_size: ``(N,)`` the side of one voxel in world units.
        fraction: grow by this fraction of the footprint (0.5: touching; 0.25: a voxel counts
            when its projection reaches halfway to its centre, sub-voxel evidence for thin parts).

    Returns:
        ``(N, 1, h, w)`` grown silhouettes.
    """
    if fraction < 0:
        raise ValueError(f"fraction must be >= 0, got {fraction}")
    out = _grow(masks, _footprint_radius(masks, K, R, t, image_size, center, voxel_size, fraction))
    return out.clone() if out is masks else out


@dataclass
class HullGrids:
    """What :func:`carve` returns, per sample: ``fraction`` and ``hull`` ``(B, R, R, R)`` in [0, 1] (module docstring)."""

    fraction: Tensor
    hull: Tensor

    def occupancy(self, threshold: float = 0.5) -> Tensor:
        """The carved occupancy: ``hull >= threshold`` as a bool grid."""
        return self.hull >= threshold


def carve(
    masks: Tensor, K: Tensor, R: Tensor, t: Tensor, image_size: Tensor, centers: Tensor, footprint: bool = False, fraction: float = 0.5
) -> HullGrids:
    """Carve the grids of ``B`` samples from their ``V`` silhouettes each.

    ``footprint``: keep voxels whose projection touches every silhouette (the masks grown by
    :func:`dilate_to_footprint`), not only those whose centre projects inside: the hull then
    contains the voxelised object. Default: centres only. ``fraction``: with ``footprint``, the
    fraction of the footprint the silhouettes are grown by (0.5: touching; 0.25: the hull the
    calibrated model's ``hull_blend`` averages in).

    Args:
        masks: ``(B, V, 1, h, w)`` silhouettes in [0, 1].
        K, R: ``(B, V, 3, 3)``; t: ``(B, V, 3)``; image_size: ``(B, V, 2)``.
        centers: ``(B, R, R, R, 3)`` world voxel centres (``lsm_fusion.unproject.grid_centers``,
            ``GridPlacement.centers``), indexed ``[x, y, z]``.

    Returns:
        :class:`HullGrids` of ``(B, R, R, R)`` tensors.
    """
    if masks.ndim != 5:
        raise ValueError(f"masks must be (B, V, 1, h, w), got {tuple(masks.shape)}")
    b, v = masks.shape[:2]
    if centers.ndim != 5 or centers.shape[0] != b or centers.shape[-1] != 3:
        raise ValueError(f"centers must be ({b}, R, R, R, 3), got {tuple(centers.shape)}")
    res = centers.shape[1]
    flat = masks.flatten(0, 1)
    if footprint:
        flat = dilate_to_footprint(
            flat, K.flatten(0, 1), R.flatten(0, 1), t.flatten(0, 1), image_size.flatten(0, 1), *grid_center_and_voxel(centers, v), fraction=fraction
        )
    s = silhouette_samples(
        flat, K.flatten(0, 1), R.flatten(0, 1), t.flatten(0, 1), image_size.flatten(0, 1), centers.reshape(b, -1, 3)
    ).reshape(b, v, res, res, res)
    return HullGrids(fraction=s.mean(dim=1), hull=s.prod(dim=1))


def grid_center_and_voxel(centers: Tensor, views: int = 1) -> tuple[Tensor, Tensor]:
    """Centre ``(B·views, 3)`` and voxel side ``(B·views,)`` of cube grids given by their voxel centres ``(B, R, R, R, 3)``."""
    res = centers.shape[1]
    center = centers.reshape(centers.shape[0], -1, 3).mean(dim=1)
    side = (centers[:, -1, 0, 0, 0] - centers[:, 0, 0, 0, 0]) / max(res - 1, 1)
    return center.repeat_interleave(views, dim=0), side.repeat_interleave(views, dim=0)


def visual_hull(masks: Tensor, cameras: Cameras, centers: Tensor, threshold: float = 0.5, footprint: bool = False) -> Tensor:
    """The visual hull of one object: bool ``(R, R, R)`` voxels inside every silhouette.

    Args:
        masks: ``(V, H, W)`` silhouettes (bool or [0, 1]) of the images the cameras refer to.
        cameras: ``V`` cameras (:class:`calib.Cameras`, batch shape ``(V,)``).
        centers: ``(R, R, R, 3)`` world voxel centres (``GridPlacement.centers()``).
        threshold: a voxel is kept where the product of its sampled silhouette values is at
            least this (0.5: inside every silhouette, to the pixel).
        footprint: keep a voxel where its projection touches every silhouette (the hull
            then contains the voxelised object: what the accuracy tables compare with), not
            only where its centre projects inside (the default; :func:`carve`).
    """
    masks = torch.as_tensor(masks)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (V, H, W), got {tuple(masks.shape)}")
    if tuple(cameras.batch_shape) != (masks.shape[0],):
        raise ValueError(f"{masks.shape[0]} masks need {masks.shape[0]} cameras, got batch {tuple(cameras.batch_shape)}")
    grids = carve(
        masks.to(torch.float32)[None, :, None],
        cameras.K[None],
        cameras.R[None],
        cameras.t[None],
        cameras.size[None],
        torch.as_tensor(centers)[None],
        footprint=footprint,
    )
    return grids.occupancy(threshold)[0]


def silhouette_fill(
    volume: Tensor,
    hull: Tensor,
    masks: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    image_size: Tensor,
    centers: Tensor,
    threshold: float = 0.3,
    value: float = 0.5,
    step: float = 0.5,
) -> tuple[Tensor, Tensor]:
    """Make a reconstruction explain every silhouette: the other half of the hull's condition.

    Carving (and ``hull_clip``) takes out what no silhouette allows; this puts in what every
    silhouette demands. The ray of a silhouette pixel (mask ≥ 0.5; one ray per mask pixel,
    through its centre) is *explained* when it passes through an occupied voxel
    (``volume >= threshold``). On each ray left unexplained, the voxel inside the hull
    (``hull >= 0.5``) the reconstruction finds likeliest is raised to ``value``. The views are
    taken in order, each seeing what the ones before it raised. Thin parts a network misses
    but the silhouettes show (tubes, rims, legs) come back where it had any belief in them.

    Rays are marched through the grid in steps of ``step`` voxels, a sample belonging to the
    voxel it falls in. Only the rays of pixels that no occupied voxel's inscribed footprint
    covers are marched (the square of 0.3 of a voxel's image size about its projected centre
    lies inside the projection of the voxel: such a pixel's ray surely passes through it).

    Args:
        volume, hull: ``(B, R, R, R)`` occupancy probabilities and the visual hull (the product
            over views of the sampled silhouettes, :func:`carve`), indexed ``[x, y, z]``.
        masks: ``(B, V, 1, h, w)`` silhouettes in [0, 1].
        K, R: ``(B, V, 3, 3)``; t: ``(B, V, 3)``; image_size: ``(B, V, 2)`` ``(W, H)`` of the
            image ``K`` refers to.
        centers: ``(B, R, R, R, 3)`` world voxel centres of axis-aligned cube grids
            (:func:`lsm_fusion.unproject.grid_centers`).
        threshold: the occupancy threshold the reconstruction is read at.
        value: what a raised voxel's probability is raised to (at least; ``> threshold``).

    Returns:
        ``(volume, filled)``: the new ``(B, R, R, R)`` volume and ``(B,)`` the number of voxels
        raised.
    """
    if masks.ndim != 5 or masks.shape[2] != 1:
        raise ValueError(f"masks must be (B, V, 1, h, w), got {tuple(masks.shape)}")
    if not value > threshold:
        raise ValueError(f"value must be above threshold ({threshold}), got {value}")
    b, v, _, h, w = masks.shape
    res = volume.shape[-1]
    n = res**3
    dev = volume.device
    flat_masks = masks.flatten(0, 1).float()
    Kf, Rf, tf, sizef = (x.flatten(0, 1).float() for x in (K, R, t, image_size))
    c = centers.float()
    center, side = grid_center_and_voxel(c, v)
    radius = _footprint_radius(flat_masks, Kf, Rf, tf, sizef, center, side, fraction=0.3)
    scale = torch.tensor([w, h], dtype=torch.float32, device=dev) / sizef  # image -> mask pixels, (B·V, 2)
    inside = (flat_masks[:, 0] >= 0.5).flatten(1)  # (B·V, h·w)
    p0 = volume.reshape(b, n).float()
    in_hull = hull.reshape(b, n) >= 0.5
    view_sample = torch.arange(b * v, device=dev) // v
    # The rays worth marching: silhouette pixels no occupied voxel's inscribed footprint covers.
    # Found once against the volume as it comes: what earlier views raise only adds cover, and
    # the march below sees it. Only the occupied voxels are projected.
    occ_sample, occ_voxel = (p0 >= threshold).nonzero(as_tuple=True)
    P = (Kf @ torch.cat([Rf, tf.unsqueeze(-1)], dim=-1)).view(b, v * 3, 4)
    counts = torch.bincount(occ_sample, minlength=b).tolist()
    cam = torch.cat([
        torch.addmm(P[s, :, 3], c[s].reshape(n, 3)[vox], P[s, :, :3].T)  # (O_s, 3V): every view of the sample at once
        for s, vox in enumerate(occ_voxel.split(counts))
    ]).view(-1, v, 3).permute(1, 2, 0)  # (V, 3, O)
    z = cam[:, 2]
    z_safe = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    views = occ_sample[None, :] * v + torch.arange(v, device=dev)[:, None]  # (V, O): the flat view of each
    u = torch.floor(cam[:, 0] / z_safe * scale[views, 0]).long()
    row = torch.floor(cam[:, 1] / z_safe * scale[views, 1]).long()
    seen = (z > 0) & (u >= 0) & (u < w) & (row >= 0) & (row < h)
    covered = torch.zeros(b * v, h * w, dtype=torch.uint8, device=dev)
    covered.view(-1)[(views * (h * w) + row * w + u)[seen]] = 1
    covered = _grow(covered.view(b * v, 1, h, w), radius).view(b * v, h * w)
    ray_view, ray_pixel = (inside & (covered == 0)).nonzero(as_tuple=True)
    out = p0.clone()
    filled = torch.zeros(b, dtype=torch.long, device=dev)
    if not len(ray_view):
        return out.view_as(volume).to(volume.dtype), filled
    # Each sample's box of the voxels that matter (occupied or in the hull): nothing outside it
    # changes a ray's verdict or its pick.
    box = ((p0 >= threshold) | in_hull).view(b, res, res, res).float()
    axes = [box.sum(dim=(2, 3)) > 0, box.sum(dim=(1, 3)) > 0, box.sum(dim=(1, 2)) > 0]  # (B, R) each
    box_lo = torch.stack([_first(a) for a in axes], dim=-1).float()
    box_hi = res - torch.stack([_first(a.flip(-1)) for a in axes], dim=-1).float()
    ray_sample = view_sample[ray_view]
    # The open pixels' rays in voxel units from the grid's corner, coordinates as rows.
    to_world = (Rf.transpose(1, 2) @ torch.linalg.inv(Kf)).reshape(b * v, 9).T[:, ray_view]  # (9, rays): pixel -> world direction
    pu = ((ray_pixel % w).float() + 0.5) / scale[ray_view, 0]
    pv = ((ray_pixel // w).float() + 0.5) / scale[ray_view, 1]
    d = torch.stack([to_world[3 * k] * pu + to_world[3 * k + 1] * pv + to_world[3 * k + 2] for k in range(3)])  # (3, rays)
    d = d / d.norm(dim=0, keepdim=True)
    lo = c[:, 0, 0, 0] - side[::v, None] / 2  # (B, 3) the grid's corner
    eye = ((-Rf.transpose(1, 2) @ tf.unsqueeze(-1))[..., 0] - lo[view_sample]) / side[:, None]  # (B·V, 3) in voxels
    o = eye.T[:, ray_view]  # (3, rays)
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (box_lo.T[:, ray_sample] - o) * inv, (box_hi.T[:, ray_sample] - o) * inv
    near = torch.minimum(t0, t1).amax(dim=0).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(dim=0)
    count = max(int(((far - near).clamp_min(0).amax() / step).ceil()) + 1, 1)
    depth = near[:, None] + torch.arange(count, device=dev, dtype=torch.float32)[None, :] * step  # (rays, S)
    ok = depth <= far[:, None]
    # The voxel index of every sample, in float (exact below 2^24) and clamped into the grid
    # (samples lie inside the box but for rounding at its far side).
    flat = (ray_sample * n).float()[:, None].expand(-1, count).clone()
    for axis, mult in enumerate((res * res, res, 1)):
        g = torch.addcmul(o[axis, :, None], d[axis, :, None], depth).floor_().clamp_(0, res - 1)
        flat.add_(g, alpha=mult)
    flat = flat.long()
    ok_cand = ok & in_hull.flatten().index_select(0, flat.flatten()).view_as(flat)
    bounds = torch.searchsorted(ray_view, torch.arange(b * v + 1, device=dev)).tolist()
    out = out.flatten()
    for i in range(b * v):
        lo_i, hi_i = bounds[i], bounds[i + 1]
        if lo_i == hi_i:
            continue
        f = flat[lo_i:hi_i]
        prob = torch.where(ok[lo_i:hi_i], out.index_select(0, f.flatten()).view_as(f), -1.0)
        rows = (prob.amax(dim=-1) < threshold).nonzero()[:, 0]  # the rays still unexplained
        if not len(rows):
            continue
        cand = torch.where(ok_cand[lo_i:hi_i].index_select(0, rows), prob.index_select(0, rows), -1.0)
        best, j = cand.max(dim=-1)
        pick = torch.unique(f.index_select(0, rows).gather(1, j[:, None])[:, 0][best >= 0])
        if len(pick):
            out[pick] = torch.clamp(out[pick], min=value)
            filled[i // v] += len(pick)
    return out.view_as(volume).to(volume.dtype), filled


def _first(x: Tensor) -> Tensor:
    """Index of the first ``True`` along the last dimension of a bool tensor (its length where there is none)."""
    i = x.to(torch.uint8).argmax(dim=-1)
    return torch.where(x.gather(-1, i.unsqueeze(-1))[..., 0], i, torch.full_like(i, x.shape[-1]))
