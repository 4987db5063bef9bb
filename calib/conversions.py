"""Every pose source into :class:`calib.Cameras` and back (docs/conventions.md, "Cameras").

Sources and their conventions:

* **R2N2 metadata** (``rendering_metadata.txt`` lines ``az el in_plane ratio fov``):
  :func:`calib.cameras.r2n2_cameras` reads them; :func:`cameras_to_r2n2_metadata` inverts it
  for look-at cameras.
* **COLMAP** models: a ``pycolmap.Reconstruction`` (:func:`cameras_from_reconstruction`) or a
  model folder with ``cameras/images/points3D`` as ``.txt`` or ``.bin``
  (:func:`read_colmap_model`, validated line by line; :func:`write_colmap_text`). COLMAP is
  world→camera with OpenCV axes and corner-origin pixels, exactly the project's convention;
  its text files store quaternions as ``w, x, y, z``.
* **NeRF / instant-ngp / nerfstudio** ``transforms.json``: camera→world 4×4 matrices in
  OpenGL axes (+X right, +Y up, +Z backward), intrinsics from ``camera_angle_x`` or
  ``fl_x, fl_y, cx, cy`` (:func:`read_nerf_transforms`, :func:`cameras_to_nerf_transforms`).
* **The project's cameras.json**: ``{"cameras": [{"image", "K", "R", "t", "width",
  "height"}, ...]}`` in the project's convention (:func:`read_cameras_json`,
  :func:`write_cameras_json`).

Every reader validates what it reads (finite numbers, rotations that are rotations, positive
focal lengths, consistent references) and raises :class:`p2v.errors.P2VError` naming the file
and the entry. Lens distortion (COLMAP's SIMPLE_RADIAL ``k``, nerfstudio's ``k1``…) has no
place in the pinhole :class:`Cameras`; readers drop it (COLMAP readers keep it in
:attr:`ColmapModel.params` for callers that undistort).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calib.cameras import R2N2_DISTANCE_SCALE, Cameras, look_at, r2n2_intrinsics
from p2v.errors import P2VError
from p2v.io import write_json, write_text

# Tolerances for validating what files contain: text formats round values, so a rotation is
# accepted when RᵀR is within 1e-3 of the identity (and re-orthonormalised), a quaternion
# when its norm is within 1e-3 of 1 (and normalised).
ROTATION_ATOL = 1e-3
QUATERNION_ATOL = 1e-3

# (name, number of parameters, index of fx, fy, cx, cy in the parameter list) for the COLMAP
# camera models that are a pinhole plus (optional) distortion. Ids are COLMAP's
# (CameraModelId); fisheye and other non-pinhole models are refused by name.
_COLMAP_PINHOLE_MODELS: dict[int, tuple[str, int, tuple[int, int, int, int]]] = {
    0: ("SIMPLE_PINHOLE", 3, (0, 0, 1, 2)),
    1: ("PINHOLE", 4, (0, 1, 2, 3)),
    2: ("SIMPLE_RADIAL", 4, (0, 0, 1, 2)),
    3: ("RADIAL", 5, (0, 0, 1, 2)),
    4: ("OPENCV", 8, (0, 1, 2, 3)),
    6: ("FULL_OPENCV", 12, (0, 1, 2, 3)),
}
_COLMAP_OTHER_MODELS = {
    5: "OPENCV_FISHEYE", 7: "FOV", 8: "SIMPLE_RADIAL_FISHEYE", 9: "RADIAL_FISHEYE", 10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE", 12: "SIMPLE_DIVISION", 13: "DIVISION", 14: "SIMPLE_FISHEYE", 15: "FISHEYE",
    16: "EUCM", 17: "EQUIRECTANGULAR",
}
_COLMAP_MODEL_IDS = {name: i for i, (name, _, _) in _COLMAP_PINHOLE_MODELS.items()} | {n: i for i, n in _COLMAP_OTHER_MODELS.items()}

# OpenGL camera axes (+Y up, +Z backward) ↔ OpenCV axes (+Y down, +Z forward): flip Y and Z.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------------------
# Validation and small rotation helpers


def check_camera(K: np.ndarray, R: np.ndarray, t: np.ndarray, size: Sequence[float], where: str, path: str | os.PathLike | None = None) -> np.ndarray:
    """Validate one camera read from a file; return R re-orthonormalised (nearest rotation).

    Raises :class:`P2VError` ``"<path>: <where>: <problem>"`` for wrong shapes, non-finite
    numbers, a K that is not upper-triangular with ``K[2] = (0, 0, 1)``, non-positive focal
    lengths or image size, or an R that is not a proper rotation.
    """
    K, R, t = np.asarray(K, dtype=np.float64), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    for name, arr, shape in (("K", K, (3, 3)), ("R", R, (3, 3)), ("t", t, (3,)), ("size", size, (2,))):
        if arr.shape != shape:
            raise P2VError(f"{where}: {name} must have shape {shape}, got {arr.shape}", path)
        if not np.all(np.isfinite(arr)):
            raise P2VError(f"{where}: {name} contains NaN or infinity", path)
    if np.any(size <= 0):
        raise P2VError(f"{where}: image size must be positive, got {size.tolist()}", path)
    if abs(K[1, 0]) > 1e-9 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9:
        raise P2VError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}", path)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise P2VError(f"{where}: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", path)
    return check_rotation(R, where, path)


def check_rotation(R: np.ndarray, where: str, path: str | os.PathLike | None = None) -> np.ndarray:
    """Check that ``R (3, 3)`` is a rotation (orthonormal, det +1); return the nearest exact one."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise P2VError(f"{where}: R must be a finite 3×3 matrix", path)
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_ATOL:
        raise P2VError(f"{where}: R is not a rotation (max |RᵀR − I| = {err:.3g})", path)
    if np.linalg.det(R) < 0:
        raise P2VError(f"{where}: R is a reflection (det = {np.linalg.det(R):.3g}), not a rotation", path)
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (COLMAP text order) → rotation matrix ``(3, 3)``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` → unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Shepperd's method: divide by the largest of the four diagonal combinations so the result
    stays accurate for rotations near 180°.
    """
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    cands = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-300))
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 1e-300))
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 1e-300))
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 1e-300))
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _to_cameras(Ks: list, Rs: list, ts: list, sizes: list, dtype: torch.dtype) -> Cameras:
    if not Ks:
        return Cameras(torch.zeros(0, 3, 3, dtype=dtype), torch.zeros(0, 3, 3, dtype=dtype), torch.zeros(0, 3, dtype=dtype), torch.zeros(0, 2, dtype=dtype))
    return Cameras(
        torch.tensor(np.stack(Ks), dtype=dtype), torch.tensor(np.stack(Rs), dtype=dtype),
        torch.tensor(np.stack(ts), dtype=dtype), torch.tensor(np.stack(sizes), dtype=dtype),
    )


def _flat(cameras: Cameras) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(V, 3, 3), (V, 3, 3), (V, 3), (V, 2)`` float64 arrays of a 1-D batch of cameras."""
    if cameras.K.dim() != 3:
        raise ValueError(f"expected a 1-D batch of cameras (V, 3, 3), got K of shape {tuple(cameras.K.shape)}")
    f = lambda x: x.detach().cpu().double().numpy()
    return f(cameras.K), f(cameras.R), f(cameras.t), f(cameras.size)


def _check_names(names: Sequence[str], n: int) -> list[str]:
    names = [str(x) for x in names]
    if len(names) != n:
        raise ValueError(f"got {len(names)} image names for {n} cameras")
    return names


# --------------------------------------------------------------------------------------
# R2N2 metadata


def cameras_to_r2n2_metadata(cameras: Cameras, fov_deg: float = 25.0, check_intrinsics: bool = True, atol: float = 1e-3) -> np.ndarray:
    """Invert :func:`calib.cameras.r2n2_cameras`: look-at cameras → metadata rows ``(V, 5)``.

    Each row is ``azimuth elevation in_plane distance_ratio fov`` (degrees, degrees, degrees,
    ratio, degrees), azimuth in ``[0, 360)``. The camera must look at the origin (its optical
    axis through ``(0, 0, 0)`` within ``atol``) with world +Y up up to an in-plane roll, and,
    with ``check_intrinsics``, have R2N2's K (Blender's 35 mm lens: ``f = 2.1875·W/2`` at the
    image centre), since metadata lines cannot carry other intrinsics. ``fov`` is written as
    ``fov_deg`` (R2N2 writes 25; its renderer ignored it).

    Raises :class:`P2VError` naming the camera that is not an R2N2 camera.
    """
    Ks, Rs, ts, sizes = _flat(cameras)
    rows = []
    for i, (K, R, t, size) in enumerate(zip(Ks, Rs, ts, sizes)):
        C = -R.T @ t
        d = float(np.linalg.norm(C))
        if d < 1e-9:
            raise P2VError(f"camera {i}: centre at the origin has no azimuth/elevation")
        if float(R[2] @ (-C / d)) < 1.0 - atol:
            raise P2VError(f"camera {i}: does not look at the origin (optical axis misses it by {math.degrees(math.acos(np.clip(R[2] @ (-C / d), -1, 1))):.3g}°)")
        try:
            R0, _ = look_at(C)
        except ValueError:
            raise P2VError(f"camera {i}: looks straight along ±Y; azimuth is undefined") from None
        roll = R @ R0.T  # R = roll · R0 (calib.cameras.r2n2_camera)
        if check_intrinsics:
            K_r2n2 = r2n2_intrinsics(round(size[0]), round(size[1]))
            if np.abs(K - K_r2n2).max() > atol * max(1.0, K_r2n2[0, 0]):
                raise P2VError(f"camera {i}: intrinsics {K.round(3).tolist()} are not R2N2's ({K_r2n2.round(3).tolist()}); metadata lines cannot store them")
        az = math.degrees(math.atan2(C[2], C[0])) % 360.0
        el = math.degrees(math.asin(np.clip(C[1] / d, -1.0, 1.0)))
        in_plane = math.degrees(math.atan2(roll[1, 0], roll[0, 0]))
        rows.append([az, el, in_plane, d / R2N2_DISTANCE_SCALE, fov_deg])
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


def format_r2n2_metadata(rows: np.ndarray) -> str:
    """Rows ``(V, 5)`` → the text of a ``rendering_metadata.txt`` (one line per view)."""
    return "".join(" ".join(f"{v:.9g}" for v in r) + "\n" for r in np.asarray(rows, dtype=np.float64))


# --------------------------------------------------------------------------------------
# The project's cameras.json


def cameras_to_json_dict(cameras: Cameras, names: Sequence[str]) -> dict[str, Any]:
    """Cameras ``(V,)`` and their image names → the project's ``{"cameras": [...]}`` dict."""
    Ks, Rs, ts, sizes = _flat(cameras)
    names = _check_names(names, len(Ks))
    out = []
    for name, K, R, t, size in zip(names, Ks, Rs, ts, sizes):
        out.append({"image": name, "K": K.tolist(), "R": R.tolist(), "t": t.tolist(), "width": round(size[0]), "height": round(size[1])})
    return {"cameras": out}


def cameras_from_json_dict(obj: Any, path: str | os.PathLike | None = None, dtype: torch.dtype = torch.float32) -> tuple[Cameras, list[str]]:
    """Parse and validate the project's cameras dict → ``(Cameras (V,), image names)``.

    Raises :class:`P2VError` naming ``path`` and the entry (``cameras[i] ('name.png')``) for
    a missing key, a wrong shape, NaN/inf, a non-rotation R, a non-positive focal length or
    a duplicate image name.
    """
    if not isinstance(obj, dict) or not isinstance(obj.get("cameras"), list):
        raise P2VError('expected a JSON object {"cameras": [...]}', path)
    Ks, Rs, ts, sizes, names = [], [], [], [], []
    for i, entry in enumerate(obj["cameras"]):
        if not isinstance(entry, dict):
            raise P2VError(f"cameras[{i}]: expected an object with image, K, R, t, width, height", path)
        where = f"cameras[{i}] ({entry.get('image', '?')!r})"
        missing = [k for k in ("image", "K", "R", "t", "width", "height") if k not in entry]
        if missing:
            raise P2VError(f"{where}: missing {', '.join(missing)}", path)
        try:
            K, R, t = (np.array(entry[k], dtype=np.float64) for k in ("K", "R", "t"))
            size = np.array([entry["width"], entry["height"]], dtype=np.float64)
        except (TypeError, ValueError):
            raise P2VError(f"{where}: K, R, t, width and height must be numbers (K, R 3×3 lists, t a list of 3)", path) from None
        R = check_camera(K, R, t, size, where, path)
        if str(entry["image"]) in names:
            raise P2VError(f"{where}: image name appears twice", path)
        Ks.append(K), Rs.append(R), ts.append(t), sizes.append(size), names.append(str(entry["image"]))
    return _to_cameras(Ks, Rs, ts, sizes, dtype), names


def read_cameras_json(path: str | os.PathLike, dtype: torch.dtype = torch.float32) -> tuple[Cameras, list[str]]:
    """Read the project's ``cameras.json`` → ``(Cameras (V,), image names)`` (validated)."""
    return cameras_from_json_dict(_load_json(path), path, dtype)


def write_cameras_json(path: str | os.PathLike, cameras: Cameras, names: Sequence[str]) -> None:
    """Write the project's ``cameras.json`` atomically."""
    write_json(path, cameras_to_json_dict(cameras, names))


def _load_json(path: str | os.PathLike) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise P2VError("file not found", path) from None
    except json.JSONDecodeError as e:
        raise P2VError(f"not valid JSON ({e.msg} at line {e.lineno})", path) from None
    except OSError as e:
        raise P2VError(f"cannot read ({e.strerror})", path) from None


# --------------------------------------------------------------------------------------
# NeRF transforms.json (camera→world, OpenGL axes)


def _image_size(base_dir: Path | None, file_path: str) -> tuple[int, int] | None:
    """Width and height from an image's header, trying the NeRF-synthetic habit of no suffix."""
    if base_dir is None:
        return None
    from PIL import Image

    p = base_dir / file_path
    for cand in (p, p.with_name(p.name + ".png"), p.with_name(p.name + ".jpg")):
        if cand.is_file():
            try:
                with Image.open(cand) as im:
                    return im.size
            except OSError:
                return None
    return None


def cameras_from_nerf_transforms(obj: Any, path: str | os.PathLike | None = None, base_dir: str | os.PathLike | None = None, dtype: torch.dtype = torch.float32) -> tuple[Cameras, list[str]]:
    """Parse a NeRF ``transforms.json`` dict → ``(Cameras (V,), file_path of each frame)``.

    Intrinsics come from ``fl_x``/``fl_y``/``cx``/``cy`` (pixels) or ``camera_angle_x`` /
    ``camera_angle_y`` (radians, full field of view), at the top level or per frame (a
    frame's keys win); ``cx, cy`` default to the image centre ``(w/2, h/2)`` and ``fl_y`` to
    ``fl_x``. Image size from ``w``/``h`` or, failing that, from the image file beside the
    JSON (``base_dir``, default the JSON's folder). ``transform_matrix`` is camera→world with
    OpenGL camera axes; it becomes world→camera with OpenCV axes:
    ``R = (M[:3, :3] · diag(1, −1, −1))ᵀ``, ``t = −R · M[:3, 3]``.
    """
    if not isinstance(obj, dict) or not isinstance(obj.get("frames"), list):
        raise P2VError('expected a JSON object with a "frames" list', path)
    base = Path(base_dir) if base_dir is not None else (Path(path).parent if path is not None else None)
    Ks, Rs, ts, sizes, names = [], [], [], [], []
    for i, frame in enumerate(obj["frames"]):
        if not isinstance(frame, dict) or "transform_matrix" not in frame:
            raise P2VError(f"frames[{i}]: missing transform_matrix", path)
        name = str(frame.get("file_path", f"frame_{i:04d}"))
        where = f"frames[{i}] ({name!r})"
        get = lambda k, frame=frame: frame.get(k, obj.get(k))  # a frame's own intrinsics win
        try:
            M = np.array(frame["transform_matrix"], dtype=np.float64)
            w, h = get("w"), get("h")
            if w is None or h is None:
                wh = _image_size(base, name)
                if wh is None:
                    raise P2VError(f"{where}: no w/h given and the image cannot be read to find its size", path)
                w, h = wh
            w, h = float(w), float(h)
            if get("fl_x") is not None:
                fx = float(get("fl_x"))
            elif get("camera_angle_x") is not None:
                fx = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
            else:
                raise P2VError(f"{where}: no focal length (fl_x or camera_angle_x)", path)
            if get("fl_y") is not None:
                fy = float(get("fl_y"))
            elif get("camera_angle_y") is not None:
                fy = 0.5 * h / math.tan(0.5 * float(get("camera_angle_y")))
            else:
                fy = fx
            cx = float(get("cx")) if get("cx") is not None else w / 2.0
            cy = float(get("cy")) if get("cy") is not None else h / 2.0
        except (TypeError, ValueError):
            raise P2VError(f"{where}: transform_matrix and intrinsics must be numbers", path) from None
        if M.shape != (4, 4):
            raise P2VError(f"{where}: transform_matrix must be 4×4, got shape {M.shape}", path)
        if not np.all(np.isfinite(M)):
            raise P2VError(f"{where}: transform_matrix contains NaN or infinity", path)
        if np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
            raise P2VError(f"{where}: transform_matrix's last row must be (0, 0, 0, 1)", path)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        R_c2w = check_rotation(M[:3, :3], where, path) @ _GL_TO_CV
        R = R_c2w.T
        t = -R @ M[:3, 3]
        R = check_camera(K, R, t, (w, h), where, path)
        Ks.append(K), Rs.append(R), ts.append(t), sizes.append(np.array([w, h])), names.append(name)
    return _to_cameras(Ks, Rs, ts, sizes, dtype), names


def read_nerf_transforms(path: str | os.PathLike, dtype: torch.dtype = torch.float32) -> tuple[Cameras, list[str]]:
    """Read a NeRF ``transforms.json`` → ``(Cameras (V,), frame file paths)`` (validated)."""
    return cameras_from_nerf_transforms(_load_json(path), path, dtype=dtype)


def cameras_to_nerf_transforms(cameras: Cameras, names: Sequence[str]) -> dict[str, Any]:
    """Cameras ``(V,)`` → a ``transforms.json`` dict (camera→world, OpenGL axes).

    Intrinsics shared by every camera go to the top level (``camera_angle_x``, ``fl_x``,
    ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, as instant-ngp and nerfstudio read them);
    otherwise each frame carries its own. Skew cannot be represented and is refused.
    """
    Ks, Rs, ts, sizes = _flat(cameras)
    names = _check_names(names, len(Ks))
    if len(Ks) and np.abs(Ks[:, 0, 1]).max() > 1e-9:
        raise ValueError("transforms.json cannot store a skewed K")
    intr = [{"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": round(s[0]), "h": round(s[1])} for K, s in zip(Ks, sizes)]
    shared = len(intr) > 0 and all(d == intr[0] for d in intr)
    out: dict[str, Any] = {}
    if shared:
        out["camera_angle_x"] = 2.0 * math.atan(0.5 * intr[0]["w"] / intr[0]["fl_x"])
        out.update({k: float(v) if k not in ("w", "h") else v for k, v in intr[0].items()})
    frames = []
    for name, R, t, d in zip(names, Rs, ts, intr):
        M = np.eye(4)
        M[:3, :3] = R.T @ _GL_TO_CV  # camera→world rotation, OpenGL axes (_GL_TO_CV is its own inverse)
        M[:3, 3] = -R.T @ t
        frame: dict[str, Any] = {"file_path": name, "transform_matrix": M.tolist()}
        if not shared:
            frame.update({k: float(v) if k not in ("w", "h") else v for k, v in d.items()})
        frames.append(frame)
    out["frames"] = frames
    return out


def write_nerf_transforms(path: str | os.PathLike, cameras: Cameras, names: Sequence[str]) -> None:
    """Write a NeRF ``transforms.json`` atomically."""
    write_json(path, cameras_to_nerf_transforms(cameras, names))


# --------------------------------------------------------------------------------------
# COLMAP


@dataclass
class ColmapModel:
    """A COLMAP sparse model read from a folder, validated, in the project's camera type.

    Attributes:
        cameras: one camera per image with a pose, ``(V,)``, ordered by image id. K is the
            pinhole part of the COLMAP camera (distortion dropped, see ``params``).
        names: image names ``(V,)``.
        image_ids, camera_ids: COLMAP ids of each image and of its camera ``(V,)``.
        models: COLMAP camera model name of each image's camera ``(V,)``.
        params: the full COLMAP parameter vector of each image's camera ``(V,)``.
        points: sparse 3D points ``(P, 3)`` float64, world frame.
        colors: ``(P, 3)`` uint8; errors: mean reprojection error per point ``(P,)``.
        track_lengths: number of observations per point ``(P,)``.
    """

    cameras: Cameras
    names: list[str]
    image_ids: list[int]
    camera_ids: list[int]
    models: list[str]
    params: list[np.ndarray]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_lengths: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def _colmap_K(model_id: int, params: np.ndarray, where: str, path: Path) -> tuple[str, np.ndarray]:
    if model_id not in _COLMAP_PINHOLE_MODELS:
        name = _COLMAP_OTHER_MODELS.get(model_id, f"id {model_id}")
        raise P2VError(f"{where}: camera model {name} is not a pinhole model; undistort the images first (colmap image_undistorter)", path)
    name, n, (ifx, ify, icx, icy) = _COLMAP_PINHOLE_MODELS[model_id]
    if len(params) != n:
        raise P2VError(f"{where}: {name} needs {n} parameters, got {len(params)}", path)
    if not np.all(np.isfinite(params)):
        raise P2VError(f"{where}: camera parameters contain NaN or infinity", path)
    K = np.array([[params[ifx], 0.0, params[icx]], [0.0, params[ify], params[icy]], [0.0, 0.0, 1.0]])
    return name, K


def _check_quaternion(q: np.ndarray, where: str, path: Path) -> np.ndarray:
    if not np.all(np.isfinite(q)):
        raise P2VError(f"{where}: quaternion contains NaN or infinity", path)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUATERNION_ATOL:
        raise P2VError(f"{where}: quaternion (qw, qx, qy, qz) = {q.tolist()} is not unit length (norm {n:.6g})", path)
    return quaternion_to_rotation(q)


def _read_colmap_text(folder: Path):
    cams: dict[int, tuple[int, int, int, np.ndarray]] = {}
    p = folder / "cameras.txt"
    for lineno, line in _text_lines(p):
        tok = line.split()
        where = f"line {lineno}"
        if len(tok) < 5:
            raise P2VError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line!r}", p)
        try:
            cid, w, h = int(tok[0]), int(tok[2]), int(tok[3])
            params = np.array([float(x) for x in tok[4:]])
        except ValueError:
            raise P2VError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[] as numbers, got {line!r}", p) from None
        if tok[1] not in _COLMAP_MODEL_IDS:
            raise P2VError(f"{where}: unknown camera model {tok[1]!r}", p)
        if cid in cams:
            raise P2VError(f"{where}: camera id {cid} appears twice", p)
        cams[cid] = (_COLMAP_MODEL_IDS[tok[1]], w, h, params)

    images: list[tuple[int, np.ndarray, np.ndarray, int, str]] = []
    p = folder / "images.txt"
    lines = _text_lines(p, keep_empty=True)
    i = 0
    while i < len(lines):
        lineno, line = lines[i]
        if not line or line.startswith("#"):
            i += 1
            continue
        tok = line.split()
        where = f"line {lineno}"
        if len(tok) < 10:
            raise P2VError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line!r}", p)
        try:
            iid, cid = int(tok[0]), int(tok[8])
            q = np.array([float(x) for x in tok[1:5]])
            t = np.array([float(x) for x in tok[5:8]])
        except ValueError:
            raise P2VError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME as numbers, got {line!r}", p) from None
        # The line after an image line holds its 2D points (it may be empty).
        if i + 1 < len(lines):
            pts = lines[i + 1][1].split()
            if len(pts) % 3:
                raise P2VError(f"line {lines[i + 1][0]}: POINTS2D must be (X, Y, POINT3D_ID) triples", p)
        images.append((iid, q, t, cid, " ".join(tok[9:])))
        i += 2

    points: list[tuple[int, np.ndarray, np.ndarray, float, list[int]]] = []
    p = folder / "points3D.txt"
    for lineno, line in _text_lines(p):
        tok = line.split()
        where = f"line {lineno}"
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise P2VError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX) pairs", p)
        try:
            pid = int(tok[0])
            xyz = np.array([float(x) for x in tok[1:4]])
            rgb = np.array([int(x) for x in tok[4:7]])
            err = float(tok[7])
            track = [int(x) for x in tok[8::2]]
        except ValueError:
            raise P2VError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] as numbers", p) from None
        points.append((pid, xyz, rgb, err, track))
    return cams, images, points, {k: folder / f"{k}.txt" for k in ("cameras", "images", "points3D")}


def _text_lines(path: Path, keep_empty: bool = False) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise P2VError("not a text file (UTF-8)", path) from None
    except OSError as e:
        raise P2VError(f"cannot read ({e.strerror})", path) from None
    out = []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if keep_empty or (line and not line.startswith("#")):
            out.append((n, line))
    return out


class _Reader:
    """Bounds-checked little-endian reader for COLMAP's binary files."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.buf = path.read_bytes()
        except OSError as e:
            raise P2VError(f"cannot read ({e.strerror})", path) from None
        self.pos = 0

    def read(self, fmt: str) -> tuple:
        n = struct.calcsize("<" + fmt)
        if self.pos + n > len(self.buf):
            raise P2VError(f"truncated at byte {self.pos}", self.path)
        out = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += n
        return out

    def skip(self, n: int) -> None:
        if n < 0 or self.pos + n > len(self.buf):
            raise P2VError(f"truncated at byte {self.pos}", self.path)
        self.pos += n

    def string(self) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise P2VError(f"truncated image name at byte {self.pos}", self.path)
        s = self.buf[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return s

    def done(self) -> None:
        if self.pos != len(self.buf):
            raise P2VError(f"{len(self.buf) - self.pos} unexpected trailing bytes", self.path)


def _read_colmap_binary(folder: Path):
    _all = {**{i: n for i, (_, n, _) in _COLMAP_PINHOLE_MODELS.items()}, 5: 8, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16, 12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 2}
    cams = {}
    r = _Reader(folder / "cameras.bin")
    (n,) = r.read("Q")
    for k in range(n):
        cid, mid, w, h = r.read("iiQQ")
        if mid not in _all:
            raise P2VError(f"camera {k} (id {cid}): unknown camera model id {mid}", r.path)
        if cid in cams:
            raise P2VError(f"camera id {cid} appears twice", r.path)
        cams[cid] = (mid, w, h, np.array(r.read("d" * _all[mid])))
    r.done()

    images = []
    r = _Reader(folder / "images.bin")
    (n,) = r.read("Q")
    for _ in range(n):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = r.read("idddddddi")
        name = r.string()
        (npts,) = r.read("Q")
        r.skip(24 * npts)  # x, y (double) and point3D_id (int64) per 2D point
        images.append((iid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cid, name))
    r.done()

    points = []
    r = _Reader(folder / "points3D.bin")
    (n,) = r.read("Q")
    for _ in range(n):
        pid, x, y, z, cr, cg, cb, err, tl = r.read("QdddBBBdQ")
        track = list(r.read("ii" * tl)[::2]) if tl else []
        points.append((pid, np.array([x, y, z]), np.array([cr, cg, cb]), err, track))
    r.done()
    return cams, images, points, {k: folder / f"{k}.bin" for k in ("cameras", "images", "points3D")}


def read_colmap_model(folder: str | os.PathLike, dtype: torch.dtype = torch.float32) -> ColmapModel:
    """Read and validate a COLMAP sparse model folder (``.bin`` preferred, else ``.txt``).

    Needs ``cameras``, ``images`` and ``points3D`` (all three ``.bin`` or all three ``.txt``;
    COLMAP ≥ 3.12's ``rigs``/``frames`` files are not needed: images carry their composed
    ``cam_from_world``). Raises :class:`P2VError` naming the file for: a missing file, a
    malformed or truncated line/record, an unknown or non-pinhole camera model, a wrong
    number of parameters, non-finite numbers, a non-unit quaternion, an image that references
    a missing camera, a point whose track references a missing image, duplicate ids or names.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise P2VError("COLMAP model folder not found", folder)
    stems = ("cameras", "images", "points3D")
    if all((folder / f"{s}.bin").is_file() for s in stems):
        cams, images, points, paths = _read_colmap_binary(folder)
    else:
        have_bin = any((folder / f"{s}.bin").is_file() for s in stems)
        have_txt = any((folder / f"{s}.txt").is_file() for s in stems)
        ext = "bin" if have_bin and not have_txt else "txt"
        for s in stems:
            if not (folder / f"{s}.{ext}").is_file():
                raise P2VError(f"missing file of the COLMAP model ({', '.join(f'{x}.{ext}' for x in stems)} are needed)", folder / f"{s}.{ext}")
        cams, images, points, paths = _read_colmap_text(folder)

    intr = {}
    for cid, (mid, w, h, params) in cams.items():
        name, K = _colmap_K(mid, params, f"camera {cid}", paths["cameras"])
        if w <= 0 or h <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise P2VError(f"camera {cid}: size and focal length must be positive (w={w}, h={h}, f={K[0, 0]:g})", paths["cameras"])
        intr[cid] = (name, K, np.array([w, h], dtype=np.float64), params)

    Ks, Rs, ts, sizes, names, iids, cids, models, params_out = [], [], [], [], [], [], [], [], []
    seen_names: set[str] = set()
    for iid, q, t, cid, name in sorted(images, key=lambda x: x[0]):
        where = f"image {iid} ({name!r})"
        if cid not in intr:
            raise P2VError(f"{where}: references camera {cid}, which is not in {paths['cameras'].name}", paths["images"])
        if iid in iids:
            raise P2VError(f"image id {iid} appears twice", paths["images"])
        if name in seen_names:
            raise P2VError(f"{where}: image name appears twice", paths["images"])
        if not np.all(np.isfinite(t)):
            raise P2VError(f"{where}: translation contains NaN or infinity", paths["images"])
        R = _check_quaternion(q, where, paths["images"])
        mname, K, size, prm = intr[cid]
        Ks.append(K), Rs.append(R), ts.append(t), sizes.append(size), names.append(name)
        iids.append(iid), cids.append(cid), models.append(mname), params_out.append(prm)
        seen_names.add(name)

    known = set(iids)
    xyz, rgb, err, tl, seen_pids = [], [], [], [], set()
    for pid, p, c, e, track in points:
        if pid in seen_pids:
            raise P2VError(f"point {pid} appears twice", paths["points3D"])
        if not np.all(np.isfinite(p)):
            raise P2VError(f"point {pid}: coordinates contain NaN or infinity", paths["points3D"])
        bad = [i for i in track if i not in known]
        if bad:
            raise P2VError(f"point {pid}: track references image {bad[0]}, which is not in {paths['images'].name}", paths["points3D"])
        seen_pids.add(pid)
        xyz.append(p), rgb.append(c), err.append(e), tl.append(len(track))
    return ColmapModel(
        _to_cameras(Ks, Rs, ts, sizes, dtype), names, iids, cids, models, params_out,
        np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3),
        np.array(err, dtype=np.float64), np.array(tl, dtype=np.int64),
    )


def write_colmap_text(folder: str | os.PathLike, cameras: Cameras, names: Sequence[str], points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """Write a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) from Cameras.

    Cameras with identical K and size share one COLMAP camera (SIMPLE_PINHOLE when
    ``fx == fy``, else PINHOLE). ``points (P, 3)`` and ``colors (P, 3)`` uint8, when given,
    go to ``points3D.txt`` with empty tracks (no 2D observations are known). Each file is
    written atomically. Skewed K cannot be represented and is refused.
    """
    folder = Path(folder)
    Ks, Rs, ts, sizes = _flat(cameras)
    names = _check_names(names, len(Ks))
    if len(Ks) and np.abs(Ks[:, 0, 1]).max() > 1e-9:
        raise ValueError("COLMAP cannot store a skewed K")
    cam_lines, cam_of = [], []
    keys: dict[tuple, int] = {}
    for K, size in zip(Ks, sizes):
        key = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), round(size[0]), round(size[1]))
        if key not in keys:
            keys[key] = len(keys) + 1
            fx, fy, cx, cy, w, h = key
            if fx == fy:
                cam_lines.append(f"{keys[key]} SIMPLE_PINHOLE {w} {h} {fx!r} {cx!r} {cy!r}\n")
            else:
                cam_lines.append(f"{keys[key]} PINHOLE {w} {h} {fx!r} {fy!r} {cx!r} {cy!r}\n")
        cam_of.append(keys[key])
    img_lines = []
    for i, (name, R, t, cid) in enumerate(zip(names, Rs, ts, cam_of), 1):
        if any(c.isspace() for c in name):
            raise ValueError(f"COLMAP text models cannot store image names with spaces: {name!r}")
        q = rotation_to_quaternion(R)
        img_lines.append(" ".join([str(i), *(repr(float(x)) for x in q), *(repr(float(x)) for x in t), str(cid), name]) + "\n\n")
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = np.full((len(pts), 3), 128, dtype=np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    pt_lines = [f"{i} {p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]} 0\n" for i, (p, c) in enumerate(zip(pts.tolist(), cols.tolist()), 1)]
    write_text(folder / "cameras.txt", "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
               f"# Number of cameras: {len(cam_lines)}\n" + "".join(cam_lines))
    write_text(folder / "images.txt", "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
               f"#   POINTS2D[] as (X, Y, POINT3D_ID)\n# Number of images: {len(img_lines)}\n" + "".join(img_lines))
    write_text(folder / "points3D.txt", "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
               f"# Number of points: {len(pt_lines)}\n" + "".join(pt_lines))


def cameras_from_reconstruction(reconstruction: Any, dtype: torch.dtype = torch.float32) -> tuple[Cameras, list[str]]:
    """A ``pycolmap.Reconstruction`` → ``(Cameras (V,), names)`` for its posed images, by image id.

    Uses ``image.cam_from_world()`` (world→camera, the project's convention) and
    ``camera.calibration_matrix()``; distortion parameters are dropped (see module doc).
    Non-pinhole camera models raise :class:`P2VError`.
    """
    Ks, Rs, ts, sizes, names = [], [], [], [], []
    for iid in sorted(reconstruction.images.keys()):
        image = reconstruction.images[iid]
        if not image.has_pose:
            continue
        cam = reconstruction.cameras[image.camera_id]
        mid = int(cam.model.value)
        if mid not in _COLMAP_PINHOLE_MODELS:
            raise P2VError(f"image {image.name!r}: camera model {cam.model.name} is not a pinhole model; undistort first")
        pose = image.cam_from_world()
        Ks.append(np.asarray(cam.calibration_matrix(), dtype=np.float64))
        Rs.append(np.asarray(pose.rotation.matrix(), dtype=np.float64))
        ts.append(np.asarray(pose.translation, dtype=np.float64))
        sizes.append(np.array([cam.width, cam.height], dtype=np.float64))
        names.append(image.name)
    return _to_cameras(Ks, Rs, ts, sizes, dtype), names
