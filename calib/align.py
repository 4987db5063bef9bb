"""Frames of reference for estimated poses.

Structure from motion recovers cameras only up to a similarity ``X' = s·R·X + t`` (scale,
rotation, translation; never a mirror image, because the images fix the handedness). Two
ways to pin it down:

1. With reference poses (evaluation): :func:`align_cameras` fits the similarity between
   camera centres (:func:`umeyama`) and reports per-view rotation and centre errors.
2. Without any (real use): :func:`normalize_frame` puts the cameras into the frame the
   networks were trained in (R2N2's: object at the origin, +Y up, cameras ~1.4 away).

All functions work in float64 internally and return cameras in the input's dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from calib.cameras import Cameras

# R2N2's mean camera distance: 1.75 × E[U(0.65, 0.95)] = 1.75 × 0.8 (FACTS §1).
R2N2_MEAN_DISTANCE = 1.75 * 0.8


def _np(x) -> np.ndarray:
    return x.detach().cpu().double().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)


@dataclass
class Sim3:
    """A similarity transform ``X' = s · R · X + t`` (``s > 0``, ``R`` a proper rotation).

    Attributes:
        s: scale; R: ``(3, 3)`` rotation; t: ``(3,)`` translation (numpy float64).
    """

    s: float
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        self.s = float(self.s)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @staticmethod
    def identity() -> Sim3:
        return Sim3(1.0, np.eye(3), np.zeros(3))

    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous matrix ``[[s·R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.s * self.R
        m[:3, 3] = self.t
        return m

    @staticmethod
    def from_matrix(m: np.ndarray) -> Sim3:
        """Inverse of :meth:`matrix` (the scale is the cube root of the determinant)."""
        m = np.asarray(m, dtype=np.float64)
        s = float(np.cbrt(np.linalg.det(m[:3, :3])))
        return Sim3(s, m[:3, :3] / s, m[:3, 3])

    def inverse(self) -> Sim3:
        """``X = (1/s) · Rᵀ · (X' − t)``."""
        return Sim3(1.0 / self.s, self.R.T, -(self.R.T @ self.t) / self.s)

    def __matmul__(self, other: Sim3) -> Sim3:
        """Composition: ``(a @ b)(X) = a(b(X))``."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * self.R @ other.t + self.t)

    def apply_points(self, points):
        """Transform points ``(..., 3)`` (numpy or torch; the result has the input's type)."""
        if isinstance(points, torch.Tensor):
            R = torch.as_tensor(self.R, dtype=points.dtype, device=points.device)
            t = torch.as_tensor(self.t, dtype=points.dtype, device=points.device)
            return self.s * points @ R.T + t
        return self.s * np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def apply_cameras(self, cameras: Cameras) -> Cameras:
        """The same cameras expressed in the transformed world.

        With ``X' = s R X + t`` and ``x_cam = R_c X + t_c``, the new world→camera is
        ``R_c' = R_c Rᵀ``, ``t_c' = s t_c − R_c' t`` (the camera frame is scaled by ``s`` too,
        so depths scale with the world and pixels are unchanged); centres map as points.
        """
        dtype, device = cameras.R.dtype, cameras.R.device
        R = torch.as_tensor(self.R, dtype=torch.float64, device=device)
        t = torch.as_tensor(self.t, dtype=torch.float64, device=device)
        Rc = cameras.R.double() @ R.T
        tc = self.s * cameras.t.double() - (Rc @ t.unsqueeze(-1)).squeeze(-1)
        return Cameras(cameras.K, Rc.to(dtype), tc.to(dtype), cameras.size)

    def to_dict(self) -> dict:
        return {"s": self.s, "R": self.R.tolist(), "t": self.t.tolist()}


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s · R · src + t`` (Umeyama 1991).

    Args:
        src, dst: corresponding points ``(N, 3)`` (numpy or torch), ``N >= 3`` and not all
            on one line (otherwise the rotation about that line is undetermined).
        with_scale: fit ``s``; if False, ``s = 1`` (rigid fit).

    Returns:
        ``(s, R (3, 3), t (3,))`` with ``R`` a proper rotation (no reflection).
    """
    src, dst = _np(src), _np(dst)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: src and dst must both be (N, 3), got {src.shape}, {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"umeyama: needs at least 3 point pairs, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / n
    cov = xd.T @ xs / n
    U, S, Vt = np.linalg.svd(cov)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; the rotation is undetermined")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0  # the nearest rotation, not a reflection
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def optical_axes_center(cameras: Cameras) -> np.ndarray:
    """The point closest (least squares) to all optical axes ``(3,)``: what the cameras look at.

    Minimises ``Σ_i |(I − f_i f_iᵀ)(X − C_i)|²`` for centres ``C_i`` and viewing directions
    ``f_i`` (row 2 of R). Falls back to the centroid of the centres if the axes are (nearly)
    parallel, when that point is undetermined.
    """
    R, C = _np(cameras.R).reshape(-1, 3, 3), _np(cameras.centers).reshape(-1, 3)
    f = R[:, 2, :]
    P = np.eye(3)[None] - f[:, :, None] * f[:, None, :]
    A, b = P.sum(0), (P @ C[:, :, None]).sum(0)[:, 0]
    w = np.linalg.eigvalsh(A)
    if w[0] < 1e-6 * len(C):
        return C.mean(0)
    return np.linalg.solve(A, b)


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of ``Ra Rbᵀ`` in degrees for stacks ``(N, 3, 3)``.

    ``atan2(sin, cos)`` from the skew part and the trace, accurate for tiny angles where
    ``arccos((tr − 1)/2)`` loses half the digits.
    """
    M = Ra @ np.swapaxes(Rb, -1, -2)
    sin = 0.5 * np.linalg.norm(np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1), axis=-1)
    cos = 0.5 * (np.trace(M, axis1=1, axis2=2) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def first_view_gauge(est: Cameras, ref: Cameras, look_at=None) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, M, L)`` with ``X_ref = s · M · (X_est − L)``: the similarity fixed by the first view's
    reference camera alone (an evaluation's gauge for poses measured relative to the first view).

    ``M = R0_refᵀ R0_est``; ``look_at`` (default the origin) is the point the estimate's cameras
    look at, in its frame, sent to the reference frame's origin, which the reference cameras
    look at (R2N2's do), so camera 0 lands on camera 0; the scale is camera 0's distance to
    that point. No search against the reference shape or the other cameras.
    """
    L = np.zeros(3) if look_at is None else _np(look_at).reshape(3)
    M = _np(ref.R[0]).T @ _np(est.R[0])
    s = float(np.linalg.norm(_np(ref.centers[0])) / max(np.linalg.norm(_np(est.centers[0]) - L), 1e-9))
    return s, M, L


def gauge_ref_to_est(s: float, M: np.ndarray, L: np.ndarray) -> np.ndarray:
    """The 4×4 similarity taking reference-frame points into the estimate's frame (the inverse of :func:`first_view_gauge`'s)."""
    T = np.eye(4)
    T[:3, :3] = M.T / s
    T[:3, 3] = L
    return T


def align_cameras(est: Cameras, ref: Cameras, with_scale: bool = True) -> tuple[Cameras, Sim3, dict]:
    """Align estimated cameras to reference ones (same order) and measure the residual error.

    The similarity is fitted to the camera centres by :func:`umeyama` (``N >= 3``).

    Args:
        est, ref: ``(N,)`` cameras of the same images.

    Returns:
        ``(aligned, sim, errors)``: ``est`` mapped into the reference world, the similarity
        ``sim`` (est world → ref world), and ``errors`` with per-view lists
        ``rotation_deg`` (angle between aligned and reference rotations), ``center_pct``
        (centre distance as % of that view's reference distance to the point the reference
        cameras look at, :func:`optical_axes_center`), ``focal_pct`` (|fx − fx_ref|/fx_ref in
        %), and their ``median_…``, ``p95_…``, ``max_…`` summaries.
    """
    if len(est) != len(ref):
        raise ValueError(f"align_cameras: {len(est)} estimated vs {len(ref)} reference cameras")
    s, R, t = umeyama(est.centers, ref.centers, with_scale)
    sim = Sim3(s, R, t)
    aligned = sim.apply_cameras(est)
    rot = _rotation_angle_deg(_np(aligned.R), _np(ref.R))
    C_ref = _np(ref.centers)
    dist = np.linalg.norm(C_ref - optical_axes_center(ref), axis=1)
    cen = 100.0 * np.linalg.norm(_np(aligned.centers) - C_ref, axis=1) / np.maximum(dist, 1e-12)
    foc = 100.0 * np.abs(_np(est.K)[:, 0, 0] - _np(ref.K)[:, 0, 0]) / _np(ref.K)[:, 0, 0]
    errors: dict = {"scale": s}
    for key, v in (("rotation_deg", rot), ("center_pct", cen), ("focal_pct", foc)):
        errors[key] = v.tolist()
        errors[f"median_{key}"] = float(np.median(v))
        errors[f"p95_{key}"] = float(np.percentile(v, 95))
        errors[f"max_{key}"] = float(v.max())
    return aligned, sim, errors


def estimate_up(cameras: Cameras) -> np.ndarray:
    """World up direction ``(3,)`` (unit) estimated from roll-free cameras.

    A camera without roll has its right axis (row 0 of R) perpendicular to the world's up,
    so up is the direction most perpendicular to all right axes (smallest eigenvector of
    ``Σ r rᵀ``); its sign is that of the mean camera up vector ``−(row 1 of R)``. With one
    camera or right axes that are (nearly) parallel, the eigenvector is undetermined and the
    mean camera up vector itself is returned. For R2N2-style views (no roll, elevation
    25–30°) the mean up vector alone is tilted towards the cameras' mean viewing direction
    unless the azimuths cover the circle evenly; the eigenvector is exact.
    """
    R = _np(cameras.R).reshape(-1, 3, 3)
    mean_up = -R[:, 1, :].mean(0)
    mean_up /= max(np.linalg.norm(mean_up), 1e-12)
    right = R[:, 0, :]
    w, V = np.linalg.eigh(right.T @ right)
    if len(R) < 2 or w[1] < 1e-3 * len(R):
        return mean_up
    up = V[:, 0]
    return up if up @ mean_up >= 0 else -up


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-12:  # opposite: rotate 180° about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def normalize_frame(cameras: Cameras, points=None, target_distance: float = R2N2_MEAN_DISTANCE, center: str = "axes") -> tuple[Cameras, Sim3]:
    """Put cameras known only up to a similarity into the training frame, without a reference.

    The frame the networks were trained in (R2N2, docs/conventions.md) has the object at the
    origin, +Y up, and cameras at a mean distance of ``1.75 × 0.8 = 1.4``. This function
    estimates the similarity that brings ``cameras`` there:

    * rotation: the smallest rotation taking the estimated world up (:func:`estimate_up`,
      from the roll-free cameras' right axes, sign from their mean up vector ``−R[1]``) to +Y;
    * centre: ``center="axes"``: the point closest to all optical axes
      (:func:`optical_axes_center`), i.e. what the cameras look at, which is the object
      centre for R2N2-style captures; ``center="points"``: the middle of the robust
      bounding box (2nd–98th percentiles, in the up-aligned frame) of the sparse ``points
      (P, 3)``, which must then be given;
    * scale: the mean camera distance to that centre becomes ``target_distance``.

    What is left undetermined: **yaw**, a rotation about the up axis (nothing in the images
    says where azimuth 0 is; the result keeps the input's yaw), so the calibrated route is
    trained with random yaw. There is **no mirror ambiguity**: SfM reconstructions and this
    transform are proper (det R = +1, s > 0). Errors in the up estimate (cameras with roll)
    and in the centre (an object off the optical axes) remain; scale matches the training
    distribution only on average.

    Returns:
        ``(normalized cameras, sim)`` with ``sim`` mapping the input world to the new one
        (apply it to the sparse points with ``sim.apply_points``).
    """
    up = estimate_up(cameras)
    R = _rotation_between(up, np.array([0.0, 1.0, 0.0]))
    if center == "axes":
        c = optical_axes_center(cameras)
    elif center == "points":
        if points is None or len(points) == 0:
            raise ValueError("normalize_frame(center='points') needs sparse points")
        p = _np(points).reshape(-1, 3) @ R.T
        lo, hi = np.percentile(p, 2, axis=0), np.percentile(p, 98, axis=0)
        c = R.T @ ((lo + hi) / 2.0)
    else:
        raise ValueError(f"normalize_frame: center must be 'axes' or 'points', got {center!r}")
    mean_dist = float(np.linalg.norm(_np(cameras.centers).reshape(-1, 3) - c, axis=1).mean())
    if mean_dist < 1e-12:
        raise ValueError("normalize_frame: the cameras sit on their common centre")
    s = target_distance / mean_dist
    sim = Sim3(s, R, -s * R @ c)
    return sim.apply_cameras(cameras), sim
