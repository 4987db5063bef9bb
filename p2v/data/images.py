"""Reading user images robustly: every readable image becomes ``(H, W, 4)`` uint8 RGBA.

The networks only ever see RGBA uint8 views produced here (or by the lean R2N2 reader in
:mod:`p2v.data.r2n2`, which falls back to :func:`load_image`). What this module promises:

* EXIF orientation is applied (phone photos come out upright), unless ``apply_exif=False``
  (annotated data sets such as Pix3D give boxes in the stored pixel grid).
* Every Pillow mode is converted with its meaning kept: ``1``/``L``/``LA``/``P``/``PA``
  (palette transparency becomes alpha), ``RGB``/``RGBA``/``CMYK``/``YCbCr``/``LAB``/``HSV``,
  16-bit ``I;16*`` and 32-bit ``I`` (read as 16-bit data: ``value / 257``), float ``F``
  (``[0, 1]`` scaled to ``[0, 255]`` when its maximum is at most 1, otherwise clipped).
* The whole file is decoded (``img.load()``), so a truncated file fails here and not as a
  half-grey image in a batch; ``ImageFile.LOAD_TRUNCATED_IMAGES`` is never set.
* Zero-byte, truncated, corrupt or non-image files, and images under :data:`MIN_SIDE`
  pixels a side, raise :class:`~p2v.errors.P2VError` naming the file.
* Images over :data:`HUGE_SIDE` pixels a side are decoded (up to :data:`MAX_SIDE` a side,
  beyond Pillow's default decompression-bomb limit) and downscaled to at most
  :data:`DOWNSCALE_TO` pixels a side with a warning; larger ones are refused.
* ``max_side`` (:func:`read_image`; :data:`WORK_SIDE` for ``p2v reconstruct``) decodes at a
  bounded working size: JPEGs through the decoder's DCT scaling (``Image.draft``: a 48-megapixel
  photo is decoded at 1/4 or 1/8 of its side, never at full size), other formats decoded and
  area-averaged. :class:`LoadedImage` keeps the original size, so cameras and crops can be
  mapped back, and :func:`read_image_region` re-decodes one region finer where that matters.
* :func:`find_mask_file` and :func:`read_mask` read the user's own masks (PNG, any non-zero
  pixel is object) at the size of the image they belong to, the rules of :func:`p2v.api.load_masks`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from p2v.errors import P2VError

log = logging.getLogger(__name__)

MIN_SIDE = 32
"""Images smaller than this on either side are refused (nothing to reconstruct from)."""
HUGE_SIDE = 8192
"""Images larger than this on either side are downscaled after decoding."""
DOWNSCALE_TO = 4096
"""The longest side of a downscaled huge image."""
MAX_SIDE = 16384
"""Images larger than this on either side are refused before decoding."""
WORK_SIDE = 1024
"""The longest side user photos are decoded to for masks, crops and previews (``p2v reconstruct``)."""

FOLDER_EXTENSIONS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
"""What a folder expands to (case-insensitive)."""
FILE_EXTENSIONS = FOLDER_EXTENSIONS + (".tif", ".tiff", ".gif")
"""What may be named explicitly."""

# Pillow's decompression-bomb check reads a module global at Image.open time; raise it only
# around our own open() so other code in the process keeps Pillow's default protection.
_BOMB_LOCK = threading.Lock()


@contextlib.contextmanager
def _allow_pixels(n: int) -> Iterator[None]:
    with _BOMB_LOCK:
        old = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = max(n, old or 0)
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS = old


class ImageTooLargeWarning(UserWarning):
    """A huge image was downscaled on load."""


def _to_rgba(img: Image.Image) -> np.ndarray:
    """Convert a decoded Pillow image of any mode to ``(H, W, 4)`` uint8 RGBA."""
    mode = img.mode
    if mode in ("RGB", "L", "I;16", "I") and "transparency" in img.info:
        # A colour key (PNG tRNS chunk): pixels of that colour are transparent.
        if mode in ("I;16", "I"):
            a = np.asarray(img)
            rgba = _grey_to_rgba(_sixteen_to_eight(a))
            rgba[..., 3] = np.where(a == img.info["transparency"], 0, 255)
            return rgba
        return np.asarray(img.convert("RGBA"), dtype=np.uint8).copy()
    if mode == "RGBA":
        return np.asarray(img, dtype=np.uint8).copy()
    if mode == "RGB":
        rgb = np.asarray(img, dtype=np.uint8)
        return np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    if mode in ("P", "PA", "LA", "La", "RGBa", "L", "1"):
        # Pillow maps palette transparency ('transparency' in info, or an RGBA palette) to alpha.
        return np.asarray(img.convert("RGBA"), dtype=np.uint8).copy()
    if mode.startswith("I;16") or mode == "I":
        # 16-bit grey (PNG, TIFF): keep the range, drop the low byte (round to nearest).
        return _grey_to_rgba(_sixteen_to_eight(np.asarray(img)))
    if mode == "F":
        a = np.asarray(img, dtype=np.float64)
        a = np.where(np.isfinite(a), a, 0.0)
        if a.size and a.max() <= 1.0:
            a = a * 255.0
        return _grey_to_rgba(np.clip(np.round(a), 0, 255).astype(np.uint8))
    # CMYK (incl. Adobe-inverted JPEGs, handled by Pillow's decoder), YCbCr, LAB, HSV, ...
    return _to_rgba(img.convert("RGB"))


def _sixteen_to_eight(a: np.ndarray) -> np.ndarray:
    return np.clip(np.round(a.astype(np.float64) / 257.0), 0, 255).astype(np.uint8)


def _grey_to_rgba(grey: np.ndarray) -> np.ndarray:
    out = np.empty(grey.shape + (4,), np.uint8)
    out[..., :3] = grey[..., None]
    out[..., 3] = 255
    return out


@dataclass
class LoadedImage:
    """A decoded image at its working size, and the full-size image it stands for.

    Attributes:
        rgba: ``(h, w, 4)`` uint8 at the working size (EXIF orientation applied).
        path: the file it was read from (None for arrays given directly).
        original_size: ``(W, H)`` of the full image as displayed (EXIF orientation applied).
        decoded_size: ``(w', h')`` the decoder produced (JPEG draft reduction) before the
            final resize, in the stored orientation.
        orientation: the EXIF orientation that was applied (1: none).
        mask_file: the user's mask file whose mask is in ``rgba[..., 3]`` (None: no mask file).
    """

    rgba: np.ndarray
    path: Path | None = None
    original_size: tuple[int, int] = (0, 0)
    decoded_size: tuple[int, int] = (0, 0)
    orientation: int = 1
    mask_file: Path | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(w, h)`` of :attr:`rgba`."""
        return int(self.rgba.shape[1]), int(self.rgba.shape[0])

    @property
    def scale(self) -> tuple[float, float]:
        """``(sx, sy)``: working pixels per original pixel (1 where nothing was downscaled)."""
        (w, h), (ow, oh) = self.size, self.original_size
        return (w / ow if ow else 1.0), (h / oh if oh else 1.0)

    @property
    def shape(self) -> tuple[int, ...]:
        """The shape of :attr:`rgba` (so size look-ups work on arrays and loaded images alike)."""
        return tuple(self.rgba.shape)


