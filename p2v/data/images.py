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
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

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


def load_image(path: str | os.PathLike, apply_exif: bool = True) -> np.ndarray:
    """Decode an image file into ``(H, W, 4)`` uint8 RGBA (alpha 255 where the file has none).

    Raises:
        P2VError: missing, empty, truncated, corrupt, non-image, too small (< 32 px a side)
        or too large (> 16384 px a side) files, with the path in the message.
    """
    path = Path(path)
    if not path.exists():
        raise P2VError("image not found", path)
    if path.is_dir():
        raise P2VError("is a folder, not an image", path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise P2VError(f"cannot read image ({e.strerror})", path) from None
    if size == 0:
        raise P2VError("not a readable image (the file is empty, 0 bytes)", path)
    try:
        with _allow_pixels(MAX_SIDE * MAX_SIDE), warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(path)
    except Image.DecompressionBombError:
        raise P2VError(f"image is too large (more than {MAX_SIDE}x{MAX_SIDE} pixels)", path) from None
    except PermissionError:
        raise P2VError("cannot read image (permission denied)", path) from None
    except Exception as e:  # noqa: BLE001 - Pillow raises many types for bad files
        raise P2VError(f"not a readable image ({type(e).__name__}: {e})", path) from None
    with img:
        w, h = img.size
        if w > MAX_SIDE or h > MAX_SIDE:
            raise P2VError(f"image is too large ({w}x{h} pixels; at most {MAX_SIDE} a side)", path)
        if min(w, h) < MIN_SIDE:
            raise P2VError(f"image is too small ({w}x{h} pixels; at least {MIN_SIDE} a side)", path)
        huge = max(w, h) > HUGE_SIDE
        if huge and img.format == "JPEG":
            # Let the JPEG decoder skip detail we would throw away (power-of-two reduction).
            img.draft(img.mode, (max(1, w * DOWNSCALE_TO // max(w, h)), max(1, h * DOWNSCALE_TO // max(w, h))))
        try:
            img.load()  # full decode: truncated files fail here
            if apply_exif:
                img = ImageOps.exif_transpose(img)
        except Exception as e:  # noqa: BLE001
            raise P2VError(f"not a readable image ({type(e).__name__}: {e})", path) from None
        if huge:
            ow, oh = img.size
            scale = DOWNSCALE_TO / max(ow, oh)
            if scale < 1:
                if img.mode not in ("RGB", "RGBA", "L", "LA"):
                    img = Image.fromarray(_to_rgba(img))
                img = img.resize((max(1, round(ow * scale)), max(1, round(oh * scale))), Image.Resampling.LANCZOS)
            msg = f"{path}: image is {w}x{h} pixels; downscaled to {img.size[0]}x{img.size[1]}"
            warnings.warn(msg, ImageTooLargeWarning, stacklevel=2)
            log.warning(msg)
        return _to_rgba(img)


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
