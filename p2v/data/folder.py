"""User images of one object: a folder or a list of files, with optional ``cameras.json``.

This is the route for photos and renders that are not a data set. :func:`prepare_views`
makes them look like the network's training images:

1. a mask: the alpha channel if the image has transparency; otherwise, if the image border
   is one uniform colour (product shots, renders on white), everything far from that colour;
   optionally GrabCut (``mask_mode="grabcut"``); or no mask (``"none"``);
2. a square crop around the mask's bounding box with a margin, so that the object's longer
   side fills ``fill`` (default 0.75) of the frame: R2N2 objects span roughly 60–90 % of the
   frame after the 128-of-137 crop;
3. the uniform test background (240) outside the mask, resize to 224, normalise (as the
   official test preprocessing);
4. the cameras (if any) cropped and resized the same way.

``cameras.json`` (world → camera, docs/conventions.md)::

    {"cameras": [{"image": "a.png", "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                  "R": [[...], [...], [...]], "t": [tx, ty, tz], "width": W, "height": H}, ...]}

Entries are matched to images by file name; every image needs exactly one entry.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
import torch

from calib.cameras import Cameras
from p2v.data.augment import CropBox, Preprocess, preprocess_views
from p2v.data.images import list_images, load_image
from p2v.errors import P2VError

MASK_MODES = ("auto", "alpha", "uniform", "grabcut", "none")
DEFAULT_FILL = 0.75
UNIFORM_MAX_SPREAD = 20.0
"""Border pixels within this colour distance (90th percentile, 0–255 RGB) count as uniform."""


# ---------------------------------------------------------------- cameras.json


def read_cameras_json(path: str | os.PathLike, image_names: Sequence[str]) -> Cameras:
    """Read ``cameras.json`` and order its entries as ``image_names`` (matched by file name).

    Parsing and validation are :func:`calib.conversions.read_cameras_json`'s (NaN/inf,
    non-rotation R, non-positive focal or size, duplicates); this adds the matching: an image
    without entry or an entry without image is a :class:`P2VError` naming both counts.
    Returns cameras at the sizes the file states (``width``, ``height``).
    """
    from calib.conversions import read_cameras_json as read_file

    path = Path(path)
    if not path.is_file():
        raise P2VError("cameras file not found", path)
    cams, file_names = read_file(path)
    by_name = {Path(n.replace("\\", "/")).name: i for i, n in enumerate(file_names)}
    if len(by_name) != len(file_names):
        raise P2VError("two camera entries name the same image file", path)
    names = [Path(n).name for n in image_names]
    lacking = [n for n in names if n not in by_name]
    extra = sorted(set(by_name) - set(names))
    if lacking or extra:
        parts = []
        if lacking:
            parts.append(f"no entry for {len(lacking)} of {len(names)} images ({', '.join(lacking[:3])})")
        if extra:
            parts.append(f"{len(extra)} entries name no given image ({', '.join(extra[:3])})")
        raise P2VError(f"{len(file_names)} camera entries for {len(names)} images: " + "; ".join(parts), path)
    return cams[[by_name[n] for n in names]]


def match_image_sizes(cams: Cameras, sizes: Sequence[tuple[int, int]], names: Sequence[str], path: str | os.PathLike | None = None) -> Cameras:
    """Cameras for images of the given ``(width, height)``: K rescaled where an image was
    resized proportionally (e.g. downscaled on load); P2VError where the aspect differs."""
    K = cams.K.clone()
    size = cams.size.clone()
    for i, ((w, h), n) in enumerate(zip(sizes, names)):
        cw, ch = float(cams.size[i, 0]), float(cams.size[i, 1])
        if (cw, ch) == (w, h):
            continue
        sx, sy = w / cw, h / ch
        if abs(sx / sy - 1) > 0.01:
            raise P2VError(f"camera for {Path(n).name} is for a {cw:g}x{ch:g} image, but the image is {w}x{h}", path)
        K[i, 0] *= sx
        K[i, 1] *= sy
        size[i] = torch.tensor([w, h], dtype=size.dtype)
        warnings.warn(f"{Path(n).name}: camera rescaled from {cw:g}x{ch:g} to the image's {w}x{h}", stacklevel=2)
    return Cameras(K, cams.R, cams.t, size)


# ---------------------------------------------------------------- masks


def border_pixels(rgb: np.ndarray, width: int | None = None) -> np.ndarray:
    """The pixels of a strip along the four image edges, ``(N, 3)``."""
    h, w = rgb.shape[:2]
    b = width or max(2, round(0.02 * min(h, w)))
    return np.concatenate([rgb[:b].reshape(-1, 3), rgb[-b:].reshape(-1, 3), rgb[b:-b, :b].reshape(-1, 3), rgb[b:-b, -b:].reshape(-1, 3)])


def detect_uniform_background(rgb: np.ndarray, max_spread: float = UNIFORM_MAX_SPREAD) -> tuple[np.ndarray | None, float]:
    """``(colour (3,), spread)`` of the border if it is one uniform colour, else ``(None, spread)``.

    The spread is the 90th percentile of the border pixels' RGB distance to their median.
    """
    px = border_pixels(rgb).astype(np.float32)
    colour = np.median(px, axis=0)
    spread = float(np.percentile(np.linalg.norm(px - colour, axis=1), 90))
    return (colour if spread <= max_spread else None), spread


def _clean_mask(mask: np.ndarray) -> np.ndarray:
    """Drop speckle, keep the large connected parts, fill holes."""
    from scipy.ndimage import binary_fill_holes

    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= 0.05 * areas.max()) + 1
    return binary_fill_holes(np.isin(labels, keep))


def mask_uniform(rgb: np.ndarray, colour: np.ndarray, spread: float) -> np.ndarray:
    """Foreground = pixels farther than ``max(30, 3·spread)`` from the background colour."""
    dist = np.linalg.norm(rgb.astype(np.float32) - colour.astype(np.float32), axis=-1)
    return _clean_mask(dist > max(30.0, 3.0 * spread))


def mask_grabcut(rgb: np.ndarray, init: np.ndarray | None = None, iterations: int = 5, max_side: int = 512) -> np.ndarray:
    """GrabCut foreground (``cv2.grabCut``), started from ``init`` (bool) or an inset rectangle.

    Runs on a copy downscaled to ``max_side`` (GrabCut is slow on large photos).
    """
    h, w = rgb.shape[:2]
    s = min(1.0, max_side / max(h, w))
    small = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else rgb
    sh, sw = small.shape[:2]
    bgr = np.ascontiguousarray(small[..., ::-1])
    mask = np.zeros((sh, sw), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    if init is not None and init.any():
        m = cv2.resize(init.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST).astype(bool)
        mask[:] = cv2.GC_BGD
        grown = cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        mask[grown] = cv2.GC_PR_BGD
        mask[m] = cv2.GC_PR_FGD
        cv2.grabCut(bgr, mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    else:
        mx, my = max(1, sw // 20), max(1, sh // 20)
        cv2.grabCut(bgr, mask, (mx, my, sw - 2 * mx, sh - 2 * my), bgd, fgd, iterations, cv2.GC_INIT_WITH_RECT)
    fg = np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    if s < 1:
        fg = cv2.resize(fg, (w, h), interpolation=cv2.INTER_NEAREST)
    return _clean_mask(fg.astype(bool))


def has_transparency(rgba: np.ndarray) -> bool:
    """More than 0.1 % of the pixels are mostly transparent."""
    return bool((rgba[..., 3] < 128).mean() > 0.001)


def compute_alpha(rgba: np.ndarray, mode: str = "auto", name: str = "view") -> tuple[np.ndarray, dict[str, Any]]:
    """The alpha ``(H, W)`` uint8 to use for one view, and what was done (``info``)."""
    if mode not in MASK_MODES:
        raise P2VError(f"mask mode must be one of {', '.join(MASK_MODES)}, got {mode!r}")
    rgb = rgba[..., :3]
    info: dict[str, Any] = {"mask_mode": mode}
    if mode in ("auto", "alpha"):
        if has_transparency(rgba):
            info["mask_mode"] = "alpha"
            return rgba[..., 3].copy(), info
        if mode == "alpha":
            raise P2VError("mask mode 'alpha' but the image has no transparency (try --mask auto, uniform or grabcut)", name)
    if mode == "none":
        return np.full(rgb.shape[:2], 255, np.uint8), info
    colour, spread = detect_uniform_background(rgb)
    info["border_spread"] = spread
    if mode == "grabcut":
        init = mask_uniform(rgb, colour, spread) if colour is not None else None
        m = mask_grabcut(rgb, init)
    elif colour is not None:
        info["mask_mode"] = "uniform"
        info["background_colour"] = [float(c) for c in colour]
        m = mask_uniform(rgb, colour, spread)
    elif mode == "uniform":
        raise P2VError(f"mask mode 'uniform' but the image border is not one colour (spread {spread:.1f} > {UNIFORM_MAX_SPREAD})", name)
    else:
        info["mask_mode"] = "none"
        info["note"] = "no transparency and no uniform background: the whole image is used (try --mask grabcut)"
        return np.full(rgb.shape[:2], 255, np.uint8), info
    if not m.any():
        info["note"] = f"{info['mask_mode']} mask found no object: the whole image is used"
        info["mask_mode"] = "none"
        return np.full(rgb.shape[:2], 255, np.uint8), info
    return (m.astype(np.uint8) * 255), info


def object_crop(alpha: np.ndarray, fill: float = DEFAULT_FILL) -> tuple[CropBox, dict[str, Any]]:
    """The square crop around the mask's bounding box where the object's longer side spans ``fill``."""
    h, w = alpha.shape
    ys, xs = np.nonzero(alpha >= 128)
    if xs.size == 0 or (alpha >= 128).all():
        # No mask (or all foreground): the square around the whole image, padded with background.
        return CropBox.square_around(0, 0, w, h, 1.0), {"bbox": [0, 0, w, h], "touches_border": False}
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
    touches = x0 == 0 or y0 == 0 or x1 == w or y1 == h
    return CropBox.square_around(x0, y0, x1, y1, fill), {"bbox": [x0, y0, x1, y1], "touches_border": touches}


def prepare_views(
    rgba_list: Sequence[np.ndarray],
    cameras: Cameras | None = None,
    mask_mode: str = "auto",
    fill: float = DEFAULT_FILL,
    size: int = 224,
    background: int = 240,
    names: Sequence[str] | None = None,
) -> tuple[torch.Tensor, Cameras | None, dict[str, Any]]:
    """Turn user views (RGBA uint8 ``(H_i, W_i, 4)``, sizes may differ) into network input.

    Returns:
        ``(images (V, 3, size, size) float32, cameras of those images or None, info)``;
        ``info["views"]`` holds per view the mask mode used, the object bbox, the crop box
        and notes (e.g. the object touches the image border and may be cut off).
    """
    if not len(rgba_list):
        raise P2VError("no views given")
    if not 0 < fill <= 1:
        raise P2VError(f"fill must be in (0, 1], got {fill}")
    names = list(names) if names is not None else [f"view {i}" for i in range(len(rgba_list))]
    if cameras is not None and len(cameras) != len(rgba_list):
        raise P2VError(f"{len(cameras)} cameras for {len(rgba_list)} views")
    cfg = Preprocess(train=False, crop_fraction=None, size=size, test_background=(background,) * 3)
    images, boxes, infos = [], [], []
    for i, rgba in enumerate(rgba_list):
        if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
            raise ValueError(f"views must be (H, W, 4) uint8 RGBA, got {rgba.shape} {rgba.dtype}")
        alpha, info = compute_alpha(rgba, mask_mode, names[i])
        box, binfo = object_crop(alpha, fill if info["mask_mode"] != "none" else 1.0)
        info.update(binfo)
        if binfo["touches_border"]:
            info["note"] = "the object touches the image border and may be cut off"
        view = rgba.copy()
        view[..., 3] = alpha
        x, _ = preprocess_views(view[None], cfg, box=box)
        images.append(x)
        boxes.append(box.as_tensor())
        info.update(name=names[i], crop=[box.left, box.top, box.width, box.height], object_fraction=_fraction(alpha, box))
        infos.append(info)
    out_cams = None
    if cameras is not None:
        c = torch.stack(boxes).to(cameras.K.dtype)
        sizes = [(r.shape[1], r.shape[0]) for r in rgba_list]
        cams = match_image_sizes(cameras, sizes, names)
        out_cams = cams.cropped(c[:, 0], c[:, 1], c[:, 2], c[:, 3]).resized(size, size)
    return torch.cat(images), out_cams, {"views": infos, "size": size, "fill": fill, "background": background}


def _fraction(alpha: np.ndarray, box: CropBox) -> float:
    """The object's longer bbox side over the crop side."""
    ys, xs = np.nonzero(alpha >= 128)
    if xs.size == 0:
        return 0.0
    return float(max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) / box.width)