_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}
"""EXIF orientation → the transpose that shows the image upright (as ``ImageOps.exif_transpose``)."""


def _check_file(path: Path, what: str = "image") -> None:
    if not path.exists():
        raise P2VError(f"{what} not found", path)
    if path.is_dir():
        raise P2VError(f"is a folder, not an {what}", path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise P2VError(f"cannot read {what} ({e.strerror})", path) from None
    if size == 0:
        raise P2VError(f"not a readable {what} (the file is empty, 0 bytes)", path)


def _open(path: Path, what: str = "image") -> Image.Image:
    """``Image.open`` with the project's size limits and one-line errors (nothing decoded yet)."""
    _check_file(path, what)
    try:
        with _allow_pixels(MAX_SIDE * MAX_SIDE), warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(path)
    except Image.DecompressionBombError:
        raise P2VError(f"{what} is too large (more than {MAX_SIDE}x{MAX_SIDE} pixels)", path) from None
    except PermissionError:
        raise P2VError(f"cannot read {what} (permission denied)", path) from None
    except Exception as e:  # noqa: BLE001 - Pillow raises many types for bad files
        raise P2VError(f"not a readable {what} ({type(e).__name__}: {e})", path) from None
    w, h = img.size
    if w > MAX_SIDE or h > MAX_SIDE:
        img.close()
        raise P2VError(f"{what} is too large ({w}x{h} pixels; at most {MAX_SIDE} a side)", path)
    if min(w, h) < MIN_SIDE:
        img.close()
        raise P2VError(f"{what} is too small ({w}x{h} pixels; at least {MIN_SIDE} a side)", path)
    return img


def _orientation(img: Image.Image) -> int:
    try:
        o = int(img.getexif().get(0x0112, 1) or 1)
    except Exception:  # noqa: BLE001 - a broken EXIF block is no reason to refuse the pixels
        return 1
    return o if o in _TRANSPOSE else 1


def _displayed(size: tuple[int, int], orientation: int) -> tuple[int, int]:
    """The size of a stored ``(w, h)`` image once its EXIF orientation is applied."""
    return (size[1], size[0]) if orientation in (5, 6, 7, 8) else size


def fit_size(size: tuple[int, int], max_side: int) -> tuple[int, int]:
    """``(w, h)`` scaled so that the longer side is ``max_side`` (unchanged if already within),
    but the shorter side not below :data:`MIN_SIDE` (long, thin images keep their short side)."""
    w, h = size
    s = max(max_side / max(w, h), min(1.0, MIN_SIDE / min(w, h)))
    if s >= 1:
        return w, h
    return max(1, round(w * s)), max(1, round(h * s))


def _shrink(img: Image.Image, size: tuple[int, int], resample: Image.Resampling = Image.Resampling.BOX) -> Image.Image:
    """Resize to ``size`` in a mode Pillow resamples with its meaning kept (odd modes → RGBA first)."""
    if img.size == size:
        return img
    if img.mode not in ("RGB", "RGBA", "L", "LA") or "transparency" in img.info:
        img = Image.fromarray(_to_rgba(img))  # a colour key would not survive resampling
    return img.resize(size, resample)  # RGBA/LA: Pillow resamples premultiplied by alpha


def read_image(path: str | os.PathLike, apply_exif: bool = True, max_side: int | None = None) -> LoadedImage:
    """Decode an image file into :class:`LoadedImage` (``rgba (h, w, 4)`` uint8 plus its sizes).

    ``max_side``: decode to at most this many pixels on the longer side (the working size;
    no warning, it was asked for). JPEGs are decoded through the decoder's DCT scaling to the
    smallest power-of-two reduction that is still at least that large, then area-averaged to
    it; the result is what a full decode followed by an area resize would give, within a grey
    level or two, at a fraction of the time and memory. Without ``max_side`` images over
    :data:`HUGE_SIDE` a side are downscaled to :data:`DOWNSCALE_TO` with a warning.

    Raises:
        P2VError: missing, empty, truncated, corrupt, non-image, too small (< 32 px a side)
        or too large (> 16384 px a side) files, with the path in the message.
    """
    path = Path(path)
    if max_side is not None and max_side < MIN_SIDE:
        raise P2VError(f"the working size must be at least {MIN_SIDE} pixels, got {max_side}")
    img = _open(path)
    with img:
        w, h = img.size
        orientation = _orientation(img) if apply_exif else 1
        original = _displayed((w, h), orientation)
        huge = max(w, h) > HUGE_SIDE
        target = max_side if max_side is not None else (DOWNSCALE_TO if huge else None)
        out_size = fit_size(original, target) if target is not None else original
        if out_size != original and img.format == "JPEG":
            # The decoder skips the detail we would throw away (reduction by 1/2, 1/4 or 1/8).
            stored = _displayed(out_size, orientation)
            img.draft(img.mode, (math.ceil(stored[0]), math.ceil(stored[1])))
        try:
            img.load()  # full decode: truncated files fail here
            decoded = img.size
            if orientation != 1:
                img = img.transpose(_TRANSPOSE[orientation])
        except Exception as e:  # noqa: BLE001
            raise P2VError(f"not a readable image ({type(e).__name__}: {e})", path) from None
        if out_size != img.size:
            if max_side is None:
                img = _shrink(img, out_size, Image.Resampling.LANCZOS)
                msg = f"{path}: image is {w}x{h} pixels; downscaled to {img.size[0]}x{img.size[1]}"
                warnings.warn(msg, ImageTooLargeWarning, stacklevel=3)
                log.warning(msg)
            else:
                img = _shrink(img, out_size)
        return LoadedImage(_to_rgba(img), path, original, decoded, orientation)


def load_image(path: str | os.PathLike, apply_exif: bool = True, max_side: int | None = None) -> np.ndarray:
    """Decode an image file into ``(H, W, 4)`` uint8 RGBA (alpha 255 where the file has none).

    ``max_side``: at most this many pixels on the longer side (see :func:`read_image`).

    Raises:
        P2VError: missing, empty, truncated, corrupt, non-image, too small (< 32 px a side)
        or too large (> 16384 px a side) files, with the path in the message.
    """
    return read_image(path, apply_exif, max_side).rgba


def read_image_region(image: LoadedImage, region: tuple[float, float, float, float], size: tuple[int, int]) -> np.ndarray:
    """The part ``region = (x0, y0, x1, y1)`` of the full-size image, as ``(size[1], size[0], 4)`` uint8 RGBA.

    ``region`` is in the original (displayed) image's pixels and must lie inside it. The
    file is decoded again at the coarsest JPEG reduction that still has ``size`` pixels over
    the region (a full decode for other formats), then the region is area-averaged (or
    interpolated, if the file has fewer pixels there) to ``size``. For crops of small objects
    in large photos, where the working image has fewer pixels than the network input.
    """
    if image.path is None:
        raise ValueError("read_image_region needs an image read from a file")
    x0, y0, x1, y1 = region
    W, H = image.original_size
    if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
        raise ValueError(f"region {region} is not inside the {W}x{H} image")
    img = _open(image.path)
    with img:
        sw, sh = img.size
        need = max(size[0] / (x1 - x0), size[1] / (y1 - y0))  # output pixels per original pixel
        if img.format == "JPEG" and need < 1:
            img.draft(img.mode, (math.ceil(sw * need), math.ceil(sh * need)))
        try:
            img.load()
            if image.orientation != 1:
                img = img.transpose(_TRANSPOSE[image.orientation])
        except Exception as e:  # noqa: BLE001
            raise P2VError(f"not a readable image ({type(e).__name__}: {e})", image.path) from None
        fx, fy = img.size[0] / W, img.size[1] / H
        box = (x0 * fx, y0 * fy, min(x1 * fx, img.size[0]), min(y1 * fy, img.size[1]))
        if img.mode not in ("RGB", "RGBA", "L", "LA") or "transparency" in img.info:
            img = Image.fromarray(_to_rgba(img))
        shrink = (box[2] - box[0]) > size[0]
        out = img.resize(size, Image.Resampling.BOX if shrink else Image.Resampling.BILINEAR, box=box)
        return _to_rgba(out)


# ---------------------------------------------------------------- the user's own masks

def find_mask_file(mask_dir: str | os.PathLike, image: str | os.PathLike) -> Path:
    """The mask of ``image`` in the folder ``mask_dir``.

    Tried in this order: the same file name (``masks/a.png`` for ``a.png``), the same stem with
    any image extension (``masks/a.png`` for ``a.jpg``; the first by name if there are
    several), COLMAP's ``<name>.png`` (``masks/a.jpg.png``). Hidden files are skipped.

    Raises:
        P2VError: the folder is missing, or holds no mask for this image.
    """
    folder = Path(mask_dir)
    if not folder.is_dir():
        raise P2VError("mask folder not found" if not folder.exists() else "not a folder (give a folder of mask images, matched to the images by name)", folder)
    files = sorted(q for q in folder.iterdir() if q.is_file() and not q.name.startswith("."))
    name, stem = Path(image).name, Path(image).stem
    for q in files:
        if q.name == name:
            return q
    for q in files:
        if q.stem == stem and q.suffix.lower() in FILE_EXTENSIONS:
            return q
    for q in files:
        if q.name == f"{name}.png":
            return q
    raise P2VError(f"no mask for {name} (looked for {name}, {stem}.* and {name}.png)", folder)


def _mask_object(img: Image.Image) -> np.ndarray:
    """``(H, W)`` bool: any non-zero pixel is object; for a cut-out with transparency, its alpha ≥ 128."""
    if img.mode in ("1", "L", "I", "I;16", "I;16B", "I;16L", "I;16N", "F"):
        a = np.asarray(img)
        return np.asarray(np.nan_to_num(a) > 0) if img.mode == "F" else np.asarray(a != 0)
    rgba = _to_rgba(img)
    alpha = rgba[..., 3]
    if (alpha < 128).mean() > 0.001:
        return alpha >= 128
    return rgba[..., :3].any(axis=-1)


def read_mask(path: str | os.PathLike, image_size: tuple[int, int], out_size: tuple[int, int] | None = None, image_name: str = "the image", orientation: int = 1) -> np.ndarray:
    """A mask file → ``(h, w)`` uint8 alpha at ``out_size`` (255 object, 0 background, soft at the edges).

    Args:
        path: a mask image (PNG: a lossy JPEG's noise would count as object); any non-zero
            pixel is object (a cut-out with transparency: its alpha ≥ 128).
        image_size: ``(W, H)`` of the image it belongs to, as displayed (EXIF applied).
        out_size: ``(w, h)`` of the alpha wanted (default ``image_size``); the mask is
            area-averaged to it.
        orientation: the image's EXIF orientation: a mask of the image's *stored* size (made
            by a tool that ignored the orientation) is turned the same way.

    Raises:
        P2VError: unreadable, empty (no object pixel), or of another size than the image
        whose aspect ratio differs (a mask of the same aspect ratio is resized).
    """
    path = Path(path)
    img = _open(path, "mask")
    with img:
        try:
            img.load()
        except Exception as e:  # noqa: BLE001
            raise P2VError(f"not a readable mask ({type(e).__name__}: {e})", path) from None
        obj = _mask_object(img)
    if not obj.any():
        raise P2VError(f"mask of {image_name} is empty (no non-zero pixel marks the object)", path)
    W, H = image_size
    mh, mw = obj.shape
    if (mw, mh) != (W, H) and orientation in (5, 6, 7, 8) and (mw, mh) == (H, W):
        obj = np.asarray(Image.fromarray(obj).transpose(_TRANSPOSE[orientation]))
        mh, mw = obj.shape
    if (mw, mh) != (W, H) and abs((mw / mh) / (W / H) - 1) > 0.01:
        raise P2VError(f"mask is {mw}x{mh} pixels but {image_name} is {W}x{H} (another aspect ratio); a mask must have its image's size or aspect ratio", path)
    ow, oh = out_size or image_size
    m = obj.astype(np.uint8) * 255
    if (mw, mh) != (ow, oh):
        import cv2

        m = cv2.resize(m, (ow, oh), interpolation=cv2.INTER_AREA if mw > ow else cv2.INTER_LINEAR)
    if not (m >= 128).any():
        raise P2VError(f"mask of {image_name} marks only {int(obj.sum())} pixel(s), nothing at the working size {ow}x{oh}", path)
    return m


def _is_image_name(p: Path, exts: tuple[str, ...]) -> bool:
    return p.suffix.lower() in exts and not p.name.startswith(".")


def list_images(paths_or_folders: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Expand files and folders into a list of image paths.

    A folder becomes its ``*.png *.jpg *.jpeg *.webp *.bmp`` files (any case, not recursive,
    hidden files such as macOS ``._name.png`` skipped), sorted by name; files are kept in
    the order given. Duplicates are dropped.

    Raises:
        P2VError: nothing given, a missing path, a folder without images, or a file whose
        extension is not an image extension.
    """
    if isinstance(paths_or_folders, (str, os.PathLike)):
        paths_or_folders = [paths_or_folders]
    items = [Path(p) for p in paths_or_folders]
    if not items:
        raise P2VError("no images given")
    out: list[Path] = []
    for p in items:
        if p.is_dir():
            found = sorted((q for q in p.iterdir() if q.is_file() and _is_image_name(q, FOLDER_EXTENSIONS)), key=lambda q: q.name)
            if not found:
                raise P2VError(f"folder has no images ({', '.join('*' + e for e in FOLDER_EXTENSIONS)})", p)
            out.extend(found)
        elif p.is_file():
            if p.suffix.lower() not in FILE_EXTENSIONS:
                raise P2VError(f"not an image file name (expected one of {', '.join(FILE_EXTENSIONS)})", p)
            out.append(p)
        else:
            raise P2VError("no such file or folder", p)
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique
