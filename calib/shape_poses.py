"""Camera poses from silhouettes and a shape in the object's canonical frame (no features, no training).

The uncalibrated route predicts an object's voxels in the canonical frame (docs/conventions.md:
+Y up, the object at the origin). Each view's camera in that frame is then the one whose
projection of the occupied voxels best matches the view's silhouette. This module knows
nothing of networks: it takes an occupancy grid with its placement and per-view masks.

1. **Coarse search** over R2N2-style cameras (:func:`r2n2_rotation`): azimuth every
   ``azimuth_step_deg``, a few elevations, looking at the origin with no roll; the distance of
   each candidate is solved from the size of the silhouette (weak perspective) instead of
   searched. Every candidate's silhouette is the projected boundary voxel centres splatted into a
   ``search_size²`` image and dilated by one pixel (about the voxel's own extent); the score is
   its IoU with the view's mask. Vectorised over candidates and views (one scatter, one pool).
2. **Refinement** of the best ``hypotheses`` local maxima per view: a full 6-DoF pose
   (azimuth, elevation, roll, distance and an image-plane offset) by Adam on a soft silhouette
   IoU. The soft silhouette is the bilinear splat of the projected points, blurred by a
   Gaussian (= Gaussian splats, at the cost of one scatter and one separable convolution).
3. **Ambiguity**: hypotheses that explain the view within ``ambiguity_eps`` IoU of the best one
   but lie ``ambiguity_min_deg`` or more away (a half turn for a table, any azimuth for a
   lamp) are reported, not hidden. Among them the one whose elevation is closest to the
   median elevation of the other views is kept (views of one object are taken from similar
   heights).

Conventions as :mod:`calib.cameras`: world→camera ``x = R X + t``, OpenCV axes, pixel
origin at the top-left corner.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
import torch.nn.functional as F

from calib.cameras import R2N2_DISTANCE_SCALE, Cameras, r2n2_intrinsics
from calib.optim import Adam
from p2v.errors import P2VError


class ShapePoseError(P2VError):
    """The shape prior could not pose the views (bad input, or no view matched the shape)."""


class Placement(Protocol):
    """What the estimator needs of a grid placement (``p2v.grid.GridPlacement`` has it)."""

    translate: tuple[float, float, float]
    scale: float


@dataclass
class ShapePoseOptions:
    """Settings of :func:`estimate_shape_poses`.

    Attributes:
        threshold: occupancy threshold of the grid.
        shrink, refine_shrink: voxels by which the boundary points are moved inwards for the hard
            score and for the soft silhouettes (:func:`boundary_points`); chosen so that on the
            procedural set's 32³ "touch" voxels the ground-truth camera distance scores best
            (without: +10 %).
        azimuth_step_deg: azimuth spacing of the coarse search.
        elevations_deg: elevations of the coarse search.
        distance_ratio_range: allowed R2N2 distance ratios (distance = 1.75 × ratio).
        search_size: side of the coarse search images (masks are area-resampled to it).
        refine_size: side of the refinement images.
        refine_steps: Adam steps of the refinement (0: coarse poses only).
        refine_dof: ``"full"``: 6-DoF (azimuth, elevation, roll, distance, image-plane offset);
            ``"r2n2"``: R2N2 cameras only (no roll, looking at the origin; elevation kept within
            5° of the searched range, distance within ``distance_ratio_range``).
        hypotheses: local maxima of the coarse score refined per view ...
        hypothesis_margin: ... of those within this IoU of the view's best coarse score.
        ambiguity_eps: hypotheses within this IoU of the best count as equally good.
        ambiguity_min_deg: ... when at least this far (rotation angle) from the best.
        coherence_weight: weight of the views' silhouette coherence (:func:`silhouette_coherence`)
            against the shape's silhouette IoU when one hypothesis per view is chosen (0: each view
            on its own, by the shape alone).
        coherence_min_views: ... used from this many views on (measured on the procedural test
            split with a 0.43-IoU Pix2Vox++/F: at 8 views it cut the median rotation error from 27.5°
            to 18°, at 2 and 4 views it made it worse: two or four silhouettes constrain too little).
        coherence_passes: rounds of the greedy choice (each view in turn, the others fixed).
        min_iou: views whose refined silhouette IoU stays below this are failed.
        min_views: fewer views than this is an error (the calibrated route needs two).
    """

    threshold: float = 0.3
    shrink: float = 0.5
    refine_shrink: float = 1.0
    azimuth_step_deg: float = 5.0
    elevations_deg: tuple[float, ...] = (10.0, 20.0, 27.5, 35.0, 45.0)
    distance_ratio_range: tuple[float, float] = (0.4, 1.6)
    search_size: int = 64
    refine_size: int = 64
    refine_steps: int = 30
    refine_lr: float = 0.02
    refine_dof: str = "full"
    hypotheses: int = 3
    hypothesis_margin: float = 0.1
    ambiguity_eps: float = 0.02
    ambiguity_min_deg: float = 20.0
    coherence_weight: float = 0.5
    coherence_min_views: int = 6
    coherence_passes: int = 2
    min_iou: float = 0.35
    min_views: int = 2


def r2n2_options(**overrides: Any) -> ShapePoseOptions:
    """Options for views drawn like R2N2's (elevation 25–30°, distance ratio 0.65–0.95, no roll):
    the search and the refinement stay within that prior, which a weak shape cannot talk them out of."""
    base: dict[str, Any] = {"elevations_deg": (25.0, 27.5, 30.0), "distance_ratio_range": (0.6, 1.0), "refine_dof": "r2n2"}
    return ShapePoseOptions(**{**base, **overrides})


@dataclass
class ShapePoseResult:
    """What :func:`estimate_shape_poses` found.

    Attributes:
        cameras: one camera per view ``(V,)`` in the shape's frame, for the masks' pixels.
        confidence: ``(V,)`` silhouette IoU of the chosen pose (0 for failed views).
        ok: ``(V,)`` bool, the views whose IoU reached ``min_iou``.
        report: per-view parameters, scores and ambiguity; JSON-serialisable.
    """

    cameras: Cameras
    confidence: torch.Tensor
    ok: torch.Tensor
    report: dict[str, Any] = field(default_factory=dict)


def r2n2_rotation(azimuth: torch.Tensor, elevation: torch.Tensor, roll: torch.Tensor | None = None) -> torch.Tensor:
    """World→camera rotations of R2N2 cameras looking at the origin (docs/conventions.md).

    Args:
        azimuth, elevation: radians, broadcastable shapes ``(*)``.
        roll: radians about the optical axis ``(*)`` or None (0).

    Returns:
        ``(*, 3, 3)`` with rows right, down, forward; differentiable. The camera's
        translation for distance ``d`` is ``(0, 0, d)``.
    """
    azimuth, elevation = torch.broadcast_tensors(azimuth, elevation)
    ca, sa, ce, se = azimuth.cos(), azimuth.sin(), elevation.cos(), elevation.sin()
    forward = -torch.stack([ce * ca, se, ce * sa], dim=-1)
    # forward × (0, 1, 0) = (-f_z, 0, f_x), of length cos(el): normalised in closed form.
    right = torch.stack([sa, torch.zeros_like(sa), -ca], dim=-1)
    down = torch.linalg.cross(forward, right, dim=-1)
    R = torch.stack([right, down, forward], dim=-2)
    if roll is not None:
        cr, sr = roll.cos(), roll.sin()
        z, o = torch.zeros_like(cr), torch.ones_like(cr)
        Rz = torch.stack([torch.stack([cr, -sr, z], -1), torch.stack([sr, cr, z], -1), torch.stack([z, z, o], -1)], -2)
        R = Rz @ R
    return R


def boundary_points(occupancy: torch.Tensor, placement: Placement, threshold: float = 0.3, shrink: float = 0.0) -> torch.Tensor:
    """Centres of the occupied voxels with an empty 6-neighbour (the only ones a silhouette needs).

    Args:
        occupancy: ``(R, R, R)`` probabilities or bools, indexed ``[x, y, z]``.
        placement: the grid's ``translate`` and ``scale``.
        shrink: move every point this many voxels inwards, along the negative gradient of
            the box-smoothed occupancy. "Touch" voxels (docs/conventions.md) reach up to half a
            voxel beyond the surface, so their centres draw a silhouette that is too large.

    Returns:
        ``(N, 3)`` float32 object-frame points.
    """
    if occupancy.ndim != 3 or len(set(occupancy.shape)) != 1:
        raise ValueError(f"occupancy must be (R, R, R), got {tuple(occupancy.shape)}")
    occ = occupancy.float() >= threshold if occupancy.dtype != torch.bool else occupancy
    p = F.pad(occ[None, None].float(), (1, 1, 1, 1, 1, 1))[0, 0] > 0
    inner = p[2:, 1:-1, 1:-1] & p[:-2, 1:-1, 1:-1] & p[1:-1, 2:, 1:-1] & p[1:-1, :-2, 1:-1] & p[1:-1, 1:-1, 2:] & p[1:-1, 1:-1, :-2]
    ijk = torch.nonzero(occ & ~inner)
    idx = ijk.float()
    if shrink and len(ijk):
        sm = F.avg_pool3d(F.pad(occ[None, None].float(), (2, 2, 2, 2, 2, 2)), 3, 1)[0, 0]  # (R+2)³, offset 1
        i, j, k = (ijk + 1).unbind(-1)
        g = torch.stack([sm[i + 1, j, k] - sm[i - 1, j, k], sm[i, j + 1, k] - sm[i, j - 1, k], sm[i, j, k + 1] - sm[i, j, k - 1]], -1)
        idx = idx + shrink * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    r = occupancy.shape[0]
    return (torch.tensor(placement.translate, dtype=torch.float32) + (idx + 0.5) * (float(placement.scale) / r)).float()


def _project(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, f: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Pixels ``(B, N, 2)`` of ``points (N, 3)`` through ``R (B, 3, 3)``, ``t (B, 3)``, focal ``f (B, 2)``, centre ``c (B, 2)``."""
    cam = points @ R.transpose(-1, -2) + t[:, None, :]
    z = cam[..., 2:].clamp_min(1e-3)
    return cam[..., :2] / z * f[:, None, :] + c[:, None, :]