class ImageFolderSource:
    """Images of one object: files and/or folders, with cameras from ``cameras_file``
    (default: ``cameras.json`` in the one folder given, if present; ``use_cameras=False``
    ignores it).
    """

    def __init__(self, paths: str | os.PathLike | Iterable[str | os.PathLike], cameras_file: str | os.PathLike | None = None, use_cameras: bool = True):
        items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        self.paths = list_images(items)
        if cameras_file is None and use_cameras and len(items) == 1 and Path(items[0]).is_dir():
            auto = Path(items[0]) / "cameras.json"
            cameras_file = auto if auto.is_file() else None
        self.cameras_file = Path(cameras_file) if (cameras_file is not None and use_cameras) else None
        self._views: list[np.ndarray] | None = None

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.paths]

    def __len__(self) -> int:
        return len(self.paths)

    def views(self) -> list[np.ndarray]:
        """The decoded RGBA uint8 views ``(H_i, W_i, 4)`` (EXIF orientation applied)."""
        if self._views is None:
            self._views = [load_image(p) for p in self.paths]
        return self._views

    def cameras(self) -> Cameras | None:
        """The cameras at the decoded images' sizes, or None without a cameras file."""
        if self.cameras_file is None:
            return None
        cams = read_cameras_json(self.cameras_file, self.names)
        sizes = [(v.shape[1], v.shape[0]) for v in self.views()]
        return match_image_sizes(cams, sizes, self.names, self.cameras_file)

    def prepare(self, mask_mode: str = "auto", fill: float = DEFAULT_FILL, size: int = 224, background: int = 240) -> tuple[torch.Tensor, Cameras | None, dict[str, Any]]:
        """:func:`prepare_views` on this source's views and cameras."""
        cams = self.cameras()
        return prepare_views(self.views(), cams, mask_mode, fill, size, background, names=[str(p) for p in self.paths])
