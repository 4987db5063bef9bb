"""The official Pix2Vox image preprocessing, as small functions on all views of a sample.

Input: the RGBA uint8 views of one sample, ``(V, H, W, 4)``. Output: float32 tensors
``(V, 3, S, S)`` (S = 224) fed to the encoder, and a :class:`ViewGeometry` saying what the
crop, resize and flips did to pixel coordinates, so the cameras can follow
(``geometry.apply(cameras)``; docs/conventions.md, "Cameras").

Training, in the official order (FACTS §2; hzxie/Pix2Vox ``utils/data_transforms.py``):

1. crop (R2N2: the centre 128 of 137 pixels; generally a :class:`CropBox`),
2. background: a random uniform colour, each channel in [225, 255], where the object is not,
3. resize to 224 × 224,
4. colour jitter: brightness, contrast, saturation factors in [0.6, 1.4], applied in a random
   order, the same factors and order for every view of the sample,
5. PCA lighting noise (AlexNet's eigenvalues/eigenvectors), std 0.1, same for all views,
6. normalise with mean 0.5, std 0.5,
7. random horizontal flip, independently per view (as the official code),
8. random permutation of the RGB channels, the same for all views.

Testing: centre crop, background 240, resize, normalise.

Deliberate differences from the official code, and why:

* The background is alpha-composited, ``a·rgb + (1 − a)·bg`` with ``a`` in [0, 1], before
  resizing. The official code resizes RGBA first and replaces only pixels whose alpha is
  exactly 0, which leaves the anti-aliased rim blended with the renderer's black. Compositing
  first is the same as resizing premultiplied colour, so edges blend with the background.
* Channels are RGB (the official code feeds OpenCV's BGR). The network is trained here, so
  only consistency matters, and user photos arrive as RGB.
* Values are not clipped after jitter and noise (as the official code); ``clamp=True`` clips
  to [0, 1] before normalising.

Horizontal flips and cameras: a flipped view is the mirror image ``u' = W − u``. The camera
that sees it is ``K' = [[−fx, −s, W − cx], [0, fy, cy], [0, 0, 1]]`` with R, t unchanged
(:func:`flip_cameras`): R stays a rotation, K has a negative focal in x, and projection stays
exact (``calib.project_points`` is linear in K). The world is *not* mirrored, so the voxel
target is unchanged; for the uncalibrated route a flipped view looks like a mirrored object,
which the official code accepts as augmentation. Set ``flip=False`` to disable it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from calib.cameras import Cameras

# AlexNet's PCA of ImageNet RGB pixels (Krizhevsky et al. 2012), as the official code uses.
PCA_EIGVALS = (0.2175, 0.0188, 0.0045)
PCA_EIGVECS = ((-0.5675, 0.7192, 0.4009), (-0.5808, -0.0045, -0.8140), (-0.5836, -0.6948, 0.4203))
# ITU-R 601 luma, the grey the official colour jitter blends with.
LUMA = (0.299, 0.587, 0.114)
R2N2_CROP_FRACTION = 128 / 137


@dataclass(frozen=True)
class CropBox:
    """An integer pixel box ``[left, left+width) × [top, top+height)``; may extend past the image
    (the outside is transparent, so it becomes background)."""

    left: int
    top: int
    width: int
    height: int

    @staticmethod
    def centre(image_width: int, image_height: int, crop_width: int, crop_height: int) -> "CropBox":
        """The official centre crop: offset ``(W − w) // 2``; the whole image if it is not larger."""
        if image_width > crop_width and image_height > crop_height:
            return CropBox((image_width - crop_width) // 2, (image_height - crop_height) // 2, crop_width, crop_height)
        return CropBox(0, 0, image_width, image_height)

    @staticmethod
    def square_around(x0: float, y0: float, x1: float, y1: float, fill: float = 1.0) -> "CropBox":
        """The square centred on the box ``[x0, x1] × [y0, y1]`` whose side is
        ``max(x1 − x0, y1 − y0) / fill`` (``fill = 1``: the official Pix3D crop)."""
        side = max(x1 - x0, y1 - y0, 1.0) / fill
        side_i = max(1, int(math.ceil(side)))
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        return CropBox(int(math.floor(cx - side_i / 2)), int(math.floor(cy - side_i / 2)), side_i, side_i)

    def as_tensor(self) -> torch.Tensor:
        return torch.tensor([self.left, self.top, self.width, self.height], dtype=torch.float32)


@dataclass(frozen=True)
class Preprocess:
    """Configuration of :func:`preprocess_views` (defaults: the official Pix2Vox values).

    ``crop_fraction`` is the centre crop's side over the image side (R2N2: 128/137, i.e. the
    centre 128 pixels of a 137-pixel render; other sizes keep the same fraction); ``None``
    keeps the whole image.
    """

    train: bool = False
    crop_fraction: float | None = R2N2_CROP_FRACTION
    size: int = 224
    train_background: tuple[tuple[int, int], tuple[int, int], tuple[int, int]] = ((225, 255), (225, 255), (225, 255))
    test_background: tuple[int, int, int] = (240, 240, 240)
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    noise_std: float = 0.1
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    flip: bool = True
    permute_rgb: bool = True
    clamp: bool = False

    def crop_box(self, image_width: int, image_height: int) -> CropBox:
        if self.crop_fraction is None:
            return CropBox(0, 0, image_width, image_height)
        return CropBox.centre(image_width, image_height, round(image_width * self.crop_fraction), round(image_height * self.crop_fraction))


@dataclass
class AugmentParams:
    """The random draws for one sample (fixed values make the pipeline deterministic).

    ``background`` (3,) in [0, 1]; ``jitter`` (brightness, contrast, saturation) factors;
    ``jitter_order`` a permutation of (0, 1, 2); ``lighting`` (3,) the PCA coefficients;
    ``flips`` (V,) bool; ``channel_perm`` a permutation of (0, 1, 2).
    """

    background: np.ndarray
    jitter: tuple[float, float, float] = (1.0, 1.0, 1.0)
    jitter_order: tuple[int, int, int] = (0, 1, 2)
    lighting: np.ndarray = field(default_factory=lambda: np.zeros(3))
    flips: np.ndarray | None = None
    channel_perm: tuple[int, int, int] = (0, 1, 2)


@dataclass
class ViewGeometry:
    """What preprocessing did to pixel coordinates: crop ``(V, 4)`` as (left, top, width,
    height) in input pixels, the output ``size`` (W, H), and horizontal ``flipped`` ``(V,)``."""

    crop: torch.Tensor
    size: tuple[int, int]
    flipped: torch.Tensor

    def apply(self, cameras: Cameras) -> Cameras:
        """The cameras of the preprocessed views, from the cameras of the input views."""
        c = self.crop.to(cameras.K.dtype)
        cams = cameras.cropped(c[:, 0], c[:, 1], c[:, 2], c[:, 3]).resized(self.size[0], self.size[1])
        return flip_cameras(cams, self.flipped) if bool(self.flipped.any()) else cams


def sample_params(cfg: Preprocess, n_views: int, rng: np.random.Generator) -> AugmentParams:
    """Draw the random parameters of one training sample (test mode: the fixed ones)."""
    if not cfg.train:
        return AugmentParams(np.asarray(cfg.test_background, np.float64) / 255.0, flips=np.zeros(n_views, bool))
    bg = np.array([rng.integers(lo, hi + 1) for lo, hi in cfg.train_background], np.float64) / 255.0
    jitter = tuple(float(1 + rng.uniform(-d, d)) for d in (cfg.brightness, cfg.contrast, cfg.saturation))
    order = tuple(int(i) for i in rng.permutation(3))
    lighting = rng.normal(0.0, cfg.noise_std, 3) if cfg.noise_std > 0 else np.zeros(3)
    flips = rng.integers(0, 2, n_views).astype(bool) if cfg.flip else np.zeros(n_views, bool)
    perm = tuple(int(i) for i in rng.permutation(3)) if cfg.permute_rgb else (0, 1, 2)
    return AugmentParams(bg, jitter, order, lighting, flips, perm)


# ---------------------------------------------------------------- the steps


def crop_views(views: np.ndarray, box: CropBox) -> np.ndarray:
    """Crop ``(V, H, W, C)`` views to ``box``; pixels outside the image are zero (transparent)."""
    v, h, w, c = views.shape
    x0, y0, x1, y1 = box.left, box.top, box.left + box.width, box.top + box.height
    if x0 >= 0 and y0 >= 0 and x1 <= w and y1 <= h:
        return views[:, y0:y1, x0:x1]
    out = np.zeros((v, box.height, box.width, c), views.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        out[:, sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = views[:, sy0:sy1, sx0:sx1]
    return out


def composite_background(views: np.ndarray | torch.Tensor, background: np.ndarray | tuple) -> torch.Tensor:
    """RGBA uint8 ``(V, H, W, 4)`` over a uniform colour (3,) in [0, 1] → float ``(V, 3, H, W)`` in [0, 1]."""
    x = torch.as_tensor(np.ascontiguousarray(views) if isinstance(views, np.ndarray) else views)
    x = x.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)
    rgb, a = x[:, :3], x[:, 3:4]
    bg = torch.as_tensor(np.asarray(background, np.float32)).view(1, 3, 1, 1)
    return rgb * a + bg * (1.0 - a)


def resize_images(images: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """Bilinear resize ``(V, 3, H, W)`` → ``(V, 3, S, S)``, pixel centres at i + 0.5 (as
    ``Cameras.resized``); antialiased when shrinking."""
    size = (size, size) if isinstance(size, int) else (size[1], size[0])
    if tuple(images.shape[-2:]) == size:
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


def _grey(images: torch.Tensor) -> torch.Tensor:
    w = torch.tensor(LUMA, dtype=images.dtype).view(1, 3, 1, 1)
    return (images * w).sum(1, keepdim=True)


def color_jitter(images: torch.Tensor, factors: tuple[float, float, float], order: tuple[int, int, int] = (0, 1, 2)) -> torch.Tensor:
    """Brightness, contrast, saturation blends (``f·img + (1 − f)·ref``) in ``order``.

    References: black (brightness), each view's mean grey (contrast), each pixel's grey
    (saturation), as the official code. ``images`` ``(V, 3, H, W)``.
    """
    for i in order:
        f = factors[i]
        if i == 0:
            images = images * f
        elif i == 1:
            images = images * f + (1 - f) * _grey(images).mean(dim=(2, 3), keepdim=True)
        else:
            images = images * f + (1 - f) * _grey(images)
    return images


def lighting_noise(images: torch.Tensor, alpha: np.ndarray) -> torch.Tensor:
    """AlexNet PCA lighting: add ``Σ_j eigvec[:, j] · alpha_j · eigval_j`` to RGB ``(V, 3, H, W)``."""
    shift = np.asarray(PCA_EIGVECS) @ (np.asarray(alpha, np.float64) * np.asarray(PCA_EIGVALS))
    return images + torch.as_tensor(shift, dtype=images.dtype).view(1, 3, 1, 1)


def normalize(images: torch.Tensor, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5)) -> torch.Tensor:
    m = torch.tensor(mean, dtype=images.dtype).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=images.dtype).view(1, 3, 1, 1)
    return (images - m) / s


def flip_images(images: torch.Tensor, flips: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Mirror the views where ``flips`` ``(V,)`` is true (left ↔ right)."""
    flips = torch.as_tensor(np.asarray(flips, bool))
    if not bool(flips.any()):
        return images
    return torch.where(flips.view(-1, 1, 1, 1), images.flip(-1), images)


def permute_channels(images: torch.Tensor, perm: tuple[int, int, int]) -> torch.Tensor:
    return images if tuple(perm) == (0, 1, 2) else images[:, list(perm)]


def flip_cameras(cameras: Cameras, flips: torch.Tensor | np.ndarray | None = None) -> Cameras:
    """Cameras of horizontally mirrored images (``u' = W − u``), for the views in ``flips`` (all if None).

    ``fx' = −fx``, ``s' = −s``, ``cx' = W − cx``; R, t unchanged.
    """
    K = cameras.K.clone()
    flipped = K.clone()
    flipped[..., 0, :2] = -K[..., 0, :2]
    flipped[..., 0, 2] = cameras.size[..., 0] - K[..., 0, 2]
    if flips is None:
        K = flipped
    else:
        m = torch.as_tensor(np.asarray(flips, bool)).view(*cameras.batch_shape, 1, 1)
        K = torch.where(m, flipped, K)
    return Cameras(K, cameras.R, cameras.t, cameras.size)


# ---------------------------------------------------------------- the pipeline


def colour_affine(params: AugmentParams, cfg: Preprocess, mean_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jitter, lighting, normalisation and channel permutation folded into one affine map per view.

    Every one of those steps is affine in the colour of a pixel (the contrast reference, a
    view's mean grey, is affine in the view's mean colour), so their composition is
    ``x' = M x + o_v`` with one ``M`` (3, 3) for the sample and an offset ``o`` (V, 3) per view.
    ``mean_rgb`` (V, 3) is each view's mean colour going in. Without ``cfg.clamp`` this equals
    :func:`color_jitter`, :func:`lighting_noise`, :func:`normalize`, :func:`permute_channels`
    applied one after the other (tests hold it to that); with it, call twice (see below).
    """
    v = mean_rgb.shape[0]
    M = np.eye(3)
    o = np.zeros((v, 3))
    w = np.asarray(LUMA)
    if cfg.train:
        for i in params.jitter_order:
            f = params.jitter[i]
            if i == 0:  # brightness: blend with black
                M, o = f * M, f * o
            elif i == 1:  # contrast: blend with the view's mean grey
                g = (mean_rgb @ M.T + o) @ w
                M, o = f * M, f * o + (1 - f) * g[:, None]
            else:  # saturation: blend with each pixel's grey
                S = f * np.eye(3) + (1 - f) * np.outer(np.ones(3), w)
                M, o = S @ M, o @ S.T
        shift = np.asarray(PCA_EIGVECS) @ (np.asarray(params.lighting, np.float64) * np.asarray(PCA_EIGVALS))
        o = o + shift
    return M, o


def _apply_affine(x: torch.Tensor, M: np.ndarray, o: np.ndarray) -> torch.Tensor:
    """``x`` (V, 3, N) → ``M x + o`` per view."""
    Mt = torch.as_tensor(M, dtype=x.dtype).expand(x.shape[0], 3, 3)
    return torch.baddbmm(torch.as_tensor(o, dtype=x.dtype)[:, :, None], Mt, x)


def preprocess_views(
    views: np.ndarray,
    cfg: Preprocess,
    box: CropBox | None = None,
    rng: np.random.Generator | None = None,
    params: AugmentParams | None = None,
) -> tuple[torch.Tensor, ViewGeometry]:
    """Run the official pipeline on the RGBA uint8 views ``(V, H, W, 4)`` of one sample.

    Args:
        box: the crop (default: ``cfg.crop_box`` of the image size).
        rng: random generator for training draws (default: a fresh unseeded one).
        params: fixed draws (overrides ``rng``; see :func:`sample_params`).

    Returns:
        ``(images (V, 3, S, S) float32, geometry)``.

    Implementation (the hot path of training; ~10x faster than the step functions above,
    which stay as the reference): mirroring is done on the uint8 crop (a half-pixel-centred
    resize commutes with it), background compositing and resizing per view with OpenCV, and
    all colour steps as one affine map per view (:func:`colour_affine`).
    """
    if views.ndim != 4 or views.shape[-1] != 4:
        raise ValueError(f"views must be (V, H, W, 4) RGBA, got {views.shape}")
    v, h, w, _ = views.shape
    box = box or cfg.crop_box(w, h)
    if params is None:
        params = sample_params(cfg, v, rng if rng is not None else np.random.default_rng())
    flips = np.zeros(v, bool) if params.flips is None else np.asarray(params.flips, bool)
    crop = crop_views(views, box)
    bg = np.asarray(params.background, np.float32)
    size = cfg.size
    shrink = box.width > size and box.height > size
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    out = np.empty((v, size, size, 3), np.float32)
    for i in range(v):
        f = crop[i, :, ::-1] if flips[i] else crop[i]
        f = f.astype(np.float32)
        a = f[..., 3:4] * (1.0 / 255.0)
        rgb = f[..., :3] * (a * (1.0 / 255.0)) + bg * (1.0 - a)
        out[i] = rgb if rgb.shape[:2] == (size, size) else cv2.resize(rgb, (size, size), interpolation=interp)
    x = torch.from_numpy(out).permute(0, 3, 1, 2).reshape(v, 3, -1)
    if cfg.train:
        M, o = colour_affine(params, cfg, x.mean(dim=2).double().numpy())
    else:
        M, o = np.eye(3), np.zeros((v, 3))
    if cfg.clamp:
        if cfg.train:
            x = _apply_affine(x, M, o)
            M, o = np.eye(3), np.zeros((v, 3))
        x = x.clamp_(0.0, 1.0)
    # Normalisation and channel permutation: affine as well.
    m, s = np.asarray(cfg.mean, np.float64), np.asarray(cfg.std, np.float64)
    M = np.diag(1 / s) @ M
    o = (o - m) / s
    perm = list(params.channel_perm)
    x = _apply_affine(x, M[perm], o[:, perm])
    geometry = ViewGeometry(box.as_tensor().expand(v, 4).clone(), (size, size), torch.as_tensor(flips))
    return x.reshape(v, 3, size, size).contiguous(), geometry


def preprocess_masks(views: np.ndarray, geometry: ViewGeometry) -> torch.Tensor:
    """The silhouettes of preprocessed views: alpha ``(V, H, W, 4)[..., 3]`` through the same crop, flips and resize.

    ``geometry`` is what :func:`preprocess_views` returned for these views. Returns float32
    ``(V, 1, S, S)`` in [0, 1] (the calibrated route's silhouette input, and the masks of
    silhouette carving, :mod:`calib.hull`).
    """
    if views.ndim != 4 or views.shape[-1] != 4:
        raise ValueError(f"views must be (V, H, W, 4) RGBA, got {views.shape}")
    v = views.shape[0]
    w_out, h_out = geometry.size
    out = np.empty((v, 1, h_out, w_out), np.float32)
    for i in range(v):
        left, top, width, height = (int(x) for x in geometry.crop[i].tolist())
        a = crop_views(views[i : i + 1, :, :, 3:], CropBox(left, top, width, height))[0, :, :, 0]
        if bool(geometry.flipped[i]):
            a = a[:, ::-1]
        a = np.ascontiguousarray(a, np.float32) * (1.0 / 255.0)
        if a.shape != (h_out, w_out):
            shrink = a.shape[0] > h_out and a.shape[1] > w_out
            a = cv2.resize(a, (w_out, h_out), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        out[i, 0] = a
    return torch.from_numpy(out)


def preprocess_views_reference(
    views: np.ndarray, cfg: Preprocess, params: AugmentParams, box: CropBox | None = None
) -> torch.Tensor:
    """The same pipeline as :func:`preprocess_views`, step by step in the official order
    (slow; for tests and for reading)."""
    v, h, w, _ = views.shape
    box = box or cfg.crop_box(w, h)
    x = composite_background(crop_views(views, box), params.background)
    x = resize_images(x, cfg.size)
    if cfg.train:
        x = color_jitter(x, params.jitter, params.jitter_order)
        x = lighting_noise(x, params.lighting)
    if cfg.clamp:
        x = x.clamp(0.0, 1.0)
    x = normalize(x, cfg.mean, cfg.std)
    x = flip_images(x, np.zeros(v, bool) if params.flips is None else params.flips)
    return permute_channels(x, params.channel_perm)
