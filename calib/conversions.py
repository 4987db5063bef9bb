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
import re
import shutil
import struct
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calib.cameras import R2N2_DISTANCE_SCALE, Cameras, look_at, r2n2_intrinsics
from p2v.errors import P2VError
from p2v.io import atomic_path, write_json

# Tolerances for validating what files contain: text formats round values, so a rotation is
# accepted when RᵀR is within 1e-3 of the identity (and re-orthonormalised), a quaternion
# when its norm is within 1e-3 of 1 (and normalised).
ROTATION_ATOL = 1e-3
QUATERNION_ATOL = 1e-3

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
    """Quaternion ``(w, x, y, z)`` (COLMAP text order), normalised → rotation matrix ``(3, 3)`` float64.

    A thin wrapper of ``kornia.geometry.conversions.quaternion_to_rotation_matrix`` (same
    order, w first) for numpy callers.
    """
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q = np.asarray(q, dtype=np.float64)
    return quaternion_to_rotation_matrix(torch.from_numpy(q / np.linalg.norm(q))).numpy()


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` → unit quaternion ``(w, x, y, z)`` with ``w >= 0``, float64.

    A thin wrapper of ``kornia.geometry.conversions.rotation_matrix_to_quaternion`` (which
    branches on the largest diagonal combination, accurate near 180°), normalised and with
    the sign fixed so that each rotation has one quaternion.
    """
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    q = rotation_matrix_to_quaternion(torch.from_numpy(np.asarray(R, dtype=np.float64))).numpy()
    q = q / np.linalg.norm(q)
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


# The camera models whose first parameters are a pinhole's (COLMAP's CameraModelId names); the
# pinhole Cameras keep K and drop the distortion. Fisheye and other models are refused.
_COLMAP_PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
_COLMAP_STEMS = ("cameras", "images", "points3D")
# COLMAP's messages for a reference to something absent, in the project's words (ids of the trivial rigs
# pycolmap makes for models without rigs/frames files are the camera ids).
_COLMAP_MESSAGES = (
    (re.compile(r"Rig with ID (\d+) does not exist"), r"an image references camera \1, which is not in the cameras file"),
    (re.compile(r"Camera with ID (\d+) does not exist"), r"an image references camera \1, which is not in the cameras file"),
    (re.compile(r"Image with ID (\d+) does not exist"), r"a point's track references image \1, which is not in the images file"),
)


def _colmap_format(folder: Path) -> str:
    """``"bin"`` or ``"txt"``: all three binary files, else the text files, each of which must exist.

    Checked here because COLMAP's own message names only the folder, not the missing file.
    """
    if all((folder / f"{s}.bin").is_file() for s in _COLMAP_STEMS):
        return "bin"
    have_bin = any((folder / f"{s}.bin").is_file() for s in _COLMAP_STEMS)
    have_txt = any((folder / f"{s}.txt").is_file() for s in _COLMAP_STEMS)
    ext = "bin" if have_bin and not have_txt else "txt"
    for s in _COLMAP_STEMS:
        if not (folder / f"{s}.{ext}").is_file():
            raise P2VError(f"missing file of the COLMAP model ({', '.join(f'{x}.{ext}' for x in _COLMAP_STEMS)} are needed)", folder / f"{s}.{ext}")
    return ext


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

    def string(self) -> None:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise P2VError(f"truncated image name at byte {self.pos}", self.path)
        self.pos = end + 1

    def done(self) -> None:
        if self.pos != len(self.buf):
            raise P2VError(f"{len(self.buf) - self.pos} unexpected trailing bytes", self.path)


def _check_colmap_binary(folder: Path) -> None:
    """Walk the records of ``cameras/images/points3D.bin``, checking every count against the bytes left.

    Kept by hand because pycolmap allocates whatever a truncated file's counts claim: on a
    truncated ``images.bin`` it raised ``std::bad_alloc`` or was killed for memory here.
    """
    import pycolmap

    r = _Reader(folder / "cameras.bin")
    (n,) = r.read("Q")
    for k in range(n):
        cid, mid, _, _ = r.read("iiQQ")
        try:
            n_params = len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(mid), 1.0, 1, 1).params)
        except (ValueError, TypeError, RuntimeError):
            raise P2VError(f"camera {k} (id {cid}): unknown camera model id {mid}", r.path) from None
        r.skip(8 * n_params)
    r.done()
    r = _Reader(folder / "images.bin")
    (n,) = r.read("Q")
    for _ in range(n):
        r.read("idddddddi")
        r.string()
        (npts,) = r.read("Q")
        r.skip(24 * npts)  # x, y (double) and point3D_id (int64) per 2D point
    r.done()
    r = _Reader(folder / "points3D.bin")
    (n,) = r.read("Q")
    for _ in range(n):
        *_, tl = r.read("QdddBBBdQ")
        r.skip(8 * tl)  # image_id, point2D_idx (uint32 each) per observation
    r.done()


def _pycolmap_read(folder: Path, ext: str):
    """``pycolmap.Reconstruction`` of a model folder; COLMAP's failure → P2VError naming the file."""
    import pycolmap

    if ext == "bin":
        _check_colmap_binary(folder)
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if ext == "bin" else rec.read_text)(str(folder))
        return rec
    except (ValueError, IndexError, RuntimeError, MemoryError, TypeError, OverflowError) as e:
        error = e
    path, message = _colmap_culprit(folder, ext), str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    for pattern, words in _COLMAP_MESSAGES:
        if pattern.search(message):
            message = pattern.sub(words, message)
            break
    else:
        hint = _camera_params_hint(path) if path.name == "cameras.txt" else None
        message = hint or f"COLMAP cannot read it, malformed or truncated ({message})"
    raise P2VError(message, path) from None


def _colmap_culprit(folder: Path, ext: str) -> Path:
    """The file a failed read is due to: read the files one more at a time, the others empty.

    COLMAP's messages name the line of its own source, not the input file; this runs only
    after a failure (at most three more reads of the same files).
    """
    import pycolmap

    empty = b"\0" * 8 if ext == "bin" else b""  # a record count of 0 / no lines
    with tempfile.TemporaryDirectory(prefix="p2v-colmap-check-") as tmp:
        for k, stem in enumerate(_COLMAP_STEMS):
            for j, other in enumerate(_COLMAP_STEMS):
                dst = Path(tmp) / f"{other}.{ext}"
                dst.unlink(missing_ok=True)
                if j <= k:
                    dst.symlink_to((folder / f"{other}.{ext}").resolve())
                else:
                    dst.write_bytes(empty)
            try:
                pycolmap.Reconstruction(tmp)
            except (ValueError, IndexError, RuntimeError, MemoryError, TypeError, OverflowError):
                return folder / f"{stem}.{ext}"
    extra = [folder / f"{s}.{ext}" for s in ("rigs", "frames") if (folder / f"{s}.{ext}").is_file()]
    return extra[0] if extra else folder


def _camera_params_hint(path: Path) -> str | None:
    """For a text cameras file COLMAP refused: the first line whose parameter count does not fit
    its model (COLMAP says only that ``VerifyParams`` failed); the count comes from pycolmap."""
    import pycolmap

    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    for lineno, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#") or len(tok) < 4:
            continue
        try:
            n = len(pycolmap.Camera.create_from_model_name(1, tok[1], 1.0, 1, 1).params)
        except (ValueError, TypeError, RuntimeError):
            return f"line {lineno}: unknown camera model {tok[1]!r}"
        if len(tok) - 4 != n:
            return f"line {lineno}: camera {tok[0]}: {tok[1]} needs {n} parameters, got {len(tok) - 4}"
    return None


def read_colmap_model(folder: str | os.PathLike, dtype: torch.dtype = torch.float32) -> ColmapModel:
    """Read a COLMAP sparse model folder through ``pycolmap.Reconstruction``, then validate it.

    Needs ``cameras``, ``images`` and ``points3D`` (all three ``.bin`` or all three ``.txt``;
    COLMAP ≥ 3.12's ``rigs``/``frames`` files are read when present, not needed). pycolmap
    reads text and binary models and raises on malformed or truncated files and on
    references to absent cameras or images; on top of that, the project refuses non-pinhole
    camera models, non-positive sizes or focal lengths, non-finite numbers, non-unit
    quaternions (text files store them rounded: within 1e-3 of unit length is accepted and
    normalised) and duplicate image names. Every refusal is a :class:`P2VError` naming the
    file. Images without a pose are left out.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise P2VError("COLMAP model folder not found", folder)
    ext = _colmap_format(folder)
    paths = {s: folder / f"{s}.{ext}" for s in _COLMAP_STEMS}
    rec = _pycolmap_read(folder, ext)

    intr = {}
    for cid, cam in rec.cameras.items():
        where = f"camera {cid}"
        name = cam.model.name
        if name not in _COLMAP_PINHOLE_MODELS:
            raise P2VError(f"{where}: camera model {name} is not a pinhole model; undistort the images first (colmap image_undistorter)", paths["cameras"])
        params = np.asarray(cam.params, dtype=np.float64)
        if not np.all(np.isfinite(params)):
            raise P2VError(f"{where}: camera parameters contain NaN or infinity", paths["cameras"])
        K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
        if cam.width <= 0 or cam.height <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise P2VError(f"{where}: size and focal length must be positive (w={cam.width}, h={cam.height}, f={K[0, 0]:g})", paths["cameras"])
        intr[cid] = (name, K, np.array([cam.width, cam.height], dtype=np.float64), params)

    Ks, Rs, ts, sizes, names, iids, cids, models, params_out = [], [], [], [], [], [], [], [], []
    seen_names: set[str] = set()
    for iid in sorted(rec.images.keys()):
        image = rec.images[iid]
        if not image.has_pose:
            continue
        where = f"image {iid} ({image.name!r})"
        if image.name in seen_names:
            raise P2VError(f"{where}: image name appears twice", paths["images"])
        pose = image.cam_from_world()
        x, y, z, w = np.asarray(pose.rotation.quat, dtype=np.float64)  # pycolmap: x, y, z, w
        R = _check_quaternion(np.array([w, x, y, z]), where, paths["images"])
        t = np.asarray(pose.translation, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise P2VError(f"{where}: translation contains NaN or infinity", paths["images"])
        mname, K, size, prm = intr[image.camera_id]
        Ks.append(K), Rs.append(R), ts.append(t), sizes.append(size), names.append(image.name)
        iids.append(iid), cids.append(image.camera_id), models.append(mname), params_out.append(prm)
        seen_names.add(image.name)

    xyz, rgb, err, tl = [], [], [], []
    for pid in sorted(rec.points3D.keys()):
        p = rec.points3D[pid]
        if not np.all(np.isfinite(p.xyz)):
            raise P2VError(f"point {pid}: coordinates contain NaN or infinity", paths["points3D"])
        xyz.append(np.asarray(p.xyz, dtype=np.float64)), rgb.append(np.asarray(p.color)), err.append(float(p.error)), tl.append(p.track.length())
    return ColmapModel(
        _to_cameras(Ks, Rs, ts, sizes, dtype), names, iids, cids, models, params_out,
        np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3),
        np.array(err, dtype=np.float64), np.array(tl, dtype=np.int64),
    )


def _check_quaternion(q: np.ndarray, where: str, path: Path) -> np.ndarray:
    """``(w, x, y, z)`` → rotation, refusing non-finite or non-unit quaternions (within QUATERNION_ATOL)."""
    if not np.all(np.isfinite(q)):
        raise P2VError(f"{where}: quaternion contains NaN or infinity", path)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUATERNION_ATOL:
        raise P2VError(f"{where}: quaternion (qw, qx, qy, qz) = {q.tolist()} is not unit length (norm {n:.6g})", path)
    return quaternion_to_rotation(q)


def colmap_reconstruction(cameras: Cameras, names: Sequence[str], points: np.ndarray | None = None, colors: np.ndarray | None = None):
    """A ``pycolmap.Reconstruction`` of Cameras (and sparse points with empty tracks).

    Cameras with identical K and size share one COLMAP camera (SIMPLE_PINHOLE when
    ``fx == fy``, else PINHOLE), each with its trivial rig; each image its trivial frame.
    Skewed K cannot be represented and is refused.
    """
    import pycolmap

    Ks, Rs, ts, sizes = _flat(cameras)
    names = _check_names(names, len(Ks))
    if len(Ks) and np.abs(Ks[:, 0, 1]).max() > 1e-9:
        raise ValueError("COLMAP cannot store a skewed K")
    rec = pycolmap.Reconstruction()
    keys: dict[tuple, int] = {}
    for i, (name, K, R, t, size) in enumerate(zip(names, Ks, Rs, ts, sizes), 1):
        if any(c.isspace() for c in name):
            raise ValueError(f"COLMAP text models cannot store image names with spaces: {name!r}")
        key = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), round(size[0]), round(size[1]))
        if key not in keys:
            keys[key] = len(keys) + 1
            fx, fy, cx, cy, w, h = key
            model = "SIMPLE_PINHOLE" if fx == fy else "PINHOLE"
            cam = pycolmap.Camera.create_from_model_name(keys[key], model, fx, w, h)
            cam.params = [fx, cx, cy] if fx == fy else [fx, fy, cx, cy]
            rec.add_camera_with_trivial_rig(cam)
        image = pycolmap.Image(name=name, camera_id=keys[key], image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(check_rotation(R, f"image {name!r}")), t))
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = np.full((len(pts), 3), 128, dtype=np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    for p, c in zip(pts, cols):
        rec.add_point3D(p, pycolmap.Track(), c)
    return rec


def write_colmap_text(folder: str | os.PathLike, cameras: Cameras, names: Sequence[str], points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """Write a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) from Cameras.

    pycolmap writes it (:func:`colmap_reconstruction`, 17 significant digits); the trivial
    ``rigs.txt``/``frames.txt`` it adds are left out, so that every COLMAP version reads the
    model (newer ones imply the trivial rigs and frames). Each file replaces its old version
    atomically, once all are written.
    """
    folder = Path(folder)
    rec = colmap_reconstruction(cameras, names, points, colors)
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".colmap-", dir=folder) as tmp:
        rec.write_text(tmp)
        for stem in _COLMAP_STEMS:
            with atomic_path(folder / f"{stem}.txt") as out:
                shutil.copyfile(Path(tmp) / f"{stem}.txt", out)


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
        if cam.model.name not in _COLMAP_PINHOLE_MODELS:
            raise P2VError(f"image {image.name!r}: camera model {cam.model.name} is not a pinhole model; undistort first")
        pose = image.cam_from_world()
        Ks.append(np.asarray(cam.calibration_matrix(), dtype=np.float64))
        Rs.append(np.asarray(pose.rotation.matrix(), dtype=np.float64))
        ts.append(np.asarray(pose.translation, dtype=np.float64))
        sizes.append(np.array([cam.width, cam.height], dtype=np.float64))
        names.append(image.name)
    return _to_cameras(Ks, Rs, ts, sizes, dtype), names