def _hard_silhouettes(uv: torch.Tensor, size: int) -> torch.Tensor:
    """Point splats ``uv (B, N, 2)`` (pixels of a ``size²`` image) → closed silhouettes ``(B, size, size)`` float.

    A morphological closing (3×3) fills the gaps between the splats without moving the outline.
    """
    b = uv.shape[0]
    ij = uv.floor().long()
    inside = (ij >= 0).all(-1) & (ij < size).all(-1)
    flat = torch.where(inside, ij[..., 1] * size + ij[..., 0], torch.full_like(ij[..., 0], size * size))
    img = torch.zeros(b, size * size + 1, dtype=torch.float32).scatter_(1, flat, 1.0)[:, :-1]
    dilated = F.max_pool2d(img.view(b, 1, size, size), 3, 1, 1)
    return -F.max_pool2d(-dilated, 3, 1, 1)[:, 0]


def _soft_silhouettes(uv: torch.Tensor, size: int, kernel: torch.Tensor, gain: float = 1.5) -> torch.Tensor:
    """Differentiable silhouettes ``(B, size, size)``: bilinear splats blurred by ``kernel`` (1-D), ``1 − exp(−gain·density)``."""
    b, _n, _ = uv.shape
    p = uv - 0.5  # pixel centres at integers
    p0 = p.floor().detach()
    w1 = p - p0
    img = torch.zeros(b, (size + 2) * (size + 2), dtype=uv.dtype)
    for dx in (0, 1):
        for dy in (0, 1):
            ix, iy = (p0[..., 0] + dx).long() + 1, (p0[..., 1] + dy).long() + 1
            ok = (ix >= 0) & (ix < size + 2) & (iy >= 0) & (iy < size + 2)
            w = (w1[..., 0] if dx else 1 - w1[..., 0]) * (w1[..., 1] if dy else 1 - w1[..., 1]) * ok
            img = img.scatter_add(1, iy.clamp(0, size + 1) * (size + 2) + ix.clamp(0, size + 1), w)
    dens = img.view(b, size + 2, size + 2)[:, 1:-1, 1:-1]
    return 1.0 - torch.exp(-gain * _blur(dens, kernel))


