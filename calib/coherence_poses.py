"""Camera poses from silhouettes alone: multi-view silhouette coherence (no category prior).

Hernández, Schmitt and Cipolla (PAMI 2007): a set of silhouettes is *coherent* under a set of
cameras when every silhouette equals the projection of the visual hull of all of them. With
wrong cameras the other views carve away part of what a view sees, and its silhouette is no
longer covered by the projected hull. Maximising coherence over the cameras recovers them
without features and without any knowledge of the object's kind, the better the more views.

Coherence is measured the way the paper's ray formulation reads. From every foreground pixel
of view ``i`` a ray is cast through the object's depth range; the ray is covered when some
point on it lies inside the silhouettes of all other views. A binary test saturates (with a
pixel of tolerance many wrong camera sets cover every ray), so each ray gets its *miss
distance*: over the ray's points, the smallest of the largest distance (distance transform of
the masks, in pixels) by which a point falls outside another view's silhouette, capped at
``miss_cap`` of the image side. The coherence of view ``i`` is one minus its rays' mean capped
miss over the cap (1 for exact cameras, up to the masks' resolution); a camera set scores the
mean over views. Look-ups are nearest-pixel (coarse search) or bilinear (refinement,
differentiable), vectorised over rays, depths, views and hypotheses.

Captures are assumed object-centred: every camera looks at the object (up to an image-plane
offset), from about the same distance, with the world's +Y up. Each view is parametrised by
``(azimuth, elevation, roll, log distance, offset_x, offset_y)`` as an R2N2 camera
(:func:`calib.shape_poses.r2n2_rotation`, docs/conventions.md); view 0 fixes the gauge
(azimuth 0 and its distance: the calibrated route is trained free of yaw, so only the poses
relative to view 0 matter). The estimator:

1. **Coarse search.** Hypotheses from a turntable guess (equal azimuth steps in the order
   given, both directions; three views or more) and from greedy insertion (views added one at
   a time, each scanned over azimuth and a few elevations within the plausible band against
   the views placed so far) in several orders, each improved by rounds of coordinate scans
   (every view rescanned over the whole turn with the others fixed).
2. **Refinement** of the best few distinct hypotheses and their mirror images (azimuths
   negated: what the silhouettes of a bilaterally symmetric object cannot tell) by Adam on the
   bilinear coherence.
3. **Ranking** by coherence; hypotheses within ``ambiguity_eps`` of the best with a view more
   than ``ambiguity_min_deg`` away (a half turn for a box, any azimuth for a bottle) are
   flagged as equally good. With the images (``images=``), the colours tell what the
   silhouettes cannot: the best hypotheses are searched again, each view moved over the whole
   turn among the positions that keep the silhouettes coherent, by their *photo-consistency*
   (:mod:`calib.photo_consistency`: whether the views agree on the colours of the hull's
   surface they share), and all are ranked by coherence minus ``photo_weight`` times it.
4. **Frame**: the visual hull of each hypothesis is turned about +Y so that its smallest
   horizontal bounding rectangle is axis-aligned (``align_yaw``: where made objects have their
   box, and how the training objects stand in the grid), centred at the origin and scaled so
   that its bounding box has the diagonal of the training objects (1: the cube the grid covers,
   docs/conventions.md).

:func:`alternate` takes a ``reconstruct`` callable (cameras → occupancy probabilities and grid
placement) and alternates: poses → reconstruct → refine the poses against coherence and the
reconstruction's silhouettes → … . This module knows nothing of networks; ``p2v.pose_prior``
wires the calibrated model in. :func:`silhouette_coherence` scores any cameras (COLMAP's, the
shape prior's) against the masks, the check ``--poses auto`` chooses by.

Conventions as :mod:`calib.cameras`: world→camera ``x = R X + t``, OpenCV axes, pixel origin at
the top-left corner.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from calib.cameras import R2N2_DISTANCE_SCALE, Cameras, r2n2_intrinsics
from calib.optim import Adam
from calib.shape_poses import r2n2_rotation
from p2v.errors import P2VError

R2N2_MEAN_DISTANCE = R2N2_DISTANCE_SCALE * 0.8  # view 0's distance (the scale gauge) before the frame is normalised


class CoherencePoseError(P2VError):
    """The silhouettes could not be posed (bad input: too few views, an empty mask, bad shapes)."""


@dataclass
class CoherencePoseOptions:
    """Settings of :func:`estimate_coherence_poses`.

    Attributes:
        elevation_range_deg: plausible camera elevations (degrees above the horizon); the coarse
            scans use ``search_elevations_deg`` (default: the band's middle, and for a band wider
            than 10° also points at 20 % and 80 % of it), the refinement keeps views in the band.
        azimuth_step_deg: azimuth spacing of the coarse scans.
        distance_range: allowed camera distances relative to view 0's.
        test_size: side of the masks whose distance transforms are looked up (cost-free).
        ray_size: rays are cast from the foreground pixels of masks this size ...
        depth_samples: ... with this many points each over the object's depth range.
        miss_cap: a ray's miss distance is capped at this fraction of the image side.
        depth_radius: the rays' depth range is ``±depth_radius`` times the largest silhouette
            half-diagonal at its camera's distance (a bound of the object's radius).
        restarts: insertion orders of the general search (the given order, then random ones).
        passes: rounds of coordinate scans per hypothesis.
        turntable: also try equal azimuth steps in the order given (both directions).
        feature_weight: weight of the agreement with the feature matches' relative rotations
            (:func:`match_views`; per pair ``w·exp(−‖R_j R_iᵀ − Q_ij‖² / ρ)``, summed and divided
            by the number of views) beside the mean coherence.
        feature_tolerance_deg: the rotation disagreement at which a pair's agreement falls to 1/e.
        refine_hypotheses: distinct hypotheses refined (best coarse scores; their mirrors too).
        refine: ``"local"``: coordinate pattern search on the ranking's measure
            (:func:`_local_search`, steps ``local_steps_deg``); ``"adam"``: Adam on the bilinear
            measure (``refine_steps``, ``refine_lr``; several times slower); ``"none"``.
        local_depth_samples: depth samples of the pattern search (``refine="local"``; the
            ranking after it uses ``refine_depth_samples``).
        refine_steps, refine_lr: Adam steps and learning rate (``refine="adam"``, and :func:`alternate`).
        refine_dof: ``"full"``: azimuth, elevation, roll, distance and an image-plane offset;
            ``"look_at"``: no roll, no offset (cameras looking at the object's centre).
        refine_ray_size, refine_depth_samples: resolutions of the refinement, the ranking and
            :func:`silhouette_coherence` (finer than the search's: the depth samples' spacing is
            what bounds the measure's precision).
        ambiguity_eps: hypotheses within this coherence of the best count as equally good ...
        ambiguity_min_deg: ... when one of their views is at least this far from the best's.
        hull_diagonal: bounding-box diagonal the visual hull is scaled to (0: keep the search
            frame: view 0 at distance ``R2N2_MEAN_DISTANCE``, cameras looking at the origin).
        align_yaw: turn the normalised frame about +Y so that the hull's smallest horizontal bounding
            rectangle lies on the x and z axes (and measure the diagonal there): the calibrated
            network was trained on objects in their canonical yaw (up to quarter turns), which is
            where most made objects have their box; +0.01–0.03 IoU@0.3 on these poses.
        photo_weight: with the images (``estimate_coherence_poses(images=…)``), the weight of their
            photo-consistency (:mod:`calib.photo_consistency`: do the views agree on the colour
            of the hull's surface they share; 0 agree, about 1 random) against the score: the
            best ``photo_hypotheses`` are searched again, each view in turn moved over the whole
            turn at ``photo_azimuth_step_deg`` (the others fixed), where among the moves within
            ``photo_coherence_eps`` of the scan's best coherence (at most ``photo_candidates``,
            ``photo_passes`` rounds) ``score − photo_weight · photo`` is highest, refined again,
            and ranked by that (one colour, no texture: the photo term is 0 and nothing moves).
            This is what tells the turns that silhouettes cannot (a bottle's, a box's half
            turn). 0: silhouettes and feature pairs only.
        photo_search_max_views: the search again runs up to this many views (what it was measured
            to at most); with more, the hypotheses are only ranked with the photo term (the
            search costs about 40 % more time at 8 views, and grows with the views).
        photo_resolution: voxels per side of the photo-consistency grid (a cube around the best
            hypothesis's visual hull).
        seed: random insertion orders.
        min_views: fewer views than this is an error (at least 2).
        workers: threads that run the independent searches (the coarse hypotheses, then the
            refinements) side by side; 0: torch's thread count. Same result with any number:
            every search is deterministic and its inputs are drawn before any runs.
    """

    elevation_range_deg: tuple[float, float] = (0.0, 50.0)
    search_elevations_deg: tuple[float, ...] | None = None
    azimuth_step_deg: float = 10.0
    distance_range: tuple[float, float] = (0.6, 1.6)
    test_size: int = 128
    ray_size: int = 16
    depth_samples: int = 16
    miss_cap: float = 0.04
    depth_radius: float = 1.0
    restarts: int = 2
    passes: int = 2
    turntable: bool = True
    feature_weight: float = 0.1
    feature_tolerance_deg: float = 15.0
    refine_hypotheses: int = 1
    refine: str = "local"
    local_steps_deg: tuple[float, ...] = (4.0, 2.0, 1.0)
    local_depth_samples: int = 32
    refine_steps: int = 25
    refine_lr: float = 0.01
    refine_dof: str = "full"
    refine_ray_size: int = 20
    refine_depth_samples: int = 48
    ambiguity_eps: float = 0.01
    ambiguity_min_deg: float = 20.0
    hull_diagonal: float = 1.0
    align_yaw: bool = True
    seed: int = 0
    min_views: int = 2
    workers: int = 0
    photo_weight: float = 0.2
    photo_azimuth_step_deg: float = 15.0
    photo_coherence_eps: float = 0.05
    photo_candidates: int = 4
    photo_passes: int = 2
    photo_hypotheses: int = 2
    photo_search_max_views: int = 8
    photo_resolution: int = 24

    def elevations(self) -> tuple[float, ...]:
        """The elevations (degrees) of the coarse scans."""
        if self.search_elevations_deg:
            return tuple(self.search_elevations_deg)
        lo, hi = self.elevation_range_deg
        if hi - lo <= 10.0:
            return ((lo + hi) / 2,)
        return (lo + 0.2 * (hi - lo), (lo + hi) / 2, lo + 0.8 * (hi - lo))


def r2n2_coherence_options(**overrides: Any) -> CoherencePoseOptions:
    """Options for views drawn like R2N2's (elevation 25–30°, distance ratio 0.65–0.95, no roll)."""
    base: dict[str, Any] = {"elevation_range_deg": (24.0, 31.0), "distance_range": (0.65, 1.5), "refine_dof": "look_at"}
    return CoherencePoseOptions(**{**base, **overrides})


@dataclass
class CoherenceHypothesis:
    """One camera set for the views, with its coherence.

    Attributes:
        cameras: ``(V,)`` cameras of the masks' pixels in the normalised frame.
        params: ``(V, 6)`` azimuth, elevation, roll (radians), log distance, image-plane offset
            in the search frame (view 0 at azimuth 0).
        coherence: ``(V,)`` per-view coherence in [0, 1].
        origin: how the hypothesis was found (``turntable+``, ``insertion 2``, ``mirror of …``).
        features: the feature term of the score (0 without feature pairs).
        photo: the photo-consistency of the images under these cameras (lower is better;
            ``nan`` without images, or where it cannot tell). Hypotheses are ranked by
            ``score − photo_weight · photo`` (the photo term 0 where ``nan``).
    """

    cameras: Cameras
    params: Tensor
    coherence: Tensor
    origin: str
    features: float = 0.0
    photo: float = float("nan")

    @property
    def score(self) -> float:
        """Mean coherence over the views plus the feature term."""
        return float(self.coherence.mean()) + self.features


@dataclass
class CoherencePoseResult:
    """What :func:`estimate_coherence_poses` found.

    Attributes:
        cameras: ``(V,)`` cameras of the best hypothesis in the normalised frame (visual hull
            centred at the origin, its bounding-box diagonal ``hull_diagonal``, +Y up), for the
            masks' pixels and the given K.
        coherence: ``(V,)`` per-view coherence of those cameras.
        hypotheses: every refined hypothesis, best first (the first is ``cameras``).
        report: per-view parameters, the hypotheses' scores, ambiguity, seconds; JSON-serialisable.
    """

    cameras: Cameras
    coherence: Tensor
    hypotheses: list[CoherenceHypothesis]
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def score(self) -> float:
        """Mean coherence over the views."""
        return float(self.coherence.mean())

    @property
    def look_at(self) -> Tensor:
        """``(3,)``: the point the cameras look at (the search frame's origin), in the normalised frame."""
        frame = self.report.get("frame", {})
        Y = _yaw_matrix(math.radians(float(frame.get("yaw_deg", 0.0)))).double()  # the search frame turned into the normalised one
        return -float(frame.get("scale", 1.0)) * (Y @ torch.tensor(frame.get("hull_center_in_search_frame", [0.0, 0.0, 0.0]), dtype=torch.float64))


# --------------------------------------------------------------------------- geometry


def pose_from_params(params: Tensor) -> tuple[Tensor, Tensor]:
    """World→camera ``(R (…, 3, 3), t (…, 3))`` of object-centred cameras ``params (…, 6)``.

    ``params`` are azimuth, elevation, roll (radians, as :func:`calib.shape_poses.r2n2_rotation`),
    log distance ``log d`` and an image-plane offset ``(ox, oy)``: ``t = (ox·d, oy·d, d)``, so
    the origin projects ``(ox, oy)`` (normalised image units) off the principal point.
    Differentiable.
    """
    R = r2n2_rotation(params[..., 0], params[..., 1], params[..., 2])
    d = params[..., 3].exp()
    t = torch.stack([params[..., 4] * d, params[..., 5] * d, d], dim=-1)
    return R, t


def relative_rotation_deg(Ra: Tensor, Rb: Tensor) -> Tensor:
    """Per view, the angle ``(V,)`` between ``Ra_i Ra_0ᵀ`` and ``Rb_i Rb_0ᵀ`` (two camera sets ``(V, 3, 3)``):
    rotation errors relative to view 0, whatever frame each set is in."""
    Ra, Rb = Ra.double(), Rb.double()
    M = (Ra @ Ra[0].T) @ (Rb @ Rb[0].T).transpose(-1, -2)
    return torch.rad2deg(torch.arccos(((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))).float()


def _resample(masks: Tensor, size: int) -> Tensor:
    """Binary masks ``(V, H, W)`` area-resampled to ``(V, size, size)`` (>= 0.5)."""
    return (F.interpolate(masks[:, None], size=(size, size), mode="area")[:, 0] >= 0.5).float()


def _scaled_intrinsics(K: Tensor, w: int, h: int, size: int) -> tuple[Tensor, Tensor]:
    """Focal ``(V, 2)`` and principal point ``(V, 2)`` of ``K (V, 3, 3)`` for the image resampled to ``size²``."""
    f = torch.stack([K[:, 0, 0] * size / w, K[:, 1, 1] * size / h], -1)
    c = torch.stack([K[:, 0, 2] * size / w, K[:, 1, 2] * size / h], -1)
    return f, c


def _distance_transform(masks: Tensor) -> Tensor:
    """``(V, S, S)`` distance (pixels) of every pixel to the nearest foreground pixel (0 inside)."""
    import cv2

    return torch.from_numpy(np.stack([cv2.distanceTransform((m.numpy() < 0.5).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) for m in masks]).astype(np.float32))


@dataclass
class _Views:
    """The masks of one object prepared for coherence tests.

    Attributes:
        dt: ``(V, (S + 2)²)`` distance (pixels at ``size``) of each pixel to the silhouette (0 inside)
            with a border far outside (where points outside the image or behind the camera land),
            flattened; dt_img ``(V, 1, S, S)`` the images; cap: misses are capped at this many pixels.
        f, c: ``(V, 2)`` focal and principal point at ``size``.
        dirs: ``(V, N, 3)`` camera-frame directions ``(x/z, y/z, 1)`` of each view's foreground
            rays (one per occupied cell of the ray grid, :func:`_rays`), padded; valid ``(V, N)``;
            count ``(V,)``.
    """

    dt: Tensor
    dt_img: Tensor
    f: Tensor
    c: Tensor
    dirs: Tensor
    valid: Tensor
    count: Tensor
    size: int
    cap: float


def _rays(masks: Tensor, K: Tensor, size: int, fine: int) -> tuple[Tensor, Tensor, Tensor]:
    """Camera-frame directions ``(V, N, 3)`` of one ray per occupied cell of a ``size²`` grid over each mask.

    The masks are resampled to ``fine²`` and every cell that holds foreground casts a ray
    through the mean position of its foreground pixels: thin parts (a rod, a lamp's neck) keep
    their rays, and every ray stays inside the silhouette.
    """
    _, h, w = masks.shape
    m = _resample(masks, fine)[:, None]
    f, c = _scaled_intrinsics(K, w, h, fine)
    ys, xs = torch.meshgrid(torch.arange(fine, dtype=torch.float32) + 0.5, torch.arange(fine, dtype=torch.float32) + 0.5, indexing="ij")
    cnt = F.adaptive_avg_pool2d(m, size)[:, 0]
    mx = F.adaptive_avg_pool2d(m * xs, size)[:, 0] / cnt.clamp_min(1e-9)
    my = F.adaptive_avg_pool2d(m * ys, size)[:, 0] / cnt.clamp_min(1e-9)
    v = m.shape[0]
    occupied = (cnt > 0).flatten(1)
    counts = occupied.sum(1).long()
    n = int(counts.max())
    dirs = torch.zeros(v, n, 3)
    valid = torch.zeros(v, n, dtype=torch.bool)
    for i in range(v):
        sel = occupied[i]
        k = int(sel.sum())
        dirs[i, :k, 0] = (mx[i].flatten()[sel] - c[i, 0]) / f[i, 0]
        dirs[i, :k, 1] = (my[i].flatten()[sel] - c[i, 1]) / f[i, 1]
        dirs[i, :k, 2] = 1.0
        valid[i, :k] = True
    return dirs, valid, counts


def _prepare(masks: Tensor, K: Tensor, options: CoherencePoseOptions, ray_size: int | None = None) -> _Views:
    _, h, w = masks.shape
    size = options.test_size
    cap = max(1.0, options.miss_cap * size)
    dt = _distance_transform(_resample(masks, size))
    flat = F.pad(dt, (1, 1, 1, 1), value=1e4).flatten(1)
    f, c = _scaled_intrinsics(K, w, h, size)
    dirs, valid, count = _rays(masks, K, ray_size or options.ray_size, size)
    return _Views(flat, dt[:, None], f, c, dirs, valid, count, size, cap)


def _lookup(views: _Views, j: int | Tensor, points: Tensor, R: Tensor, t: Tensor, step: Tensor | None = None) -> Tensor:
    """Capped miss ``(…, N, D)`` in [0, 1] of world points ``(…, 3, N, D)`` (coordinates first)
    against view ``j``'s mask under ``R (…, 3, 3), t (…, 3)`` (nearest pixel).

    ``j`` may also be a tensor ``(O,)`` of views: then ``R`` and ``t`` carry them as their
    leading dimension (``(O, …, 3, 3)``, ``(O, …, 3)``) and so does the result: one call for
    several views (the search's cost is the number of tensor operations, not their size).

    ``step`` (``(…, 3, N, 1)`` or ``(…, 3, N, D)``): the world offset from each point to the next
    depth sample of its ray. A ray's samples are discrete: the miss is reduced by half the sample
    spacing projected into view ``j`` (and by half a pixel for the nearest-pixel look-up), so
    that a ray whose samples straddle a thin part of the hull is not charged for the gap.
    Without it thin hulls are penalised and wrong cameras that carve less win.

    Coordinates first because it is several times faster than ``(…, P, 3)``: the 3×3 products
    are row operations and every coordinate a contiguous row.
    """
    n, d = points.shape[-2:]
    cam = torch.matmul(R, points.flatten(-2)).add_(t[..., :, None])
    x, y, z = cam.unflatten(-1, (n, d)).unbind(-3)
    inv = z.clamp_min(1e-6).reciprocal_()
    size = views.size
    if isinstance(j, int):
        f0, f1, c0, c1 = float(views.f[j, 0]), float(views.f[j, 1]), float(views.c[j, 0]) + 1.0, float(views.c[j, 1]) + 1.0
        table, offset = views.dt[j], None
    else:  # per-view constants broadcast along the leading dimension; one table of all views
        shape = (-1,) + (1,) * (x.dim() - 1)
        f0, f1 = views.f[j, 0].view(shape), views.f[j, 1].view(shape)
        c0, c1 = (views.c[j, 0] + 1.0).view(shape), (views.c[j, 1] + 1.0).view(shape)
        table, offset = views.dt.view(-1), (j * views.dt.shape[1]).view(shape)
    xn, yn = x * inv, y * inv
    # pixel + 1 in the padded table; points behind the camera are sent to the border
    u = (xn * f0).add_(c0).floor_().clamp_(0, size + 1)
    idx = (yn * f1).add_(c1).floor_().clamp_(0, size + 1).mul_(size + 2).add_(u)
    idx.masked_fill_(z <= 1e-6, 0.0)
    idx = idx.long()
    if offset is not None:
        idx += offset
    miss = table[idx]
    if step is not None:
        sx, sy, sz = torch.matmul(R, step.flatten(-2)).unflatten(-1, step.shape[-2:]).unbind(-3)
        # the step's image motion: f · (s_xy − x_n · s_z) / z
        miss = miss - torch.hypot((sx - xn * sz).mul_(f0), (sy - yn * sz).mul_(f1)).mul_(inv).mul_(0.5)
    return miss.sub_(0.5).div_(views.cap).clamp_(0.0, 1.0)


def _ray_points_t(dirs: Tensor, R: Tensor, t: Tensor, depths: Tensor) -> Tensor:
    """World points ``(…, 3, N, D)`` (coordinates first, :func:`_lookup`) along camera rays
    ``dirs (N, 3)`` of cameras ``R (…, 3, 3), t (…, 3)`` at camera depths ``depths (…, D)``."""
    n, d = dirs.shape[0], depths.shape[-1]
    cam = dirs.T[:, :, None] * depths[..., None, None, :] - t[..., :, None, None]  # (…, 3, N, D)
    return torch.matmul(R.transpose(-1, -2), cam.flatten(-2)).unflatten(-1, (n, d))


def _ray_steps_t(dirs: Tensor, R: Tensor, radius: float, n_depth: int) -> Tensor:
    """``(…, 3, N, 1)``: the world offset between consecutive depth samples of each ray (:func:`_ray_points_t`)."""
    return torch.matmul(R.transpose(-1, -2), dirs.T * (2.0 * radius / max(1, n_depth - 1)))[..., None]


def _ray_steps(dirs: Tensor, R: Tensor, radius: float, n_depth: int) -> Tensor:
    """World offsets ``(…, N, 3)`` between consecutive depth samples of rays ``dirs (N, 3)`` of cameras ``R (…, 3, 3)``."""
    return (dirs * (2.0 * radius / max(1, n_depth - 1))) @ R


def _depths(center_z: Tensor, radius: float, n: int) -> Tensor:
    """Depth samples ``(…, n)`` over ``[z − radius, z + radius]`` around the object centre's depth ``z (…)``."""
    s = torch.linspace(-1.0, 1.0, n, dtype=center_z.dtype)
    return (center_z[..., None] + radius * s).clamp_min(0.05 * float(center_z.detach().min()))


@dataclass
class ViewPair:
    """A relative rotation between two views from feature matches (:func:`match_views`).

    Attributes:
        i, j: the views (``i < j``).
        rotation: ``(3, 3)`` ``R_j R_iᵀ``, camera ``i`` → camera ``j``.
        inliers: matches consistent with the two-view geometry.
        weight: in [0, 1], from the inlier count.
    """

    i: int
    j: int
    rotation: Tensor
    inliers: int
    weight: float


def _pair_agreement(R: Tensor, pairs: Sequence[ViewPair], tolerance_deg: float) -> Tensor:
    """Weighted agreement ``(…)`` of camera sets ``R (…, V, 3, 3)`` with the pairs' rotations (summed over pairs)."""
    if not pairs:
        return torch.zeros(R.shape[:-3])
    rho = 8.0 * math.sin(math.radians(tolerance_deg) / 2) ** 2  # ‖A − B‖²_F of two rotations that far apart
    Q = torch.stack([p.rotation.float() for p in pairs])
    w = torch.tensor([p.weight for p in pairs])
    i = torch.tensor([p.i for p in pairs])
    j = torch.tensor([p.j for p in pairs])
    rel = R[..., j, :, :] @ R[..., i, :, :].transpose(-1, -2)
    d2 = (rel - Q).pow(2).sum((-1, -2))
    return (w * torch.exp(-d2 / rho)).sum(-1)


def match_views(
    images: Sequence[Any],
    masks: Tensor,
    K: Tensor | None = None,
    min_inliers: int = 15,
    max_features: int = 1000,
    min_size: int = 256,
    workers: int = 0,
) -> list[ViewPair]:
    """Relative rotations of view pairs from SIFT matches inside the masks (OpenCV: ratio test,
    essential matrix by RANSAC with the given K, ``recoverPose``).

    Only pairs with at least ``min_inliers`` inliers are kept; small images are upsampled to
    ``min_size`` first (SIFT finds few features on a 137-pixel render). Few-texture or far-apart
    views simply yield no pair.

    Args:
        images: ``V`` images ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) of the masks' size.
        masks: ``(V, H, W)`` masks (features are taken inside them).
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics (default R2N2's camera).
        workers: threads the pairs are matched on (0: torch's thread count). The essential
            matrices are most of the time (RANSAC runs to its iteration cap where a pair's matches
            are mostly outliers) and OpenCV runs each on one core; its RANSAC draws from its own
            fixed seed, so the pairs are the same on any number of threads.

    Returns:
        :class:`ViewPair` list in ``(i, j)`` order; weight ``min(1, inliers / (3 · min_inliers))``.
    """
    import cv2
    import numpy as np

    masks = torch.as_tensor(masks).float()
    if masks.max() > 1.0:
        masks = masks / 255.0
    v, h, w = masks.shape
    if len(images) != v:
        raise CoherencePoseError(f"{v} masks need {v} images for feature matching, got {len(images)}")
    K = torch.as_tensor(r2n2_intrinsics(w, h) if K is None else K, dtype=torch.float64)
    K = K.expand(v, 3, 3) if K.shape == (3, 3) else K
    up = max(1.0, min_size / max(h, w))
    grey = []
    for img in images:
        g = np.asarray(img)
        if g.ndim == 3:
            g = cv2.cvtColor(np.ascontiguousarray(g[..., :3]), cv2.COLOR_RGB2GRAY)
        if g.shape != (h, w):
            raise CoherencePoseError(f"images must be {w}×{h} like the masks, got {g.shape[1]}×{g.shape[0]}")
        grey.append(g)

    def detect(k: int) -> tuple[np.ndarray, np.ndarray | None]:
        g, mm = grey[k], (masks[k].numpy() >= 0.5).astype(np.uint8) * 255
        if up > 1.0:
            g = cv2.resize(g, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
            mm = cv2.resize(mm, (g.shape[1], g.shape[0]), interpolation=cv2.INTER_NEAREST)
        kp, des = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.01).detectAndCompute(g, mm)
        return np.array([k.pt for k in kp], np.float64).reshape(-1, 2) / up, des

    feats = _run_all(detect, list(range(v)), workers)
    threshold = max(0.75, w / 180.0)

    def match(ij: tuple[int, int]) -> ViewPair | None:
        i, j = ij
        (pi, di), (pj, dj) = feats[i], feats[j]
        if di is None or dj is None or len(di) < min_inliers or len(dj) < min_inliers:
            return None
        good = [m[0] for m in cv2.BFMatcher().knnMatch(di, dj, k=2) if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        if len(good) < min_inliers:
            return None
        a = pi[[m.queryIdx for m in good]]
        b = pj[[m.trainIdx for m in good]]
        # Normalised coordinates: the two views may have different K.
        na = cv2.undistortPoints(a[:, None], K[i].numpy(), None)[:, 0]
        nb = cv2.undistortPoints(b[:, None], K[j].numpy(), None)[:, 0]
        f = float(K[i, 0, 0])
        try:
            E, inl = cv2.findEssentialMat(na, nb, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold / f)
        except cv2.error:  # degenerate sample sets
            return None
        if E is None or E.shape != (3, 3) or not np.isfinite(E).all() or np.abs(E).sum() == 0:
            return None
        n, R, _, _ = cv2.recoverPose(E, na, nb, np.eye(3), mask=inl)
        if n < min_inliers:
            return None
        return ViewPair(i, j, torch.from_numpy(R).float(), int(n), min(1.0, n / (3.0 * min_inliers)))

    jobs = [(i, j) for i in range(v) for j in range(i + 1, v)]
    return [p for p in _run_all(match, jobs, workers) if p is not None]


# --------------------------------------------------------------------------- nearest-pixel coherence (search)


class _State:
    """One camera set with each view's ray points and their misses against every view, updated view by view.

    The score of a subset of views is their mean coherence plus ``feature_weight`` times the
    pairs' agreement (pairs within the subset) over the number of views.
    """

    def __init__(self, views: _Views, params: Tensor, radius: float, depth_samples: int, pairs: Sequence[ViewPair] = (), options: CoherencePoseOptions | None = None):
        options = options or CoherencePoseOptions()
        self.views, self.radius, self.n_depth = views, radius, depth_samples
        self.pairs, self.fw, self.ftol = list(pairs), options.feature_weight, options.feature_tolerance_deg
        self.params = params.clone()
        v = params.shape[0]
        self.R, self.t = pose_from_params(self.params)
        self.points = [self._points(i, self.R[i], self.t[i]) for i in range(v)]
        self.steps = [self._steps(i, self.R[i]) for i in range(v)]
        self.all_views = torch.arange(v)
        # miss[i][j]: (N_i, D) capped miss of view i's ray points against view j's mask (one (V, N_i, D) tensor per i).
        self.miss = [self._against(self.all_views, self.points[i], self.steps[i]) for i in range(v)]

    def _against(self, js: Tensor, points: Tensor, steps: Tensor) -> Tensor:
        """Misses ``(len(js), …, N, D)`` of ``points (…, 3, N, D)`` against the views ``js`` at their current cameras."""
        extra = points.dim() - 3  # batch dimensions of the points
        R = self.R[js].view(len(js), *([1] * extra), 3, 3)
        t = self.t[js].view(len(js), *([1] * extra), 3)
        return _lookup(self.views, js, points, R, t, steps)

    def _points(self, i: int, R: Tensor, t: Tensor) -> Tensor:
        """``(…, 3, N_i, D)``: view ``i``'s ray points (:func:`_ray_points_t`)."""
        n = int(self.views.count[i])
        return _ray_points_t(self.views.dirs[i, :n], R, t, _depths(t[..., 2], self.radius, self.n_depth))

    def _steps(self, i: int, R: Tensor) -> Tensor:
        """``(…, 3, N_i, 1)``: the depth step of view ``i``'s rays, broadcastable to its points."""
        return _ray_steps_t(self.views.dirs[i, : int(self.views.count[i])], R, self.radius, self.n_depth)

    def _others_max(self, i: int, others: Sequence[int]) -> Tensor:
        js = [j for j in others if j != i]
        if not js:
            return torch.zeros_like(self.miss[i][i])
        return self.miss[i][js].amax(0).clamp_min_(0.0)

    def _features(self, R: Tensor, subset: Sequence[int]) -> Tensor:
        inside = set(subset)
        pairs = [p for p in self.pairs if p.i in inside and p.j in inside]
        if not pairs or self.fw <= 0:
            return torch.zeros(R.shape[:-3])
        return self.fw * _pair_agreement(R, pairs, self.ftol) / len(self.params)

    def coherence(self, subset: Sequence[int]) -> Tensor:
        """Coherence ``(len(subset),)`` of the views ``subset`` among themselves."""
        return torch.stack([1.0 - self._others_max(i, subset).amin(-1).mean() for i in subset])

    def score(self, subset: Sequence[int]) -> float:
        """Mean coherence of ``subset`` plus the feature term."""
        return float(self.coherence(subset).mean() + self._features(self.R, subset))

    def scan(self, k: int, cand: Tensor, subset: Sequence[int]) -> Tensor:
        """Scores ``(B,)`` of ``subset ∪ {k}`` with view ``k`` moved to each of ``cand (B, 6)``."""
        views = self.views
        others = [j for j in subset if j != k]
        R, t = pose_from_params(cand)
        b = cand.shape[0]
        n = int(views.count[k])
        pts = self._points(k, R, t)  # (B, 3, N, D)
        steps = self._steps(k, R)
        if others:
            worst = self._against(torch.tensor(others), pts, steps).amax(0).clamp_min_(0.0)
        else:
            worst = torch.zeros(b, n, self.n_depth)
        total = 1.0 - worst.amin(-1).mean(-1)
        # The other views' points against view k's candidates, all in one look-up: only the
        # points not already missing by the cap elsewhere (those cannot become a ray's best).
        bases, flats, pts_k, steps_k = [], [], [], []
        for i in others:
            base = self._others_max(i, [j for j in others if j != i])
            flat = (base < 1.0).flatten().nonzero()[:, 0]
            bases.append(base)
            flats.append(flat)
            pts_k.append(self.points[i].flatten(-2)[:, flat])
            steps_k.append(self.steps[i].expand(3, *base.shape).flatten(-2)[:, flat])
        if others:
            looked = _lookup(views, k, torch.cat(pts_k, 1)[..., None], R, t, torch.cat(steps_k, 1)[..., None])[..., 0]  # (B, ΣP)
            for base, flat, part in zip(bases, flats, looked.split([len(f) for f in flats], -1)):
                full = torch.ones(b, base.numel())
                if len(flat):
                    full[:, flat] = torch.maximum(base.flatten()[flat], part)
                total = total + 1.0 - full.view(b, *base.shape).amin(-1).mean(-1)
        total = total / (len(others) + 1)
        if self.pairs and self.fw > 0:
            Rall = self.R.expand(b, -1, -1, -1).clone()
            Rall[:, k] = R
            total = total + self._features(Rall, list(others) + [k])
        return total

    def set(self, k: int, p: Tensor) -> None:
        """Move view ``k`` to parameters ``p (6,)`` and update its misses."""
        self.params[k] = p
        R, t = pose_from_params(p)
        self.R[k], self.t[k] = R, t
        self.points[k] = self._points(k, R, t)
        self.steps[k] = self._steps(k, R)
        v = self.params.shape[0]
        self.miss[k] = self._against(self.all_views, self.points[k], self.steps[k])
        others = [i for i in range(v) if i != k]
        if others:  # the other views' points against view k, one look-up
            d = self.n_depth
            looked = _lookup(
                self.views, k, torch.cat([self.points[i] for i in others], 1), R, t, torch.cat([self.steps[i].expand(3, -1, d) for i in others], 1)
            )
            for i, part in zip(others, looked.split([self.points[i].shape[1] for i in others], 0)):
                self.miss[i][k] = part


def _candidates(base: Tensor, azimuths: Tensor, elevations: Tensor) -> Tensor:
    """``(A·E, 6)`` copies of ``base (6,)`` at every azimuth × elevation."""
    a, e = torch.meshgrid(azimuths, elevations, indexing="ij")
    c = base.expand(a.numel(), 6).clone()
    c[:, 0], c[:, 1] = a.reshape(-1), e.reshape(-1)
    return c


def _search(state: _State, order: Sequence[int], options: CoherencePoseOptions) -> float:
    """Greedy insertion of the views ``order`` (the others placed already), then coordinate scans of every view.

    Returns the final score (:meth:`_State.score`); ``state`` holds the cameras.
    """
    v = state.params.shape[0]
    az = torch.deg2rad(torch.arange(0.0, 360.0, options.azimuth_step_deg))
    el = torch.deg2rad(torch.tensor(options.elevations(), dtype=torch.float32))
    placed = [i for i in range(v) if i not in order]
    for k in order:
        cand = _candidates(state.params[k], az, el)
        sc = state.scan(k, cand, placed + [k])
        placed.append(k)
        state.set(k, cand[int(sc.argmax())])
    score = state.score(range(v))
    for _ in range(options.passes):
        changed = False
        for k in range(v):
            # view 0 too: turning it is turning all the others together (a move no single other
            # view can make); the gauge is fixed again below
            score, moved = _take_best(state, k, _candidates(state.params[k], az, el), score, 1e-4)
            changed |= moved
        if not changed:
            break
    _regauge(state.params)
    return score


def _regauge(params: Tensor) -> None:
    """Put view 0 back at azimuth 0 (in place): coherence does not change under a common turn about the vertical axis."""
    params[:, 0] = torch.remainder(params[:, 0] - params[0, 0] + math.pi, 2 * math.pi) - math.pi


def _take_best(state: _State, k: int, cand: Tensor, score: float, eps: float) -> tuple[float, bool]:
    """Scan view ``k`` over ``cand`` (the others fixed) and move it to the best candidate if that
    beats ``score`` by more than ``eps``. Returns ``(score, moved)``."""
    sc = state.scan(k, cand, range(state.params.shape[0]))
    best = int(sc.argmax())
    if float(sc[best]) > score + eps:
        state.set(k, cand[best])
        return float(sc[best]), True
    return score, False


def _local_search(state: _State, options: CoherencePoseOptions, free: Tensor, only: set[int] | None = None) -> float:
    """Coordinate pattern search around the current cameras: each view in turn (or each of
    ``only``) tries ± a step in every free parameter (the others fixed), steps halving from
    ``local_steps_deg[0]``.

    Cheap where Adam on the bilinear measure is not (no autograd: one batched scan per view),
    and it optimises the ranking's own measure. Returns the final score.
    """
    v = state.params.shape[0]
    lo, hi = (math.radians(x) for x in options.elevation_range_deg)
    dlo, dhi = (math.log(x) for x in options.distance_range)
    score = state.score(range(v))
    for step_deg in options.local_steps_deg:
        a = math.radians(step_deg)
        deltas = torch.tensor([a, a, a, 0.02 * step_deg, 0.005 * step_deg, 0.005 * step_deg])  # az, el, roll (rad), log d, offsets
        for _ in range(options.passes):
            changed = False
            for k in range(v):
                dims = [d for d in range(6) if free[k, d] > 0]
                if not dims or (only is not None and k not in only):
                    continue
                cand = state.params[k].expand(2 * len(dims), 6).clone()
                for n, d in enumerate(dims):
                    cand[2 * n, d] += deltas[d]
                    cand[2 * n + 1, d] -= deltas[d]
                cand[:, 1] = cand[:, 1].clamp(lo, hi)
                cand[:, 3] = (cand[:, 3] - state.params[0, 3]).clamp(dlo, dhi) + state.params[0, 3]
                cand[:, 4:] = cand[:, 4:].clamp(-0.15, 0.15)
                score, moved = _take_best(state, k, cand, score, 1e-5)
                changed |= moved
            if not changed:
                break
    return score


def _photo_term(photo: Tensor, weight: float) -> Tensor:
    """``weight · photo`` with ``nan`` (the test does not apply) as 0."""
    return weight * torch.nan_to_num(photo, nan=0.0)


def _photo_search(state: _State, scorer: Any, options: CoherencePoseOptions) -> set[int]:
    """Each view in turn over the whole turn (the others fixed): among the azimuths whose score
    is within ``photo_coherence_eps`` of the scan's best, move to the one with the highest
    ``score − photo_weight · photo`` where it beats the current cameras'. Returns the views moved
    (view 0 moved: all, since turning it is turning the others)."""
    v = state.params.shape[0]
    steps = torch.deg2rad(torch.arange(0.0, 360.0, options.photo_azimuth_step_deg))
    lam = options.photo_weight
    current = state.score(range(v)) - float(_photo_term(scorer.score(state.R[None], state.t[None]), lam)[0])
    moved: set[int] = set()
    for _ in range(options.photo_passes):
        changed = False
        for k in range(v):  # view 0 too: turning it is turning the others together; the gauge is fixed again after
            cand = state.params[k].expand(len(steps), 6).clone()
            cand[:, 0] = cand[:, 0] + steps  # steps[0] = 0: the current azimuth
            sc = state.scan(k, cand, range(v))
            near = (sc >= sc.max() - options.photo_coherence_eps).nonzero()[:, 0]
            near = near[sc[near].argsort(descending=True)][: max(1, options.photo_candidates)]
            near = near[near != 0]
            if not len(near):
                continue
            R, t = pose_from_params(cand[near])
            Rall = state.R.expand(len(near), -1, -1, -1).clone()
            tall = state.t.expand(len(near), -1, -1).clone()
            Rall[:, k], tall[:, k] = R, t
            total = sc[near] - _photo_term(scorer.score(Rall, tall), lam)
            best = int(total.argmax())
            if float(total[best]) > current + 1e-4:
                state.set(k, cand[near[best]])
                current = float(total[best])
                moved |= set(range(v)) if k == 0 else {k}
                changed = True
        if not changed:
            break
    _regauge(state.params)
    return moved


# --------------------------------------------------------------------------- bilinear coherence (refinement)


def _soft_coherence(R: Tensor, t: Tensor, views: _Views, radius: float, n_depth: int) -> Tensor:
    """Differentiable coherence ``(B, V)`` of ``B`` camera sets ``R (B, V, 3, 3)``, ``t (B, V, 3)``.

    Bilinear look-ups of the capped distance transforms (1 outside the image and behind the
    camera); a ray's miss is the smallest over its depth samples of the largest over the
    other views.
    """
    b, v = R.shape[:2]
    size = views.size
    dirs, valid = views.dirs, views.valid
    n = dirs.shape[1]
    depths = _depths(t[..., 2], radius, n_depth)  # (B, V, D)
    cam = dirs[None, :, :, None, :] * depths[:, :, None, :, None]  # (B, V, N, D, 3)
    world = (cam - t[:, :, None, None, :]) @ R[:, :, None, :, :]
    pts = world.reshape(b, 1, v * n * n_depth, 3)
    step = _ray_steps(dirs, R, radius, n_depth)[:, :, :, None, :].expand(b, v, n, n_depth, 3).reshape(b, 1, -1, 3)
    xc = pts @ R.transpose(-1, -2) + t[:, :, None, :]  # (B, Vj, P, 3)
    sc = step @ R.transpose(-1, -2)
    z = xc[..., 2:]
    zc = z.clamp_min(1e-3)
    f = views.f[None, :, None, :]
    uv = xc[..., :2] / zc * f + views.c[None, :, None, :]
    slack = 0.5 * ((sc[..., :2] * zc - xc[..., :2] * sc[..., 2:]) / (zc * zc) * f).norm(dim=-1)  # (B, Vj, P)
    coords = torch.where(z > 1e-3, 2.0 * uv / size - 1.0, torch.full_like(uv, 3.0))
    img = (views.dt_img - views.cap).expand(b, -1, -1, -1, -1).reshape(b * v, 1, size, size)  # zero padding → the cap outside
    samp = F.grid_sample(img, coords.reshape(b * v, 1, -1, 2), mode="bilinear", padding_mode="zeros", align_corners=False).view(b, v, -1) + views.cap
    samp = ((samp - slack) / views.cap).clamp(0.0, 1.0).view(b, v, v, n, n_depth)  # [b, j, i, ray, depth]
    eye = torch.eye(v, dtype=torch.bool)[None, :, :, None, None]
    ray = torch.where(eye, torch.zeros_like(samp), samp).amax(1).amin(-1)  # (B, Vi, N)
    return 1.0 - (ray * valid).sum(-1) / valid.sum(-1).clamp_min(1)


def _refine(params: Tensor, views: _Views, radius: float, options: CoherencePoseOptions, free: Tensor, pairs: Sequence[ViewPair] = ()) -> Tensor:
    """Adam on the bilinear coherence (and the pairs' agreement) of ``B`` hypotheses ``params (B, V, 6)``;
    ``free (V, 6)`` marks what moves."""
    lo, hi = (math.radians(x) for x in options.elevation_range_deg)
    dlo, dhi = (math.log(x) for x in options.distance_range)
    base = params.detach().clone()
    delta = torch.zeros_like(base, requires_grad=True)
    opt = Adam([delta], lr=options.refine_lr)
    with torch.enable_grad():
        for _ in range(options.refine_steps):
            R, t = pose_from_params(base + delta * free)
            score = _soft_coherence(R, t, views, radius, options.refine_depth_samples).mean(-1)
            if pairs and options.feature_weight > 0:
                score = score + options.feature_weight * _pair_agreement(R, pairs, options.feature_tolerance_deg) / R.shape[1]
            loss = -score.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():  # stay within the band, the distance range (relative to view 0), small offsets
                p = base + delta * free
                delta[..., 1] = p[..., 1].clamp(lo, hi) - base[..., 1]
                rel = (p[..., 3] - p[:, :1, 3]).clamp(dlo, dhi) + p[:, :1, 3]
                delta[..., 3] = torch.where(free[:, 3] > 0, rel - base[..., 3], delta[..., 3])
                delta[..., 4:] = p[..., 4:].clamp(-0.15, 0.15) - base[..., 4:]
    return (base + delta.detach() * free).detach()


# --------------------------------------------------------------------------- the estimator


def _check_inputs(masks: Tensor, K: Tensor | None, options: CoherencePoseOptions) -> tuple[Tensor, Tensor]:
    if options.refine not in ("local", "adam", "none"):
        raise CoherencePoseError(f"refine must be 'local', 'adam' or 'none', got {options.refine!r}")
    if options.refine_dof not in ("full", "look_at"):
        raise CoherencePoseError(f"refine_dof must be 'full' or 'look_at', got {options.refine_dof!r}")
    if masks.ndim != 3:
        raise CoherencePoseError(f"masks must be (V, H, W), got shape {tuple(masks.shape)}")
    v, h, w = masks.shape
    need = max(2, options.min_views)
    if v < need:
        raise CoherencePoseError(f"silhouette coherence needs at least {need} views, got {v}")
    m = masks.float()
    if m.max() > 1.0:
        m = m / 255.0
    m = (m >= 0.5).float()
    small = [i for i in range(v) if float(_resample(m[i : i + 1], options.test_size).sum()) < 4]
    if small:
        raise CoherencePoseError(f"view(s) {', '.join(map(str, small))} have an empty (or tiny) mask: no silhouette to pose")
    if K is None:
        K = torch.tensor(r2n2_intrinsics(w, h), dtype=torch.float32)
    K = torch.as_tensor(K, dtype=torch.float32)
    if K.shape == (3, 3):
        K = K.expand(v, 3, 3)
    if K.shape != (v, 3, 3):
        raise CoherencePoseError(f"K must be (3, 3) or (V, 3, 3) for {v} views, got {tuple(K.shape)}")
    return m, K.clone()


def _extent(masks: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Per view: the silhouette's height and half-diagonal in normalised image units ``(V,)``."""
    heights, half = [], []
    for i in range(masks.shape[0]):
        ys, xs = torch.nonzero(masks[i] > 0, as_tuple=True)
        hgt = (ys.max() - ys.min() + 1).float() / K[i, 1, 1]
        wid = (xs.max() - xs.min() + 1).float() / K[i, 0, 0]
        heights.append(hgt)
        half.append(0.5 * torch.sqrt(hgt**2 + wid**2))
    return torch.stack(heights), torch.stack(half)


def _initial_params(masks: Tensor, K: Tensor, options: CoherencePoseOptions) -> tuple[Tensor, float]:
    """Start parameters ``(V, 6)``: azimuth 0, the band's middle elevation, distances from the
    silhouettes' heights relative to view 0's (the height of an object seen from one elevation
    changes little with azimuth); and the radius of the object's depth range."""
    v = masks.shape[0]
    heights, half = _extent(masks, K)
    d0 = R2N2_MEAN_DISTANCE
    lo, hi = options.distance_range
    d = (d0 * heights[0] / heights).clamp(lo * d0, hi * d0)
    d[0] = d0
    p = torch.zeros(v, 6)
    p[:, 1] = math.radians(sum(options.elevation_range_deg) / 2)
    p[:, 3] = d.log()
    radius = min(float(options.depth_radius * (half * d).max()), 0.9 * float(d.min()))
    return p, radius


def _hull_points(views: _Views, R: Tensor, t: Tensor, radius: float, n_depth: int, depth_center: Tensor) -> Tensor:
    """World points ``(P, 3)`` of the visual hull: ray points inside (within a pixel of) every view's silhouette."""
    v = R.shape[0]
    pts = []
    for i in range(v):
        n = int(views.count[i])
        p = _ray_points_t(views.dirs[i, :n], R[i], t[i], _depths(depth_center[i], radius, n_depth))  # (3, N, D)
        ok = torch.ones(p.shape[1:], dtype=torch.bool)
        for j in range(v):
            ok &= _lookup(views, j, p, R[j], t[j]) * views.cap <= 1.0
        pts.append(p.permute(1, 2, 0)[ok])
    return torch.cat(pts)


def _box_yaw(pts: Tensor) -> float:
    """The turn about +Y (radians) that puts the smallest horizontal rectangle around the points
    ``(P, 3)`` (their inner 98 % along each axis) on the x and z axes."""
    import cv2

    lo, hi = torch.quantile(pts, 0.01, dim=0), torch.quantile(pts, 0.99, dim=0)
    inner = pts[((pts >= lo) & (pts <= hi)).all(dim=1)]
    if len(inner) < 8:
        return 0.0
    angle = math.radians(cv2.minAreaRect(inner[:, [0, 2]].numpy().astype(np.float32))[2])
    best = (math.inf, 0.0)
    for yaw in (angle, -angle):  # cv2's angle is in image axes; take the turn that makes the box tightest
        q = inner.double() @ _yaw_matrix(yaw).double().T
        area = float((q[:, 0].max() - q[:, 0].min()) * (q[:, 2].max() - q[:, 2].min()))
        if area < best[0] - 1e-12:
            best = (area, yaw)
    return (best[1] + math.pi / 4) % (math.pi / 2) - math.pi / 4  # the smallest such turn: quarter turns fit the same box


def _yaw_matrix(yaw: float) -> Tensor:
    """The rotation about +Y by ``yaw`` (``x' = c·x + s·z``, ``z' = −s·x + c·z``), float32."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)


def _normalise(
    R: Tensor, t: Tensor, views: _Views, radius: float, n_depth: int, diagonal: float, align_yaw: bool = True
) -> tuple[Tensor, Tensor, float, Tensor, float]:
    """Cameras ``(R, t)`` in the normalised frame (turned about +Y so that the hull's horizontal
    bounding rectangle is axis-aligned, hull centred, its box diagonal ``diagonal``), the scale,
    the hull's centre in the search frame and the turn (radians)."""
    if diagonal <= 0:
        return R, t, 1.0, torch.zeros(3), 0.0
    pts = _hull_points(views, R, t, radius, n_depth, t[:, 2])
    if len(pts) < 8:
        return R, t, 1.0, torch.zeros(3), 0.0
    yaw = _box_yaw(pts) if align_yaw else 0.0
    Y = _yaw_matrix(yaw).to(pts.dtype)
    q = pts @ Y.T
    lo, hi = torch.quantile(q, 0.005, dim=0), torch.quantile(q, 0.995, dim=0)
    center_q = 0.5 * (lo + hi)
    s = diagonal / float((hi - lo).norm().clamp_min(1e-6))
    C = -(R.transpose(-1, -2) @ t[..., None])[..., 0]
    C = (C @ Y.T.to(C.dtype) - center_q.to(C.dtype)) * s
    R_n = R @ Y.T.to(R.dtype)
    return R_n, -(R_n @ C[..., None])[..., 0], s, Y.T @ center_q, yaw


def estimate_coherence_poses(
    masks: Tensor,
    K: Tensor | None = None,
    options: CoherencePoseOptions | None = None,
    names: Sequence[str] | None = None,
    pairs: Sequence[ViewPair] | None = None,
    images: Tensor | Sequence[np.ndarray] | None = None,
) -> CoherencePoseResult:
    """Pose every view from the silhouettes alone by maximising their coherence.

    Args:
        masks: ``(V, H, W)`` object masks or alpha (``[0, 1]`` floats, bools, or 0–255), one size.
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics of the masks' pixels; default R2N2's camera
            (Blender's 35 mm lens, the principal point at the centre), the focal the calibrated
            route was trained with.
        options: :class:`CoherencePoseOptions`.
        names: view names for the report.
        pairs: relative rotations from feature matches (:func:`match_views`), an extra term of
            the score where texture allows; None or empty: silhouettes only.
        images: ``(V, H, W, 3)`` colours of the masks' views (uint8 RGB, or floats in [0, 1]):
            their photo-consistency searches and ranks the hypotheses again
            (``options.photo_weight``); None: silhouettes (and pairs) only.

    Returns:
        :class:`CoherencePoseResult`: cameras ``(V,)`` with the given K, per-view coherence, the
        ranked hypotheses and a report.

    Raises:
        CoherencePoseError: fewer than two views, an empty mask, bad shapes.
    """
    with torch.inference_mode(False), torch.no_grad():
        masks = torch.as_tensor(masks).detach().cpu().clone()
        K = None if K is None else torch.as_tensor(K).detach().cpu().clone()
        if images is not None:
            images = torch.as_tensor(np.stack([np.asarray(im) for im in images]) if isinstance(images, (list, tuple)) else images).detach().cpu()
            if images.ndim != 4 or images.shape[-1] != 3 or tuple(images.shape[:3]) != tuple(masks.shape[:3]):
                raise CoherencePoseError(f"images must be (V, H, W, 3) beside masks {tuple(masks.shape)}, got {tuple(images.shape)}")
        return _estimate(masks, K, options or CoherencePoseOptions(), names, list(pairs or []), images)


def _run_all(fn: Callable[[Any], Any], jobs: list[Any], workers: int) -> list[Any]:
    """``[fn(job) for job in jobs]``, on up to ``workers`` threads (0: torch's thread count).

    The searches are many small tensor operations, too small for torch's own threads to pay
    (two threads: the same wall time, twice the CPU); side by side on threads (torch releases
    the GIL inside its operations) they use both cores of a 2-core machine.
    """
    n = min(len(jobs), workers or torch.get_num_threads())
    if n <= 1:
        return [fn(job) for job in jobs]
    from concurrent.futures import ThreadPoolExecutor

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one core per search
    try:
        with ThreadPoolExecutor(max_workers=n) as pool:
            return list(pool.map(fn, jobs))
    finally:
        torch.set_num_threads(threads)


def _distinct(p: Tensor, picked: Sequence[Tensor], min_deg: float = 10.0) -> bool:
    R = pose_from_params(p)[0]
    return all(float(relative_rotation_deg(R, pose_from_params(q)[0]).max()) > min_deg for q in picked)


def _mirror(p: Tensor) -> Tensor:
    """The mirror image of a camera set about view 0's vertical plane: azimuths, rolls and horizontal offsets negated."""
    m = p.clone()
    m[:, 0], m[:, 2], m[:, 4] = -m[:, 0], -m[:, 2], -m[:, 4]
    return m


def _pair_order(v: int, pairs: Sequence[ViewPair]) -> list[int]:
    """Views 1… in breadth-first order from view 0 over the feature pairs (most inliers first), the rest after."""
    order: list[int] = []
    seen = {0}
    frontier = [0]
    ranked = sorted(pairs, key=lambda p: -p.inliers)
    while frontier:
        k = frontier.pop(0)
        for p in ranked:
            other = p.j if p.i == k else p.i if p.j == k else None
            if other is not None and other not in seen:
                seen.add(other)
                order.append(other)
                frontier.append(other)
    return order + [i for i in range(1, v) if i not in seen]


def _estimate(masks: Tensor, K: Tensor | None, options: CoherencePoseOptions, names, pairs: list[ViewPair], images: Tensor | None = None) -> CoherencePoseResult:
    t0 = time.perf_counter()
    masks, K = _check_inputs(masks, K, options)
    v, h, w = masks.shape
    names = list(names) if names is not None else [f"view {i}" for i in range(v)]
    bad = [(p.i, p.j) for p in pairs if not (0 <= p.i < v and 0 <= p.j < v and p.i != p.j)]
    if bad:
        raise CoherencePoseError(f"feature pair(s) {bad[:3]} name views outside 0…{v - 1}")
    views = _prepare(masks, K, options)
    start, radius = _initial_params(masks, K, options)

    def new_state(p: Tensor) -> _State:
        return _State(views, p, radius, options.depth_samples, pairs, options)

    # 1. coarse hypotheses: (start, insertion order, name), searched side by side
    starts: list[tuple[Tensor, list[int], str]] = []
    if options.turntable and v >= 3:
        for sign in (1.0, -1.0):
            p = start.clone()
            p[:, 0] = sign * torch.arange(v, dtype=torch.float32) * (2 * math.pi / v)
            starts.append((p, [], f"turntable{'+' if sign > 0 else '-'}"))
    gen = torch.Generator().manual_seed(options.seed)
    for r in range(max(1, options.restarts)):
        order = _pair_order(v, pairs) if r == 0 else (torch.randperm(v - 1, generator=gen) + 1).tolist()
        starts.append((start, order, f"insertion {r}"))

    def coarse(job: tuple[Tensor, list[int], str]) -> tuple[float, Tensor, str]:
        state = new_state(job[0])
        return _search(state, job[1], options), state.params.clone(), job[2]

    found = _run_all(coarse, starts, options.workers)
    found.sort(key=lambda x: -x[0])

    # 2. refinement of the best distinct hypotheses and of their mirror images
    picked: list[tuple[Tensor, str]] = []
    for _, p, origin in found:
        if _distinct(p, [q for q, _ in picked]):
            picked.append((p, origin))
        if len(picked) >= max(1, options.refine_hypotheses):
            break
    for p, origin in list(picked):
        m = _mirror(p)
        if _distinct(m, [q for q, _ in picked]):
            picked.append((m, f"mirror of {origin}"))
    params = torch.stack([p for p, _ in picked])
    free = torch.ones(v, 6)
    free[0, 3] = 0.0  # the scale's gauge: view 0's distance (its azimuth turns all the others; re-fixed after)
    if options.refine_dof == "look_at":
        free[:, 2] = 0.0
        free[:, 4:] = 0.0
    refine_views = _prepare(masks, K, options, options.refine_ray_size)
    if options.refine == "adam" and options.refine_steps > 0:
        refined = list(_refine(params, refine_views, radius, options, free, pairs))
        for p in refined:
            _regauge(p)
    elif options.refine == "local":

        def local(p: Tensor) -> Tensor:
            st = _State(refine_views, p, radius, options.local_depth_samples, pairs, options)
            _local_search(st, options, free)
            _regauge(st.params)
            return st.params.clone()

        refined = _run_all(local, list(params), options.workers)
    else:
        refined = list(params)

    # 3. rank by score (a refined hypothesis replaces its start only where it scores higher)
    ranked = []
    for b, (p0, origin) in enumerate(picked):
        best_b = None
        for p in [refined[b], p0]:
            st = _State(refine_views, p, radius, options.refine_depth_samples, pairs, options)
            coh, feat = st.coherence(range(v)), float(st._features(st.R, range(v)))
            if best_b is None or float(coh.mean()) + feat > float(best_b[1].mean()) + best_b[3] + 1e-6:
                best_b = (p, coh, origin, feat)
        ranked.append(best_b)
    ranked.sort(key=lambda x: -(float(x[1].mean()) + x[3]))
    photos = [float("nan")] * len(ranked)
    views_moved = 0

    # 3b. with the images: the best hypotheses searched again with their photo-consistency, all ranked by it
    if images is not None and options.photo_weight > 0 and v >= 2:
        from calib.photo_consistency import PhotoConsistencyOptions, PhotoScorer

        def photo_scorer(p: Tensor) -> PhotoScorer:
            """A scorer on a cube around the visual hull of the cameras ``p`` (its box, 25 % margin)."""
            R, t = pose_from_params(p)
            pts = _hull_points(views, R, t, radius, options.depth_samples, t[:, 2])
            if len(pts) >= 8:
                lo, hi = torch.quantile(pts, 0.005, dim=0), torch.quantile(pts, 0.995, dim=0)
                center, extent = 0.5 * (lo + hi), 1.25 * float((hi - lo).max())
            else:
                center, extent = torch.zeros(3), 2.0 * radius
            popt = PhotoConsistencyOptions(resolution=options.photo_resolution, extent=extent, center=tuple(center.tolist()))
            footprint = float(K[:, 0, 0].mean()) * (extent / options.photo_resolution) / float(t[:, 2].mean())
            return PhotoScorer(images, masks, K, footprint_px=footprint, options=popt)

        scorer = photo_scorer(ranked[0][0])  # one grid for all: around the best hypothesis's hull

        def again(job: tuple[Tensor, Tensor, str, float]) -> tuple[Tensor, Tensor, str, float, int, float]:
            st = new_state(job[0])
            moved = _photo_search(st, scorer, options)
            p = st.params.clone()
            if moved and options.refine == "local":  # the moved views refined again (on the search's 15° grid until now)
                st = _State(refine_views, p, radius, options.local_depth_samples, pairs, options)
                _local_search(st, options, free, only=moved)
                _regauge(st.params)
                p = st.params.clone()
            st = _State(refine_views, p, radius, options.refine_depth_samples, pairs, options)
            R, t = pose_from_params(p)
            photo = float(scorer.score(R[None], t[None])[0])
            return p, st.coherence(range(v)), job[2] if not moved else f"{job[2]}, photo-searched", float(st._features(st.R, range(v))), len(moved), photo

        def measured(job: tuple[Tensor, Tensor, str, float]) -> tuple[Tensor, Tensor, str, float, int, float]:
            R, t = pose_from_params(job[0])
            return (*job, 0, float(scorer.score(R[None], t[None])[0]))

        top = max(1, options.photo_hypotheses) if v <= options.photo_search_max_views else 0
        searched = _run_all(lambda j: again(j[1]) if j[0] < top else measured(j[1]), list(enumerate(ranked)), options.workers)
        views_moved = sum(x[4] for x in searched)  # over the hypotheses searched
        ranked, photos = [x[:4] for x in searched], [x[5] for x in searched]
        key = [float(x[1].mean()) + x[3] - float(_photo_term(torch.tensor(ph), options.photo_weight)) for x, ph in zip(ranked, photos)]
        order = sorted(range(len(ranked)), key=lambda i: -key[i])
        ranked, photos = [ranked[i] for i in order], [photos[i] for i in order]

    # 4. every hypothesis in its normalised frame
    out: list[CoherenceHypothesis] = []
    scale, center, turn = 1.0, torch.zeros(3), 0.0
    size = torch.tensor([[w, h]] * v, dtype=torch.float32)
    for k, (p, coh, origin, feat) in enumerate(ranked):
        R, t = pose_from_params(p)
        R_n, t_n, s, c, yaw = _normalise(R, t, refine_views, radius, options.refine_depth_samples, options.hull_diagonal, options.align_yaw)
        if k == 0:
            scale, center, turn = s, c, yaw
        out.append(CoherenceHypothesis(Cameras(K.clone(), R_n, t_n, size.clone()), p, coh, origin, feat, photos[k]))
    best = out[0]
    report = _report(best, out, names, options)
    report.update(
        coarse_scores=[s for s, _, _ in found],
        feature_pairs=[{"views": [p.i, p.j], "inliers": p.inliers} for p in pairs],
        photo={"weight": options.photo_weight if images is not None else 0.0, "views_moved": views_moved, "scores": [None if math.isnan(x) else x for x in photos]},
        frame={"scale": scale, "hull_center_in_search_frame": center.tolist(), "hull_diagonal": options.hull_diagonal, "yaw_deg": math.degrees(turn)},
        seconds=time.perf_counter() - t0,
    )
    return CoherencePoseResult(best.cameras, best.coherence, out, report)


def _report(best: CoherenceHypothesis, hyps: list[CoherenceHypothesis], names: list[str], options: CoherencePoseOptions) -> dict[str, Any]:
    """JSON-serialisable summary: each view's parameters and coherence, the hypotheses, ambiguity."""
    p = best.params
    views = [
        {
            "name": names[i],
            "azimuth": float(torch.rad2deg(p[i, 0]) % 360),
            "elevation": float(torch.rad2deg(p[i, 1])),
            "roll": float(torch.rad2deg(p[i, 2])),
            "distance_to_view0": float((p[i, 3] - p[0, 3]).exp()),
            "coherence": float(best.coherence[i]),
        }
        for i in range(len(names))
    ]
    alternatives = []
    for hyp in hyps[1:]:
        diff = relative_rotation_deg(hyp.cameras.R, best.cameras.R)
        alternatives.append(
            {
                "origin": hyp.origin,
                "score": hyp.score,
                "max_view_rotation_from_best_deg": float(diff.max()),
                "azimuths": [float(torch.rad2deg(a) % 360) for a in hyp.params[:, 0]],
                "equally_good": bool(hyp.score >= best.score - options.ambiguity_eps and float(diff.max()) >= options.ambiguity_min_deg),
            }
        )
    return {
        "method": "coherence",
        "score": best.score,
        "coherence": float(best.coherence.mean()),
        "origin": best.origin,
        "views": views,
        "alternatives": alternatives,
        "ambiguous": any(a["equally_good"] for a in alternatives),
    }


def silhouette_coherence(masks: Tensor, cameras: Cameras, options: CoherencePoseOptions | None = None) -> Tensor:
    """Per-view coherence ``(V,)`` in [0, 1] of any cameras (COLMAP's, the shape prior's, these) against the masks.

    The measure :func:`estimate_coherence_poses` maximises, in any frame and scale: each view's
    rays are sampled over a sphere around the point nearest to all optical axes, its radius from
    the silhouettes' extents at the cameras' distances.

    Args:
        masks: ``(V, H, W)`` masks of the images the cameras refer to (one size).
        cameras: ``(V,)`` cameras.

    Raises:
        CoherencePoseError: bad shapes, fewer than two views, an empty mask.
    """
    from calib.align import optical_axes_center

    options = options or CoherencePoseOptions()
    cams = cameras.to(torch.float32)
    with torch.inference_mode(False), torch.no_grad():
        masks, K = _check_inputs(torch.as_tensor(masks).detach().cpu().clone(), cams.K, options)
        if len(cams) != masks.shape[0]:
            raise CoherencePoseError(f"{masks.shape[0]} masks need {masks.shape[0]} cameras, got {len(cams)}")
        views = _prepare(masks, K, options, options.refine_ray_size)
        center = torch.as_tensor(optical_axes_center(cams.to(torch.float64)), dtype=torch.float32)
        zc = (center @ cams.R.transpose(-1, -2) + cams.t)[:, 2]
        _, half = _extent(masks, K)
        radius = min(float(options.depth_radius * (half * zc.abs()).max()), 0.9 * float(zc.abs().min()))
        v = masks.shape[0]
        out = []
        for i in range(v):
            n = int(views.count[i])
            nd = options.refine_depth_samples
            pts = _ray_points_t(views.dirs[i, :n], cams.R[i], cams.t[i], _depths(zc[i], radius, nd))
            step = _ray_steps_t(views.dirs[i, :n], cams.R[i], radius, nd)
            worst = torch.zeros(n, nd)
            for j in range(v):
                if j != i:
                    worst = torch.maximum(worst, _lookup(views, j, pts, cams.R[j], cams.t[j], step))
            out.append(1.0 - worst.amin(-1).mean())
        return torch.stack(out)


def pose_check(masks: Tensor, cameras: Cameras, pairs: Sequence[ViewPair] | None = None, options: CoherencePoseOptions | None = None) -> dict[str, Any]:
    """How well any cameras explain the images: the measure ``--poses auto`` compares pose sources by.

    Returns ``{"coherence": mean silhouette coherence, "per_view": [...], "features": the
    feature term (the pairs' agreement as in the estimator's score), "score": their sum}``.
    """
    options = options or CoherencePoseOptions()
    coh = silhouette_coherence(masks, cameras, options)
    feat = 0.0
    if pairs and options.feature_weight > 0:
        feat = float(options.feature_weight * _pair_agreement(cameras.R.float(), list(pairs), options.feature_tolerance_deg) / len(cameras))
    return {"coherence": float(coh.mean()), "per_view": [round(float(c), 4) for c in coh], "features": feat, "score": float(coh.mean()) + feat}


# --------------------------------------------------------------------------- alternation with a reconstruction

Reconstructor = Callable[[Cameras], tuple[Tensor, Any]]
"""cameras ``(V,)`` → ``(probabilities (R, R, R) [x, y, z], placement with translate and scale)``."""


def alternate(
    masks: Tensor,
    result: CoherencePoseResult,
    reconstruct: Reconstructor,
    rounds: int = 1,
    weight: float = 0.5,
    options: CoherencePoseOptions | None = None,
) -> CoherencePoseResult:
    """Poses → reconstruct → refine against coherence and the reconstruction's silhouettes → …

    Args:
        masks: ``(V, H, W)`` the masks the result was estimated from.
        result: :func:`estimate_coherence_poses`'s result (normalised frame).
        reconstruct: a :data:`Reconstructor`, e.g. the calibrated route from the same views
            (``p2v.pose_prior`` builds one; calib never imports a network).
        rounds: reconstructions made.
        weight: weight of the fit to the reconstruction against coherence.
        options: the refinement's resolutions and steps.

    Returns:
        A result with refined cameras (view 0 fixed) where the coherence did not drop by more
        than ``options.ambiguity_eps``, else ``result`` itself; ``report["alternation"]`` says which.
    """
    options = options or CoherencePoseOptions()
    with torch.inference_mode(False), torch.no_grad():
        m, K = _check_inputs(torch.as_tensor(masks).detach().cpu().clone(), result.cameras.K, options)
        views = _prepare(m, K, options, options.refine_ray_size)
        cams = result.cameras.to(torch.float32)
        for _ in range(max(0, rounds)):
            prob, placement = reconstruct(cams)
            cams = _refine_with_shape(views, cams, torch.as_tensor(prob).detach().cpu().float(), placement, weight, options)
        coh = silhouette_coherence(m, cams, options)
        info = {"rounds": rounds, "weight": weight, "score_before": result.score, "score_after": float(coh.mean())}
        if float(coh.mean()) < result.score - options.ambiguity_eps:
            return CoherencePoseResult(result.cameras, result.coherence, result.hypotheses, {**result.report, "alternation": {**info, "kept": False}})
        return CoherencePoseResult(cams, coh, result.hypotheses, {**result.report, "alternation": {**info, "kept": True}})


def _so3_exp(w: Tensor) -> Tensor:
    """Rotation matrices ``(…, 3, 3)`` of axis-angle vectors ``w (…, 3)`` (Rodrigues; first order near 0)."""
    theta = w.norm(dim=-1, keepdim=True).unsqueeze(-1)
    zero = torch.zeros_like(w[..., 0])
    Kx = torch.stack(
        [torch.stack([zero, -w[..., 2], w[..., 1]], -1), torch.stack([w[..., 2], zero, -w[..., 0]], -1), torch.stack([-w[..., 1], w[..., 0], zero], -1)], -2
    )
    small = theta < 1e-6
    a = torch.where(small, torch.ones_like(theta), torch.sin(theta) / theta.clamp_min(1e-6))
    b = torch.where(small, torch.full_like(theta, 0.5), (1 - torch.cos(theta)) / theta.clamp_min(1e-6) ** 2)
    return torch.eye(3).expand_as(Kx) + a * Kx + b * (Kx @ Kx)


def _refine_with_shape(views: _Views, cams: Cameras, prob: Tensor, placement: Any, weight: float, options: CoherencePoseOptions) -> Cameras:
    """Adam on small rotations and translations of views 1… against coherence plus the reconstruction's fit.

    The fit of a view is the fraction of its foreground rays that pass through occupied space
    (the reconstruction's silhouette covers the mask) times the mean capped miss of the
    occupied voxels (it stays inside the mask).
    """
    v = len(cams)
    res = prob.shape[0]
    lo = torch.tensor(placement.translate, dtype=torch.float32)
    side = float(placement.scale)
    occ = (prob >= 0.3).nonzero().float()
    vox = lo + (occ + 0.5) * (side / res)
    vol = prob.permute(2, 1, 0)[None, None]  # grid_sample's (D, H, W) = (z, y, x)
    R0, t0 = cams.R.clone(), cams.t.clone()
    radius = 0.6 * side * math.sqrt(3.0)
    rot = torch.zeros(v, 3, requires_grad=True)
    trans = torch.zeros(v, 3, requires_grad=True)
    opt = Adam([rot, trans], lr=options.refine_lr)
    free = torch.ones(v, 1)
    free[0] = 0.0
    n_depth = options.refine_depth_samples
    size = views.size

    def cameras_now() -> tuple[Tensor, Tensor]:
        return _so3_exp(rot * free) @ R0, t0 + trans * free * t0[:, 2:3]

    with torch.enable_grad():
        for _ in range(options.refine_steps):
            R, t = cameras_now()
            coh = _soft_coherence(R[None], t[None], views, radius, n_depth)[0]
            cam = views.dirs[:, :, None, :] * _depths(t[:, 2], radius, n_depth)[:, None, :, None]
            world = (cam - t[:, None, None, :]) @ R[:, None, :, :]
            g = (world - lo) / side * 2.0 - 1.0
            occ_ray = F.grid_sample(vol, g.reshape(1, 1, 1, -1, 3), mode="bilinear", padding_mode="zeros", align_corners=False).view(world.shape[:3])
            recall = (occ_ray.amax(-1) * views.valid).sum(-1) / views.valid.sum(-1).clamp_min(1)
            if len(vox):
                xc = vox @ R.transpose(-1, -2) + t[:, None, :]
                uv = xc[..., :2] / xc[..., 2:].clamp_min(1e-3) * views.f[:, None, :] + views.c[:, None, :]
                miss = F.grid_sample(views.dt_img - views.cap, (2.0 * uv / size - 1.0)[:, None], mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0, 0] + views.cap
                fit = recall * (1.0 - (miss / views.cap).clamp(0.0, 1.0).mean(-1))
            else:
                fit = recall
            loss = -((1 - weight) * coh + weight * fit).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    R, t = cameras_now()
    return Cameras(cams.K.clone(), R.detach(), t.detach(), cams.size.clone())
