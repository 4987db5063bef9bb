"""User images of one object: a folder or a list of files, with optional ``cameras.json``.

This is the route for photos and renders that are not a data set. :func:`prepare_views`
makes them look like the network's training images:

1. a mask: the user's own mask file (``load_views(..., masks=DIR)``, ``mask_mode="file"``);
   the alpha channel if the image has transparency; otherwise, if the image border is one
   uniform colour (product shots, renders on white), everything far from that colour;
   optionally GrabCut (``mask_mode="grabcut"``); or no mask (``"none"``);
2. a square crop around the mask's bounding box with a margin, so that the object's longer
   side fills ``fill`` (default 0.75) of the frame: R2N2 objects span roughly 60–90 % of the
   frame after the 128-of-137 crop;
3. the uniform test background (240) outside the mask, resize to 224, normalise (as the
   official test preprocessing);
4. the cameras (if any) cropped and resized the same way.

Photos are decoded at a bounded working size (:func:`load_views`, :data:`~p2v.data.images.WORK_SIDE`
= 1024 px on the longer side): masks, crops and previews never touch a 48-megapixel array.
Where the object is so small that its crop has fewer working pixels than the network input,
that crop alone is decoded again from the file at the resolution it needs. Cameras given for
the full-size images are scaled to the working size (the scale is known, so without a warning).

``cameras.json`` (world → camera, docs/conventions.md)::

    {"cameras": [{"image": "a.png", "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                  "R": [[...], [...], [...]], "t": [tx, ty, tz], "width": W, "height": H}, ...]}

Entries are matched to images by file name; every image needs exactly one entry.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from calib.cameras import Cameras
from p2v.data.augment import CropBox, Preprocess, ViewGeometry, preprocess_masks, preprocess_views
from p2v.data.images import WORK_SIDE, LoadedImage, find_mask_file, fit_size, list_images, read_image, read_image_region, read_mask
from p2v.errors import P2VError

MASK_MODES = ("auto", "alpha", "uniform", "grabcut", "none", "file")
"""``file``: the alpha channel holds the user's own mask (put there by :func:`load_views`)."""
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