def _gaussian(sigma: float) -> torch.Tensor:
    r = max(1, math.ceil(2.5 * sigma))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of (soft) images ``(B, H, W)``."""
    inter = (a * b).flatten(1).sum(1)
    return inter / (a.flatten(1).sum(1) + b.flatten(1).sum(1) - inter).clamp_min(1e-6)


def silhouette_coherence(R: torch.Tensor, t: torch.Tensor, f: torch.Tensor, c: torch.Tensor, masks: torch.Tensor, hull_points: torch.Tensor) -> torch.Tensor:
    """How well the views' masks agree with each other under the cameras (no shape involved).

    The visual hull of the masks (the ``hull_points`` that project into every dilated mask) is
    projected back into each view; with consistent cameras it fills each mask, with a wrong
    camera it carves away what the other views see.

    Args:
        R ``(V, 3, 3)``, t ``(V, 3)``, f, c ``(V, 2)``: cameras of the ``(V, S, S)`` ``masks``.
        hull_points: ``(G, 3)`` candidate points (a grid over the object's cube).

    Returns:
        ``(V,)`` IoU of each mask with the projected hull.
    """
    uv, inside = _hull_terms(R, t, f, c, masks, hull_points)
    return _coherence(uv, inside.all(0), masks)


def _hull_terms(R, t, f, c, masks, hull_points) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels ``(B, G, 2)`` of the hull points in each camera and whether they fall in its dilated mask ``(B, G)``."""
    size = masks.shape[-1]
    uv = _project(hull_points, R, t, f, c)
    ij = uv.floor().long()
    ok = (ij >= 0).all(-1) & (ij < size).all(-1)
    loose = F.max_pool2d(masks[:, None], 3, 1, 1)[:, 0].flatten(1)
    flat = ij[..., 1].clamp(0, size - 1) * size + ij[..., 0].clamp(0, size - 1)
    return uv, (torch.gather(loose, 1, flat) > 0) & ok


def _coherence(uv: torch.Tensor, hull: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    if not bool(hull.any()):
        return torch.zeros(masks.shape[0])
    return _iou(_hard_silhouettes(uv[:, hull], masks.shape[-1]), masks)


def _angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    M = Ra @ Rb.transpose(-1, -2)
    cos = ((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(cos))


def _check_inputs(occupancy: torch.Tensor, masks: torch.Tensor, K: torch.Tensor | None, options: ShapePoseOptions) -> tuple[torch.Tensor, torch.Tensor]:
    if options.refine_dof not in ("full", "r2n2"):
        raise ShapePoseError(f"refine_dof must be 'full' or 'r2n2', got {options.refine_dof!r}")
    if masks.ndim != 3:
        raise ShapePoseError(f"masks must be (V, H, W), got shape {tuple(masks.shape)}")
    v, h, w = masks.shape
    if v < options.min_views:
        raise ShapePoseError(f"pose estimation from the shape needs at least {options.min_views} views, got {v}")
    m = masks.float()
    if m.max() > 1.0:
        m = m / 255.0
    empty = [i for i in range(v) if (m[i] >= 0.5).sum() < 4]
    if empty:
        raise ShapePoseError(f"view(s) {', '.join(map(str, empty))} have an empty mask: nothing to align the shape to")
    if K is None:
        K = torch.tensor(r2n2_intrinsics(w, h), dtype=torch.float32).expand(v, 3, 3)
    K = torch.as_tensor(K, dtype=torch.float32)
    if K.shape == (3, 3):
        K = K.expand(v, 3, 3)
    if K.shape != (v, 3, 3):
        raise ShapePoseError(f"K must be (3, 3) or (V, 3, 3) for {v} views, got {tuple(K.shape)}")
    if occupancy.ndim != 3:
        raise ShapePoseError(f"occupancy must be (R, R, R), got shape {tuple(occupancy.shape)}")
    return (m >= 0.5).float(), K.clone()


def _coarse(points: torch.Tensor, masks_s: torch.Tensor, f_s: torch.Tensor, c_s: torch.Tensor, options: ShapePoseOptions) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scores ``(V, A)`` of the ``A`` coarse rotations with their solved distances ``(V, A)``; az/el ``(A,)``."""
    s = options.search_size
    az = torch.deg2rad(torch.arange(0.0, 360.0, options.azimuth_step_deg))
    el = torch.deg2rad(torch.tensor(options.elevations_deg, dtype=torch.float32))
    A_az, A_el = torch.meshgrid(az, el, indexing="ij")
    A_az, A_el = A_az.reshape(-1), A_el.reshape(-1)
    R = r2n2_rotation(A_az, A_el)  # (A, 3, 3)
    cam = points @ R.transpose(-1, -2)  # (A, N, 3)
    d0 = R2N2_DISTANCE_SCALE * 0.8
    xy0 = cam[..., :2] / (cam[..., 2:] + d0)  # normalised image coordinates at distance d0
    ext0 = (xy0.amax(1) - xy0.amin(1)).clamp_min(1e-4)  # (A, 2)
    lo, hi = options.distance_ratio_range
    scores, dists = [], []
    for i in range(masks_s.shape[0]):
        m = masks_s[i]
        ys, xs = torch.nonzero(m > 0, as_tuple=True)
        ext_m = torch.stack([xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]).float() - 1.0  # centre to centre, like points
        # silhouette extent ∝ 1/d (weak perspective): match the larger of the two relative extents.
        ratio = (ext_m / f_s[i]) / ext0
        d = (d0 / ratio.amax(-1)).clamp(lo * R2N2_DISTANCE_SCALE, hi * R2N2_DISTANCE_SCALE)  # (A,)
        t = torch.zeros(len(d), 3)
        t[:, 2] = d
        uv = _project(points, R, t, f_s[i].expand(len(d), 2), c_s[i].expand(len(d), 2))
        sil = _hard_silhouettes(uv, s)
        scores.append(_iou(sil, m.expand_as(sil)))
        dists.append(d)
    return torch.stack(scores), torch.stack(dists), A_az, A_el


def _peaks(score: torch.Tensor, n_az: int, n_el: int, k: int, window: int, margin: float) -> list[int]:
    """Indices (into the flattened az × el grid) of the ``k`` best local maxima over azimuth (circular)
    that score within ``margin`` of the best."""
    per_az, el_idx = score.view(n_az, n_el).max(1)
    pooled = F.max_pool1d(torch.cat([per_az[-window:], per_az, per_az[:window]])[None, None], 2 * window + 1, 1)[0, 0]
    is_peak = per_az >= pooled
    order = torch.argsort(torch.where(is_peak, per_az, per_az - 10.0), descending=True)
    best = per_az[order[0]]
    return [int(a) * n_el + int(el_idx[a]) for a in order[:k] if per_az[a] >= best - margin]


def _refine(points, masks_r, f_r, c_r, az, el, logd, options: ShapePoseOptions):
    """Adam on (az, el, roll, log d, offset) of ``B`` hypotheses against their masks ``(B, S, S)``."""
    b = az.shape[0]
    params = [az.clone().requires_grad_(), el.clone().requires_grad_(), torch.zeros(b, requires_grad=True), logd.clone().requires_grad_(), torch.zeros(b, 2, requires_grad=True)]
    opt = Adam(params, lr=options.refine_lr)
    size = options.refine_size
    steps = options.refine_steps
    kernels = [_gaussian(1.5), _gaussian(0.75)]  # coarse to fine
    log_d = tuple(math.log(r * R2N2_DISTANCE_SCALE) for r in options.distance_ratio_range)
    el_range = (math.radians(min(options.elevations_deg) - 5.0), math.radians(max(options.elevations_deg) + 5.0))
    targets = [_blur(masks_r, k) for k in kernels]
    with torch.enable_grad():
        for step in range(steps):
            stage = 0 if step < steps // 2 else 1
            kernel, target = kernels[stage], targets[stage]
            R = r2n2_rotation(params[0], params[1], params[2])
            d = params[3].exp()
            t = torch.cat([params[4] * d[:, None], d[:, None]], dim=1)
            uv = _project(points, R, t, f_r, c_r)
            sil = _soft_silhouettes(uv, size, kernel)
            loss = (1.0 - _iou(sil, target)).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                params[3].clamp_(*log_d)
                if options.refine_dof == "r2n2":
                    params[1].clamp_(*el_range)
                    params[2].zero_()
                    params[4].zero_()
    return [p.detach() for p in params]


def _blur(images: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Separable blur of ``(B, H, W)`` images by the odd 1-D ``kernel`` (zero padding).

    Shifted sums rather than ``conv2d``: for single-channel images they are about 3× faster
    forward and backward on the CPU.
    """
    k = kernel.numel()
    r = k // 2
    h, w = images.shape[-2:]
    x = F.pad(images, (r, r, 0, 0))
    x = sum(kernel[i] * x[..., :, i : i + w] for i in range(k))
    x = F.pad(x, (0, 0, r, r))
    return sum(kernel[i] * x[..., i : i + h, :] for i in range(k))


def _cube_points(placement: Placement, n: int) -> torch.Tensor:
    """``(n³, 3)`` centres of an ``n³`` grid over the placement's cube, grown by 10 % (the hull may reach past the shape)."""
    side = float(placement.scale) * 1.1
    lo = torch.tensor(placement.translate, dtype=torch.float32) - 0.05 * float(placement.scale)
    g = (torch.arange(n, dtype=torch.float32) + 0.5) * (side / n)
    x, y, z = torch.meshgrid(g, g, g, indexing="ij")
    return torch.stack([x, y, z], -1).reshape(-1, 3) + lo


def _pose(az, el, roll, logd, off):
    R = r2n2_rotation(az, el, roll)
    d = logd.exp()
    t = torch.cat([off * d[:, None], d[:, None]], dim=1)
    return R, t


def estimate_shape_poses(
    occupancy: torch.Tensor,
    placement: Placement,
    masks: torch.Tensor,
    K: torch.Tensor | None = None,
    options: ShapePoseOptions | None = None,
    names: Sequence[str] | None = None,
) -> ShapePoseResult:
    """Pose every view in the shape's frame by aligning the shape's silhouette to the view's mask.

    Args:
        occupancy: ``(R, R, R)`` occupancy probabilities (or bools) ``[x, y, z]`` of the object.
        placement: the grid's placement (``translate``, ``scale``; a ``p2v.grid.GridPlacement``).
        masks: ``(V, H, W)`` object masks or alpha (``[0, 1]`` floats, bools, or 0–255), all views
            of one size.
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics of the masks' pixels; default R2N2's camera
            (Blender's 35 mm lens, the principal point at the centre).
        options: :class:`ShapePoseOptions`.
        names: view names for the report.

    Returns:
        :class:`ShapePoseResult`: cameras ``(V,)`` with the given K, per-view confidence (the
        silhouette IoU) and a report (``views``: azimuth/elevation/roll in degrees, distance
        ratio, coarse and refined IoU, ``ambiguous``, ``alternatives``).

    Raises:
        ShapePoseError: fewer than ``min_views`` views, an empty mask, an empty shape, or no
        view reaching ``min_iou``.
    """
    # The refinement needs autograd, also when the caller runs under torch.inference_mode():
    # leave it and copy the inputs out of it (inference tensors cannot enter autograd).
    with torch.inference_mode(False), torch.no_grad():
        occupancy = torch.as_tensor(occupancy).detach().cpu().clone()
        masks = torch.as_tensor(masks).detach().cpu().clone()
        K = None if K is None else torch.as_tensor(K).detach().cpu().clone()
        return _estimate(occupancy, placement, masks, K, options or ShapePoseOptions(), names)


def _estimate(occupancy: torch.Tensor, placement: Placement, masks: torch.Tensor, K: torch.Tensor | None, options: ShapePoseOptions, names) -> ShapePoseResult:
    t0 = time.perf_counter()
    masks_t, K = _check_inputs(occupancy, masks, K, options)
    v, h, w = masks_t.shape
    names = list(names) if names is not None else [f"view {i}" for i in range(v)]
    points = boundary_points(occupancy, placement, options.threshold, options.shrink)
    if len(points) < 4:
        raise ShapePoseError(f"the shape has no occupied voxels at threshold {options.threshold:g}: nothing to align the views to")

    def frame(size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        sx, sy = size / w, size / h
        f = torch.stack([K[:, 0, 0] * sx, K[:, 1, 1] * sy], -1)
        c = torch.stack([K[:, 0, 2] * sx, K[:, 1, 2] * sy], -1)
        m = (F.interpolate(masks_t[:, None], size=(size, size), mode="area")[:, 0] >= 0.5).float()
        return m, f, c

    m_s, f_s, c_s = frame(options.search_size)
    scores, dists, A_az, A_el = _coarse(points, m_s, f_s, c_s, options)
    n_el = len(options.elevations_deg)
    n_az = len(A_az) // n_el
    window = max(1, round(15.0 / options.azimuth_step_deg))
    hyp = [_peaks(scores[i], n_az, n_el, options.hypotheses, window, options.hypothesis_margin) for i in range(v)]
    view_idx = torch.tensor([i for i in range(v) for _ in hyp[i]])
    cand = torch.tensor([a for hs in hyp for a in hs])
    coarse_iou = scores[view_idx, cand]
    az, el, logd = A_az[cand], A_el[cand], dists[view_idx, cand].log()
    az0, el0, logd0 = az, el, logd
    roll, off = torch.zeros_like(az), torch.zeros(len(az), 2)
    m_r, f_r, c_r = frame(options.refine_size)
    if options.refine_steps > 0:
        soft_points = boundary_points(occupancy, placement, options.threshold, options.refine_shrink)
        az, el, roll, logd, off = _refine(soft_points, m_r[view_idx], f_r[view_idx], c_r[view_idx], az, el, logd, options)
    R, t = _pose(az, el, roll, logd, off)
    # Final score: hard silhouettes at the refinement size, as in the coarse search; a refined
    # pose replaces its coarse start only where it scores higher.
    iou = _iou(_hard_silhouettes(_project(points, R, t, f_r[view_idx], c_r[view_idx]), options.refine_size), m_r[view_idx])
    if options.refine_steps > 0:
        R0, t0_ = _pose(az0, el0, torch.zeros_like(az0), logd0, torch.zeros(len(az0), 2))
        iou0 = _iou(_hard_silhouettes(_project(points, R0, t0_, f_r[view_idx], c_r[view_idx]), options.refine_size), m_r[view_idx])
        keep = iou0 >= iou
        az, el, logd = torch.where(keep, az0, az), torch.where(keep, el0, el), torch.where(keep, logd0, logd)
        roll, off = torch.where(keep, 0.0, roll), torch.where(keep[:, None], 0.0, off)
        R, t, iou = torch.where(keep[:, None, None], R0, R), torch.where(keep[:, None], t0_, t), torch.maximum(iou, iou0)
        refined = (~keep).tolist()
    else:
        refined = [False] * len(az)

    best = []
    for i in range(v):
        sel = (view_idx == i).nonzero()[:, 0]
        best.append(int(sel[torch.argmax(iou[sel])]))
    # One hypothesis per view: greedy, each view in turn with the others fixed, on the shape's
    # silhouette IoU and the views' silhouette coherence.
    chosen = list(best)
    coherence = None
    cw = options.coherence_weight
    if cw > 0 and v >= max(2, options.coherence_min_views):
        # Every hypothesis's pixels of the hull grid and mask test, once; a choice is then an AND.
        uv_h, inside_h = _hull_terms(R, t, f_s[view_idx], c_s[view_idx], m_s[view_idx], _cube_points(placement, 32))

        def objective(sel: list[int]) -> tuple[float, torch.Tensor]:
            j = torch.tensor(sel)
            coh = _coherence(uv_h[j], inside_h[j].all(0), m_s)
            return float(((1 - cw) * iou[j] + cw * coh).mean()), coh

        score, coherence = objective(chosen)
        for _ in range(options.coherence_passes):
            changed = False
            for i in range(v):
                for j in (view_idx == i).nonzero()[:, 0].tolist():
                    if j == chosen[i]:
                        continue
                    trial = chosen[:i] + [j] + chosen[i + 1 :]
                    sc, coh = objective(trial)
                    if sc > score + 1e-6:
                        chosen, score, coherence, changed = trial, sc, coh, True
            if not changed:
                break
    views = []
    for i in range(v):
        sel = (view_idx == i).nonzero()[:, 0]
        b = best[i]
        pick = chosen[i]
        near = [int(j) for j in sel if iou[j] >= iou[b] - options.ambiguity_eps]
        distinct = [j for j in near if j != pick and float(_angle_deg(R[j], R[pick])) >= options.ambiguity_min_deg]
        alts = [
            {
                "azimuth": float(torch.rad2deg(az[j]) % 360),
                "elevation": float(torch.rad2deg(el[j])),
                "iou": float(iou[j]),
                "rotation_from_chosen_deg": float(_angle_deg(R[j], R[pick])),
            }
            for j in distinct
        ]
        views.append(
            {
                "name": names[i],
                "azimuth": float(torch.rad2deg(az[pick]) % 360),
                "elevation": float(torch.rad2deg(el[pick])),
                "roll": float(torch.rad2deg(roll[pick])),
                "distance_ratio": float(logd[pick].exp() / R2N2_DISTANCE_SCALE),
                "coarse_iou": float(coarse_iou[pick]),
                "iou": float(iou[pick]),
                "coherence": None if coherence is None else float(coherence[i]),
                "refined": refined[pick],
                "ok": bool(iou[pick] >= options.min_iou),
                "ambiguous": bool(distinct),
                "alternatives": alts,
            }
        )
    idx = torch.tensor(chosen)
    confidence = iou[idx]
    ok = confidence >= options.min_iou
    if not bool(ok.any()):
        raise ShapePoseError(f"no view matches the shape's silhouette (best IoU {float(confidence.max()):.2f} < {options.min_iou:g})")
    cams = Cameras(K, R[idx], t[idx], torch.tensor([[w, h]] * v, dtype=torch.float32))
    report = {
        "method": "shape",
        "views": views,
        "views_ok": int(ok.sum()),
        "views_ambiguous": sum(x["ambiguous"] for x in views),
        "mean_iou": float(confidence.mean()),
        "points": len(points),
        "seconds": time.perf_counter() - t0,
    }
    return ShapePoseResult(cams, torch.where(ok, confidence, torch.zeros_like(confidence)), ok, report)