def match_image_sizes(
    cams: Cameras, sizes: Sequence[tuple[int, int]], names: Sequence[str], path: str | os.PathLike | None = None, warn: bool = True
) -> Cameras:
    """Cameras for images of the given ``(width, height)``: K rescaled where an image was
    resized proportionally (e.g. downscaled on load); P2VError where the aspect differs.
    ``warn=False``: the resize is known (the working size), say nothing."""
    K = cams.K.clone()
    size = cams.size.clone()
    for i, ((w, h), n) in enumerate(zip(sizes, names)):
        cw, ch = float(cams.size[i, 0]), float(cams.size[i, 1])
        if (cw, ch) == (w, h):
            continue
        sx, sy = w / cw, h / ch
        if abs(sx / sy - 1) > max(0.01, 1.0 / min(w, h)):  # a rounded side is off by half a pixel
            raise P2VError(f"camera for {Path(n).name} is for a {cw:g}x{ch:g} image, but the image is {w}x{h}", path)
        K[i, 0] *= sx
        K[i, 1] *= sy
        size[i] = torch.tensor([w, h], dtype=size.dtype)
        if warn and (w, h) != fit_size((round(cw), round(ch)), WORK_SIDE):  # not the working size p2v decodes at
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
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= 0.05 * areas.max()) + 1
    return fill_holes(np.isin(labels, keep))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every background region that does not reach the image border filled
    (as ``scipy.ndimage.binary_fill_holes``: background connected by edges), by OpenCV: SciPy's
    ndimage takes 0.3 s to import, a tenth of a one-photo reconstruction."""
    m = np.asarray(mask, bool)
    if m.size == 0:
        return m.copy()
    _, labels = cv2.connectedComponents((~m).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    return ~np.isin(labels, border[border > 0])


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
    if mode == "file":
        if not (rgba[..., 3] >= 128).any():
            raise P2VError("mask mode 'file' but the view's mask is empty", name)
        return rgba[..., 3].copy(), info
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


def load_views(
    paths: Sequence[str | os.PathLike], max_side: int | None = WORK_SIDE, masks: str | os.PathLike | None = None
) -> list[LoadedImage]:
    """Decode image files one at a time at the working size, with the user's masks if given.

    Args:
        paths: image files (:func:`p2v.data.images.list_images` expands folders).
        max_side: the longest side of the decoded views (None: full size, as
            :func:`~p2v.data.images.load_image`).
        masks: a folder of mask files (:func:`~p2v.data.images.find_mask_file`: ``photo.jpg.png``,
            ``photo.png`` or ``photo_mask.png``; any non-zero pixel is object). Each mask,
            area-averaged to its view's working size, replaces the view's alpha channel, and
            ``mask_mode="file"`` uses it.

    Returns:
        :class:`~p2v.data.images.LoadedImage` per path, ``rgba (h, w, 4)``.

    Raises:
        P2VError: an unreadable image; a missing, empty or unreadable mask, or one whose size
        has another aspect ratio than its image's.
    """
    files = [find_mask_file(masks, p) for p in paths] if masks is not None else [None] * len(paths)
    out = []
    for p, m in zip(paths, files):
        im = read_image(p, max_side=max_side)
        if m is not None:
            im.rgba[..., 3] = read_mask(m, im.original_size, im.size, Path(p).name, im.orientation)
            im.mask_file = m
        out.append(im)
    return out


def _finer_view(image: LoadedImage, alpha: np.ndarray, box: CropBox, size: int) -> tuple[np.ndarray, CropBox] | None:
    """The crop ``box`` of the working image re-decoded from the file with ≥ ``size`` pixels a side.

    Returns ``(view (k·H_box, k·W_box, 4), the box within it)`` for an integer ``k ≥ 2`` that
    the file's resolution allows, or None where the working image already has enough pixels.
    The mask is the working one, upsampled: it keeps the pixels of the masks and cameras that
    the rest of the pipeline uses for this view (the crop covers exactly the same region).
    """
    if image.path is None or box.width >= size:
        return None
    sx, sy = image.scale
    k = min(math.ceil(size / box.width), math.floor(1 / max(sx, sy)))
    if k < 2:
        return None
    w, h = image.size
    x0, y0 = max(box.left, 0), max(box.top, 0)
    x1, y1 = min(box.left + box.width, w), min(box.top + box.height, h)
    if x1 <= x0 or y1 <= y0:
        return None
    region = (x0 / sx, y0 / sy, min(x1 / sx, image.original_size[0]), min(y1 / sy, image.original_size[1]))
    part = read_image_region(image, region, ((x1 - x0) * k, (y1 - y0) * k))
    part[..., 3] = cv2.resize(alpha[y0:y1, x0:x1], (part.shape[1], part.shape[0]), interpolation=cv2.INTER_LINEAR)
    view = np.zeros((box.height * k, box.width * k, 4), np.uint8)
    oy, ox = (y0 - box.top) * k, (x0 - box.left) * k
    view[oy : oy + part.shape[0], ox : ox + part.shape[1]] = part
    return view, CropBox(0, 0, box.width * k, box.height * k)


def prepare_views(
    rgba_list: Sequence[np.ndarray | LoadedImage],
    cameras: Cameras | None = None,
    mask_mode: str = "auto",
    fill: float = DEFAULT_FILL,
    size: int = 224,
    background: int = 240,
    names: Sequence[str] | None = None,
    return_masks: bool = False,
) -> tuple[torch.Tensor, Cameras | None, dict[str, Any]] | tuple[torch.Tensor, Cameras | None, dict[str, Any], torch.Tensor]:
    """Turn user views (RGBA uint8 ``(H_i, W_i, 4)``, sizes may differ) into network input.

    Views may be arrays or :class:`~p2v.data.images.LoadedImage` (from :func:`load_views`):
    then ``cameras`` are for the original images' sizes (scaled to the working size here), and
    the crop of an object too small for the working size is re-decoded finer from the file.

    Returns:
        ``(images (V, 3, size, size) float32, cameras of those images or None, info)``, and
        with ``return_masks`` also ``masks (V, 1, size, size)`` float32 in [0, 1]: the
        silhouettes through the same crop and resize (the calibrated route's mask input).
        ``info["views"]`` holds per view the mask mode used (``file``, ``alpha``,
        ``uniform``, ``grabcut`` or ``none``), the object bbox, the crop box (working
        pixels), the working and original image sizes and notes (e.g. the object touches
        the image border and may be cut off).
    """
    if not len(rgba_list):
        raise P2VError("no views given")
    if not 0 < fill <= 1:
        raise P2VError(f"fill must be in (0, 1], got {fill}")
    if names is None:
        names = [str(v.path) if isinstance(v, LoadedImage) and v.path is not None else f"view {i}" for i, v in enumerate(rgba_list)]
    names = list(names)
    if cameras is not None and len(cameras) != len(rgba_list):
        raise P2VError(f"{len(cameras)} cameras for {len(rgba_list)} views")
    cfg = Preprocess(train=False, crop_fraction=None, size=size, test_background=(background,) * 3)
    images, boxes, infos, masks = [], [], [], []
    for i, item in enumerate(rgba_list):
        loaded = item if isinstance(item, LoadedImage) else None
        rgba = item.rgba if loaded is not None else item
        if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
            raise ValueError(f"views must be (H, W, 4) uint8 RGBA, got {rgba.shape} {rgba.dtype}")
        alpha, info = compute_alpha(rgba, mask_mode, names[i])
        box, binfo = object_crop(alpha, fill if info["mask_mode"] != "none" else 1.0)
        info.update(binfo)
        if binfo["touches_border"]:
            info["note"] = "the object touches the image border and may be cut off"
        view = rgba.copy()
        view[..., 3] = alpha
        finer = _finer_view(loaded, alpha, box, size) if loaded is not None else None
        if finer is not None:
            x, _ = preprocess_views(finer[0][None], cfg, box=finer[1])
            info["crop_decoded_at"] = [finer[1].width, finer[1].height]
        else:
            x, _ = preprocess_views(view[None], cfg, box=box)
        images.append(x)
        if return_masks:
            masks.append(preprocess_masks(view[None], ViewGeometry(box.as_tensor()[None], (size, size), torch.zeros(1, dtype=torch.bool))))
        boxes.append(box.as_tensor())
        info.update(name=names[i], crop=[box.left, box.top, box.width, box.height], object_fraction=_fraction(alpha, box), image_size=[rgba.shape[1], rgba.shape[0]])
        if loaded is not None:
            info["original_size"] = list(loaded.original_size)
            if loaded.mask_file is not None:
                info["mask_file"] = str(loaded.mask_file)
        infos.append(info)
    out_cams = None
    if cameras is not None:
        c = torch.stack(boxes).to(cameras.K.dtype)
        sizes = [(int(r.shape[1]), int(r.shape[0])) for r in rgba_list]
        if all(isinstance(r, LoadedImage) for r in rgba_list):
            cams = match_image_sizes(cameras, [r.original_size for r in rgba_list], names)
            cams = match_image_sizes(cams, sizes, names, warn=False)
        else:
            cams = match_image_sizes(cameras, sizes, names)
        out_cams = cams.cropped(c[:, 0], c[:, 1], c[:, 2], c[:, 3]).resized(size, size)
    info_all = {"views": infos, "size": size, "fill": fill, "background": background}
    if return_masks:
        return torch.cat(images), out_cams, info_all, torch.cat(masks)
    return torch.cat(images), out_cams, info_all


def _fraction(alpha: np.ndarray, box: CropBox) -> float:
    """The object's longer bbox side over the crop side."""
    ys, xs = np.nonzero(alpha >= 128)
    if xs.size == 0:
        return 0.0
    return float(max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) / box.width)


class ImageFolderSource:
    """Images of one object: files and/or folders, with cameras from ``cameras_file``
    (default: ``cameras.json`` in the one folder given, if present; ``use_cameras=False``
    ignores it). ``max_side`` decodes at that working size, ``masks`` reads the user's mask
    files from that folder (:func:`load_views`).
    """

    def __init__(
        self,
        paths: str | os.PathLike | Iterable[str | os.PathLike],
        cameras_file: str | os.PathLike | None = None,
        use_cameras: bool = True,
        max_side: int | None = None,
        masks: str | os.PathLike | None = None,
    ):
        items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        self.paths = list_images(items)
        if cameras_file is None and use_cameras and len(items) == 1 and Path(items[0]).is_dir():
            auto = Path(items[0]) / "cameras.json"
            cameras_file = auto if auto.is_file() else None
        self.cameras_file = Path(cameras_file) if (cameras_file is not None and use_cameras) else None
        self.max_side = max_side
        self.masks = masks
        self._loaded: list[LoadedImage] | None = None

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.paths]

    def __len__(self) -> int:
        return len(self.paths)

    def loaded(self) -> list[LoadedImage]:
        """The decoded views with their original sizes (:func:`load_views`)."""
        if self._loaded is None:
            self._loaded = load_views(self.paths, self.max_side, self.masks)
        return self._loaded

    def views(self) -> list[np.ndarray]:
        """The decoded RGBA uint8 views ``(H_i, W_i, 4)`` (EXIF orientation applied)."""
        return [im.rgba for im in self.loaded()]

    def cameras(self) -> Cameras | None:
        """The cameras at the decoded images' sizes, or None without a cameras file."""
        if self.cameras_file is None:
            return None
        cams = read_cameras_json(self.cameras_file, self.names)
        loaded = self.loaded()
        if self.max_side is not None:
            cams = match_image_sizes(cams, [im.original_size for im in loaded], self.names, self.cameras_file)
            return match_image_sizes(cams, [im.size for im in loaded], self.names, self.cameras_file, warn=False)
        return match_image_sizes(cams, [im.size for im in loaded], self.names, self.cameras_file)

    def prepare(self, mask_mode: str = "auto", fill: float = DEFAULT_FILL, size: int = 224, background: int = 240) -> tuple[torch.Tensor, Cameras | None, dict[str, Any]]:
        """:func:`prepare_views` on this source's views and cameras."""
        cams = self.cameras()
        if self.masks is not None and mask_mode == "auto":
            mask_mode = "file"
        return prepare_views(self.views(), cams, mask_mode, fill, size, background, names=[str(p) for p in self.paths])
