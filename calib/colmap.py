"""Camera poses from images by structure from motion (COLMAP through pycolmap).

The pipeline (:func:`estimate_poses`) is COLMAP's, tuned for what this project feeds it:
8–24 views of one object, all from the same camera, the object on a transparent or uniform
background (FACTS §5):

1. SIFT extraction with one shared camera (``CameraMode.SINGLE``; SIMPLE_PINHOLE or
   SIMPLE_RADIAL, or fixed known intrinsics) and affine-shape estimation (more repeatable
   features under the large viewpoint changes between views), up to 8k features; the
   user's own masks (``ColmapOptions.masks_dir``) or else the alpha channel of RGBA images,
   slightly eroded, become COLMAP's feature mask so that no keypoint sits on the background
   or straddles the silhouette. COLMAP works on copies of at most ``max_image_size`` pixels a
   side (phone photos of 48 megapixels are decoded straight at that size); the cameras are
   scaled back to the images' own size. Domain-size pooling is
   off: on the procedural objects it tripled extraction time and, like guided matching,
   let repetitive textures produce wrong but self-consistent models.
2. Exhaustive matching (every pair: there are at most a few hundred), ratio test 0.8,
   no guided matching.
3. Incremental mapping with thresholds loosened for few views (``init_min_num_inliers=30``,
   ``abs_pose_min_num_inliers=15``, ``init_min_tri_angle=4°``), several models per run (a
   start that leads nowhere does not end the run), one run when it registers every view
   the verified pairs connect, more seeds only while they register more; views that are
   connected but left over get a second pass with relaxed absolute-pose thresholds.
4. A model check independent of the mapper: the model's poses must explain the verified
   two-view matches (epipolar consistency, :class:`_ViewGraph`); a view whose own matches
   disagree is dropped, and a model that fails is reported (``report["check"]``).

Views that do not register are reported as dropped; fewer than two registered views raise
:class:`PoseEstimationError`, which callers catch to fall back to the uncalibrated route.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calib.cameras import Cameras
from calib.conversions import cameras_from_reconstruction, cameras_to_json_dict
from p2v.errors import P2VError
from p2v.io import write_json

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


_COLMAP_LOG = {"verbose": False}


def set_colmap_log(verbose: bool) -> None:
    """Process-wide default of COLMAP's own log for :func:`estimate_poses` (``p2v --verbose``)."""
    _COLMAP_LOG["verbose"] = bool(verbose)


def configure_colmap_log(verbose: bool) -> None:
    """Set pycolmap's (glog's) logging: everything to stderr, or nothing below FATAL.

    Quiet is the default because COLMAP logs expected outcomes of the mapper's trials as
    errors (``sfm.cc: Failed to create any sparse model`` when one seed leads nowhere); what
    registered and what did not is the project's own summary (``report.json``, the command's
    output). ``minloglevel`` 3 also keeps glog from writing its log files.
    """
    import pycolmap

    pycolmap.logging.logtostderr = bool(verbose)
    pycolmap.logging.minloglevel = 0 if verbose else 3  # glog levels: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL


class PoseEstimationError(P2VError):
    """SfM could not register enough views; ``report`` holds the counts that say why."""

    def __init__(self, message: str, report: dict | None = None):
        super().__init__(message)
        self.report = report or {}


@dataclass
class ColmapOptions:
    """Settings of :func:`estimate_poses` (defaults: FACTS §5, tuned on procedural objects).

    Attributes:
        camera_model: COLMAP model of the one shared camera when intrinsics are unknown
            (``SIMPLE_PINHOLE`` or ``SIMPLE_RADIAL``).
        intrinsics: known K ``(3, 3)`` in pixels for images of ``intrinsics_size``
            (width, height); rescaled if the images have another size. Fixed during
            mapping unless ``refine_intrinsics``.
        use_masks: turn the alpha channel of RGBA images (or the mask files) into feature masks.
        masks_dir: a folder of the user's mask files, matched to the images by name
            (:func:`p2v.data.images.find_mask_file`; any non-zero pixel is object); they
            replace the alpha channel as feature masks.
        max_image_size: COLMAP works on copies whose longer side is at most this many
            pixels (0: the images' own size); the cameras it returns, ``cameras.json`` and
            ``report["image_size"]`` are for the images' own size, the ``sparse/`` model and
            ``report["colmap_image_size"]`` for the copies'.
        mask_erode_px: erode the alpha mask by this many pixels (drops silhouette keypoints,
            whose descriptors see the background and do not match across views).
        background: grey level the transparent background is composited onto.
        enhance_contrast: equalise local contrast (CLAHE) before feature extraction.
        grey: how SIFT's grey image is made: ``"luminance"`` (COLMAP's) or ``"pca"`` (the
            objects' principal colour axis, shared by all views: keeps hue-only contrast).
        max_num_features, estimate_affine_shape, domain_size_pooling, peak_threshold,
        first_octave: SIFT (``first_octave=-1`` upsamples: the fine texture needs it).
        guided_matching, max_num_matches, max_ratio: matching.
        init_min_num_inliers, abs_pose_min_num_inliers, abs_pose_min_inlier_ratio,
        init_min_tri_angle, min_model_size, abs_pose_max_error, filter_max_reproj_error:
            incremental mapper thresholds.
        mapper_trials: at most this many incremental mapping runs from different seeds
            (one when it registers every connected view; more only while they register
            more), plus one with looser initialisation if no model passes the check.
        relaxed_pass: continue the best model with relaxed absolute-pose thresholds when
            connected views are left over.
        min_consistency, min_points_per_view, check_max_error_px: the model check: the
            fraction of verified matches between registered views within
            ``check_max_error_px`` of the model's epipolar geometry, and the mean number of
            3D points per view, that a model needs to pass.
        min_pair_consistency, check_pair_min_inliers: a pair with at least that many
            verified matches of which the model explains less than this fraction is
            "broken": a model with one does not pass.
        min_view_consistency: views whose own verified matches agree less than this (or,
            first, the worst views of broken pairs) are de-registered (reported in
            ``report["check"]["rejected"]``).
        num_threads: −1 for all cores. seed: COLMAP's random seed (for repeatable runs).
        extraction_memory_mb: SIFT extraction runs one image per thread, each needing about
            80 bytes per pixel of its first octave (measured: 540 MB for a 1600 × 1200 copy
            upsampled once); fewer threads extract where ``num_threads`` of them would need
            more than this (0: no limit). ``report["extraction_threads"]`` says how many ran.
        keep_database: also write COLMAP's ``database.db`` into the output folder.
        verbose: let COLMAP log to stderr; None (default): the process-wide setting of
            :func:`set_colmap_log` (``p2v --verbose``), quiet unless turned on.
    """

    camera_model: str = "SIMPLE_RADIAL"
    intrinsics: np.ndarray | None = None
    intrinsics_size: tuple[int, int] | None = None
    refine_intrinsics: bool = False
    use_masks: bool = True
    masks_dir: str | None = None
    max_image_size: int = 1600
    mask_erode_px: int = 2
    background: int = 128
    enhance_contrast: bool = False
    grey: str = "pca"
    max_num_features: int = 8192
    estimate_affine_shape: bool = True
    domain_size_pooling: bool = False
    peak_threshold: float = 0.002
    first_octave: int = -1
    guided_matching: bool = False
    max_num_matches: int = 32768
    max_ratio: float = 0.8
    init_min_num_inliers: int = 30
    abs_pose_min_num_inliers: int = 15
    abs_pose_min_inlier_ratio: float = 0.25
    init_min_tri_angle: float = 4.0
    min_model_size: int = 2
    abs_pose_max_error: float = 12.0
    filter_max_reproj_error: float = 4.0
    mapper_trials: int = 3
    relaxed_pass: bool = True
    min_consistency: float = 0.96
    min_view_consistency: float = 0.7
    min_points_per_view: float = 40.0
    min_pair_consistency: float = 0.5
    check_pair_min_inliers: int = 30
    check_max_error_px: float = 2.0
    num_threads: int = -1
    extraction_memory_mb: int = 1024
    seed: int = 0
    keep_database: bool = False
    verbose: bool | None = None


@dataclass
class PoseResult:
    """What :func:`estimate_poses` found.

    Attributes:
        cameras: cameras of the registered images ``(V,)``, in input order, in the SfM
            world (known up to a similarity: see :mod:`calib.align`).
        registered: file names of the registered images (input order, the images' own names:
            ``photo.jpg``, where COLMAP's model calls its copy ``photo.png``); dropped: the others.
        report: the dict written to ``report.json``.
        reconstruction: the ``pycolmap.Reconstruction``.
        points: sparse 3D points ``(P, 3)`` float64, SfM world.
        out_dir: where the outputs were written (None if not written).
    """

    cameras: Cameras
    registered: list[str]
    dropped: list[str]
    report: dict
    reconstruction: Any
    points: np.ndarray
    out_dir: Path | None = None
    image_paths: list[Path] = field(default_factory=list)


def collect_images(inputs: Sequence[str | os.PathLike]) -> list[Path]:
    """Expand files and folders (their images, sorted by name) into a list of image paths."""
    out: list[Path] = []
    for x in inputs:
        p = Path(x)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES and not q.name.startswith("."))
            if not found:
                raise P2VError("folder contains no images", p)
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise P2VError("no such file or folder", p)
    return out


def _prepare_images(images: Sequence[Path], work: Path, options: ColmapOptions) -> tuple[list[str], tuple[int, int], tuple[int, int], str | None]:
    """Copy the images as RGB PNGs into ``work/images`` and their masks into ``work/masks``.

    The copies are decoded at most ``options.max_image_size`` pixels a side (JPEG draft
    decoding, EXIF orientation applied as everywhere in the project). Masks are the files of
    ``options.masks_dir`` if given, else the alpha channel of images with transparency.

    Returns the COLMAP image names (input stems + ``.png``), the copies' common size, the
    images' own size and where the masks came from (``"file"``, ``"alpha"`` or None: none
    written). Raises :class:`P2VError` for unreadable images or masks, duplicate names or
    mixed sizes (one shared camera needs one size).
    """
    from PIL import Image
    from scipy import ndimage

    from p2v.data.images import find_mask_file, read_image, read_mask

    (work / "images").mkdir(parents=True)
    names: list[str] = []
    size = original = None
    source = None
    masks: list[np.ndarray | None] = []
    rgbs: list[np.ndarray] = []
    max_side = options.max_image_size if options.max_image_size and options.max_image_size > 0 else None
    for path in images:
        try:
            im = read_image(path, max_side=max_side)
        except P2VError as e:
            reason = str(e)[len(e.path) + 2 :] if e.path and str(e).startswith(e.path) else str(e)
            raise P2VError(f"cannot read image ({reason})", path) from None
        arr = im.rgba
        name = Path(path).stem + ".png"
        if name in names:
            raise P2VError(f"two input images are both named {Path(path).stem!r}; rename one", path)
        if original is None:
            size, original = im.size, im.original_size
        elif original != im.original_size:
            w, h = im.original_size
            raise P2VError(f"image is {w}×{h} but the first image is {original[0]}×{original[1]}; all views must share one camera and size", path)
        alpha = None
        if options.masks_dir is not None and options.use_masks:
            alpha = read_mask(find_mask_file(options.masks_dir, path), im.original_size, im.size, Path(path).name, im.orientation) > 127
            source = "file"
        elif not (arr[..., 3] > 127).all() and options.use_masks:
            alpha = arr[..., 3] > 127
            source = "alpha"
        mask = None
        if alpha is not None:
            mask = ndimage.binary_erosion(alpha, iterations=options.mask_erode_px) if options.mask_erode_px > 0 else alpha
        if (arr[..., 3] < 255).any():
            a = arr[..., 3:4].astype(np.float32) / 255.0
            rgb = (arr[..., :3].astype(np.float32) * a + options.background * (1.0 - a)).round().astype(np.uint8)
        else:
            rgb = arr[..., :3]
        if options.enhance_contrast:
            rgb = _clahe(rgb)
        rgbs.append(rgb)
        names.append(name)
        masks.append(mask)
    if options.grey == "pca":
        rgbs = _pca_grey(rgbs, masks)
    for name, rgb in zip(names, rgbs):
        Image.fromarray(np.ascontiguousarray(rgb)).save(work / "images" / name, compress_level=1)  # read once: fast beats small
    if source is not None:
        (work / "masks").mkdir()
        for name, mask in zip(names, masks):
            m = np.full((size[1], size[0]), 255, np.uint8) if mask is None else (mask * 255).astype(np.uint8)
            # COLMAP looks for <mask_path>/<image name>.png; black pixels get no features.
            Image.fromarray(m).save(work / "masks" / f"{name}.png", compress_level=1)
    return names, size, original, source


def _pca_grey(rgbs: list[np.ndarray], masks: list[np.ndarray | None]) -> list[np.ndarray]:
    """Grey images along the principal colour axis of the object, shared by all views.

    SIFT sees luminance only, and textures whose colours differ in hue more than in
    lightness (red on green) look flat to it. Projecting every pixel onto the direction of
    largest colour variance, one direction for all views so that a surface point gets the
    same grey in each, keeps that contrast. Returns ``(H, W) uint8`` images.
    """
    samples = np.concatenate([(rgb[m] if m is not None else rgb.reshape(-1, 3))[::7] for rgb, m in zip(rgbs, masks)]).astype(np.float64)
    mean = samples.mean(0)
    _, _, vt = np.linalg.svd(samples - mean, full_matrices=False)
    axis = vt[0] * np.sign(vt[0].sum() or 1.0)  # brighter colours stay brighter
    std = float(((samples - mean) @ axis).std()) or 1.0
    return [np.clip(128.0 + ((rgb.astype(np.float64) - mean) @ axis) * (48.0 / std), 0, 255).astype(np.uint8) for rgb in rgbs]


def _clahe(rgb: np.ndarray) -> np.ndarray:
    """Local contrast equalisation (CLAHE on the L channel of Lab) of ``(H, W, 3) uint8``.

    SIFT's detection threshold is absolute, so a weakly textured surface yields few
    keypoints; equalising contrast tile by tile lifts its texture above the threshold.
    """
    import cv2

    lab = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2LAB)
    lab[..., 0] = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


def _known_camera(options: ColmapOptions, size: tuple[int, int], image_size: tuple[int, int] | None = None) -> tuple[str, str] | None:
    """``(model, "params")`` for COLMAP's reader when intrinsics are known, else None.

    ``size``: the copies COLMAP works on; ``image_size``: the images' own, which the
    intrinsics are for when ``options.intrinsics_size`` does not say.
    """
    if options.intrinsics is None:
        return None
    K = np.asarray(options.intrinsics, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise P2VError(f"known intrinsics must be a finite 3×3 K with positive focal lengths, got {K.tolist()}")
    ref = options.intrinsics_size if options.intrinsics_size is not None else image_size
    if ref is not None and tuple(ref) != tuple(size):
        sx, sy = size[0] / ref[0], size[1] / ref[1]
        K = np.diag([sx, sy, 1.0]) @ K
    fx, fy, cx, cy = (float(x) for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    if abs(fx - fy) <= 1e-9 * fx:
        return "SIMPLE_PINHOLE", f"{fx!r},{cx!r},{cy!r}"
    return "PINHOLE", f"{fx!r},{fy!r},{cx!r},{cy!r}"


SIFT_BYTES_PER_PIXEL = 80
"""Resident memory of SIFT extraction per pixel of an image's first octave (measured, 1024–1600 px copies)."""


def _extraction_threads(size: tuple[int, int], options: ColmapOptions) -> int:
    """Threads for SIFT extraction: ``num_threads``, fewer where that many images at once exceed ``extraction_memory_mb``."""
    threads = options.num_threads if options.num_threads > 0 else (os.cpu_count() or 1)
    if options.extraction_memory_mb <= 0:
        return threads
    upsample = 4.0 ** max(0, -options.first_octave)
    per_image_mb = SIFT_BYTES_PER_PIXEL * size[0] * size[1] * upsample / 2**20
    return max(1, min(threads, int(options.extraction_memory_mb // max(per_image_mb, 1e-9))))


def _extract_features(db_path: Path, work: Path, names: list[str], known: tuple[str, str] | None, has_masks: bool, size: tuple[int, int], options: ColmapOptions) -> int:
    """SIFT features of ``work/images`` into a new database, one shared camera; returns the threads used."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = known if known else (options.camera_model, "")
    if has_masks:
        reader.mask_path = str(work / "masks")
    extraction = pycolmap.FeatureExtractionOptions()
    threads = _extraction_threads(size, options)
    extraction.num_threads = threads
    extraction.max_image_size = max(size)
    sift = extraction.sift
    sift.max_num_features = options.max_num_features
    sift.estimate_affine_shape = options.estimate_affine_shape
    sift.domain_size_pooling = options.domain_size_pooling
    sift.peak_threshold = options.peak_threshold
    sift.first_octave = options.first_octave
    pycolmap.extract_features(db_path, work / "images", image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    return threads


def _match_features(db_path: Path, options: ColmapOptions) -> None:
    """Exhaustive matching and two-view geometric verification of every image pair."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.guided_matching = options.guided_matching
    matching.max_num_matches = options.max_num_matches
    matching.sift.max_ratio = options.max_ratio
    pycolmap.match_exhaustive(db_path, matching_options=matching, device=pycolmap.Device.cpu)



def _plausible_focal(rec, size: tuple[int, int]) -> bool:
    """False for the degenerate two-view solutions whose focal length ran away (f ≫ image size)."""
    f = float(next(iter(rec.cameras.values())).mean_focal_length())
    return 0.35 <= f / max(size) <= 3.5


class _ViewGraph:
    """The verified matches of COLMAP's database, to judge models independently of the mapper.

    ``pairs`` holds, for every image pair that passed two-view verification, the pixel
    coordinates of its inlier matches in both images.
    """

    def __init__(self, db_path: Path, min_num_inliers: int = 15):
        import pycolmap

        db = pycolmap.Database.open(str(db_path))
        try:
            self.names = {im.image_id: im.name for im in db.read_all_images()}
            keypoints = {i: np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64) for i in self.names}
            pair_ids, geometries = db.read_two_view_geometries()
        finally:
            db.close()
        self.pairs: list[tuple[str, str, np.ndarray, np.ndarray]] = []
        for pid, geometry in zip(pair_ids, geometries):
            m = np.asarray(geometry.inlier_matches)
            if len(m) < min_num_inliers:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pid)
            self.pairs.append((self.names[a], self.names[b], keypoints[a][m[:, 0]], keypoints[b][m[:, 1]]))

    def largest_component(self) -> int:
        """Views in the largest connected component of the verified pairs: no model can hold more."""
        parent = {n: n for n in self.names.values()}

        def root(x: str) -> str:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for a, b, _, _ in self.pairs:
            parent[root(a)] = root(b)
        roots = [root(n) for n in parent]
        return max(roots.count(r) for r in set(roots)) if roots else 0

    def pair_consistency(self, rec, max_error_px: float) -> dict[tuple[str, str], tuple[int, int]]:
        """``{(a, b): (inlier matches, explained)}`` for the verified pairs of registered views.

        A match is explained when its Sampson distance to the epipolar geometry of the
        *model's* two poses is below ``max_error_px``.
        """
        images = {im.name: im for im in rec.images.values() if im.has_pose}
        out = {}
        for a, b, xa, xb in self.pairs:
            if a not in images or b not in images:
                continue
            ia, ib = images[a], images[b]
            ua = np.c_[np.asarray(ia.camera.cam_from_img(xa)), np.ones(len(xa))]
            ub = np.c_[np.asarray(ib.camera.cam_from_img(xb)), np.ones(len(xb))]
            rel = ib.cam_from_world() * ia.cam_from_world().inverse()
            t = np.asarray(rel.translation, dtype=np.float64)
            E = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ np.asarray(rel.rotation.matrix())
            Ea, Eb = ua @ E.T, ub @ E
            num = np.einsum("ij,ij->i", ub, Ea) ** 2
            den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2
            focal = 0.5 * (ia.camera.mean_focal_length() + ib.camera.mean_focal_length())
            out[(a, b)] = (len(xa), int((np.sqrt(num / np.maximum(den, 1e-300)) * focal < max_error_px).sum()))
        return out

    def broken_pairs(self, rec, options: ColmapOptions) -> list[tuple[str, str, int, int]]:
        """Well-supported pairs (≥ ``check_pair_min_inliers`` matches) the model mostly fails to explain.

        In a right model every such pair is explained at ≥ 0.83 (52 models measured); a
        group of views placed wrongly together, consistent among themselves, shows up as
        pairs explained at 0.0–0.41 where it meets the rest.
        """
        return [(a, b, n, ok) for (a, b), (n, ok) in self.pair_consistency(rec, options.check_max_error_px).items()
                if n >= options.check_pair_min_inliers and ok < options.min_pair_consistency * n]

    def consistency(self, rec, max_error_px: float) -> tuple[float, dict[str, float]]:
        """How well ``rec`` explains the verified matches between its registered views.

        The fraction of the inlier matches of all verified pairs of registered views that
        the model's poses explain (:meth:`pair_consistency`). A right model explains nearly
        all of them (≥ 0.98 on the procedural objects); a wrong but self-consistent one,
        built on a subset of the matches (repetitive texture, symmetric shapes), leaves
        whole pairs unexplained (0.78–0.95 measured). Returns the overall fraction and one
        per registered view (1.0 for a view without verified pairs).
        """
        names = [im.name for im in rec.images.values() if im.has_pose]
        per_view = {n: [0, 0] for n in names}
        for (a, b), (n, ok) in self.pair_consistency(rec, max_error_px).items():
            for v in (a, b):
                per_view[v][0] += n
                per_view[v][1] += ok
        total, good = sum(t for t, _ in per_view.values()), sum(g for _, g in per_view.values())
        return (good / total if total else 0.0), {n: (g / t if t else 1.0) for n, (t, g) in per_view.items()}


def _pipeline_options(options: ColmapOptions, known: bool, seed: int, init_inliers: int, init_angle: float, relaxed: bool = False):
    import pycolmap

    pipe = pycolmap.IncrementalPipelineOptions()
    # Several models per run: a start whose initial pair leads nowhere (two views, nothing
    # else registers) is kept as a model of its own and the mapper starts again elsewhere,
    # instead of ending the run there.
    pipe.multiple_models = not relaxed
    pipe.max_num_models = 3
    pipe.min_model_size = max(3, options.min_model_size)
    pipe.num_threads = options.num_threads
    pipe.random_seed = seed
    pipe.extract_colors = False  # colours come last, from the final model only
    m = pipe.mapper
    m.init_min_num_inliers = init_inliers
    m.init_min_tri_angle = init_angle
    m.abs_pose_min_num_inliers = options.abs_pose_min_num_inliers
    m.abs_pose_min_inlier_ratio = options.abs_pose_min_inlier_ratio
    m.abs_pose_max_error = options.abs_pose_max_error
    m.filter_max_reproj_error = options.filter_max_reproj_error
    m.random_seed = seed
    if relaxed:
        m.abs_pose_min_num_inliers = max(6, options.abs_pose_min_num_inliers // 2)
        m.abs_pose_min_inlier_ratio = options.abs_pose_min_inlier_ratio / 2
        m.max_reg_trials = 6
    if known and not options.refine_intrinsics:
        pipe.ba_refine_focal_length = False
        pipe.ba_refine_extra_params = False
        pipe.ba_refine_principal_point = False
        m.abs_pose_refine_focal_length = False
        m.abs_pose_refine_extra_params = False
    pipe.mapper = m
    return pipe


def _map(db_path: Path, work: Path, options: ColmapOptions, known: bool, n_images: int, size: tuple[int, int]):
    """Incremental mapping from one or more random starts; the best checked model wins.

    Every model is checked against the verified matches (:meth:`_ViewGraph.consistency`,
    and at least ``min_points_per_view`` points per view): with few views the initial pair
    decides everything, and on repetitive textures some starts converge to a wrong,
    self-consistent model that registers just as many views. The runs stop at the first
    model with a plausible focal length that passes the check and holds every view the
    verified pairs connect (:meth:`_ViewGraph.largest_component`), or once another seed
    registers no more views than the last (the rest are out of reach: the thin objects'
    two sides, say); up to ``mapper_trials`` seeds, then one start with looser
    initialisation thresholds if no model passed. If the best model still misses connected
    views, one more pass with relaxed absolute-pose thresholds continues it (views it adds
    wrongly are rejected again, :func:`_reject_inconsistent_views`).

    Returns ``(best reconstruction or None, trials, check)``: the best has a plausible
    focal length, then passes the check, then has the most registered views, then the
    highest consistency; ``check`` holds ``connected_views``, ``rejected`` (views
    de-registered by the check), ``consistency``, ``points_per_view``, ``passed`` and
    ``view_consistency``.
    """
    import pycolmap

    graph = _ViewGraph(db_path)
    reachable = graph.largest_component()
    n_trials = max(1, options.mapper_trials)
    schedule = [(options.init_min_num_inliers, options.init_min_tri_angle, options.seed + k) for k in range(n_trials)]
    schedule.append((max(15, options.init_min_num_inliers // 2), options.init_min_tri_angle / 2, options.seed + n_trials))
    best, best_key, best_dir, trials = None, None, None, []

    def judge(rec, trial: dict) -> tuple:
        n = rec.num_reg_images()
        plausible = _plausible_focal(rec, size) if n else False
        score, _ = graph.consistency(rec, options.check_max_error_px) if n >= 2 else (0.0, {})
        err = float(rec.compute_mean_reprojection_error()) if n else float("inf")
        per_view = float(rec.compute_mean_observations_per_reg_image()) if n else 0.0
        broken = len(graph.broken_pairs(rec, options)) if n >= 2 else 0
        ok = score >= options.min_consistency and per_view >= options.min_points_per_view and broken == 0
        trial.update(registered=n, plausible_focal=plausible, consistency=score, points_per_view=per_view, broken_pairs=broken, consistent=ok, mean_reprojection_error=err)
        return (plausible, ok, n, score)

    def good(key) -> bool:
        return key is not None and key[:2] == (True, True)

    for k, (init_inliers, init_angle, seed) in enumerate(schedule):
        if k == n_trials and good(best_key):
            break  # the looser start is only for runs that found no model passing the check
        before = best_key
        out = work / f"sparse{k}"
        out.mkdir()
        pycolmap.set_random_seed(seed)
        recs = pycolmap.incremental_mapping(db_path, work / "images", out, options=_pipeline_options(options, known, seed, init_inliers, init_angle))
        for idx, rec in recs.items():
            trial = {"seed": seed, "init_min_num_inliers": init_inliers, "init_min_tri_angle": init_angle}
            key = judge(rec, trial)
            trials.append(trial)
            if key[2] >= 2 and (best_key is None or key > best_key):
                best, best_key, best_dir = rec, key, out / str(idx)
        if good(best_key) and best_key[2] >= reachable:
            break  # a checked model with every connected view: other starts cannot do better
        if k >= 1 and good(before) and best_key[2] <= before[2]:
            break  # another start registered no more views: the rest are out of the mapper's reach

    if good(best_key) and best_key[2] < reachable and options.relaxed_pass:
        # Views that are connected by verified pairs but did not register: continue the
        # best model with looser absolute-pose thresholds.
        out = work / "sparse_relaxed"
        out.mkdir()
        if not (best_dir / "images.bin").exists():
            best_dir.mkdir(parents=True, exist_ok=True)
            best.write(str(best_dir))
        recs = pycolmap.incremental_mapping(db_path, work / "images", out, input_path=best_dir,
                                            options=_pipeline_options(options, known, options.seed, options.init_min_num_inliers, options.init_min_tri_angle, relaxed=True))
        for rec in recs.values():
            trial = {"seed": options.seed, "relaxed": True, "rejected": _reject_inconsistent_views(rec, graph, options)}
            key = judge(rec, trial)
            trials.append(trial)
            if key > best_key:
                best, best_key = rec, key

    check: dict[str, Any] = {"connected_views": reachable, "rejected": []}
    if best is not None:
        check["rejected"] = _reject_inconsistent_views(best, graph, options)
        score, per_view = graph.consistency(best, options.check_max_error_px)
        per_image = float(best.compute_mean_observations_per_reg_image())
        broken = graph.broken_pairs(best, options)
        check.update(consistency=score, points_per_view=per_image, broken_pairs=[[a, b, n, ok] for a, b, n, ok in broken],
                     passed=bool(score >= options.min_consistency and per_image >= options.min_points_per_view and not broken and _plausible_focal(best, size)),
                     view_consistency={n: round(c, 4) for n, c in sorted(per_view.items())})
    return best, trials, check


def _reject_inconsistent_views(rec, graph: _ViewGraph, options: ColmapOptions) -> list[str]:
    """De-register the views of ``rec`` whose verified matches the model does not explain.

    A view placed wrongly (typically one registered on a handful of 2D–3D matches) leaves
    its own verified matches unexplained (consistency below ``min_view_consistency``:
    measured 0.10 for a view tilted by 5°, 0.52 for one registered by the relaxed pass
    122° off, ≥ 0.9 for right ones) while the rest of the model is fine: it is dropped
    rather than handed out with a wrong pose. Errors that move points along their epipolar
    lines are seen less (a view panned by 5° between views at the same height: 0.62).
    While the model has broken pairs (:meth:`_ViewGraph.broken_pairs`), the least
    consistent view of those pairs goes first. Views are dropped one at a time (a wrong
    view also drags down the views it shares matches with, which recover once it is
    gone), never below two. Returns their names.
    """
    rejected: list[str] = []
    while True:
        _, per_view = graph.consistency(rec, options.check_max_error_px)
        if len(per_view) <= 2:
            break
        broken = {v for a, b, _, _ in graph.broken_pairs(rec, options) for v in (a, b)}
        worst = min(broken or per_view, key=per_view.get)
        if not broken and per_view[worst] >= options.min_view_consistency:
            break
        for image in list(rec.images.values()):
            if image.name == worst and image.has_pose:
                rec.deregister_frame(image.frame_id)
        rejected.append(worst)
    return sorted(rejected)


def _database_stats(db_path: Path, names: list[str]) -> dict:
    """Per-image keypoint counts and verified-pair inlier counts from COLMAP's database."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        features = {images[i]: int(db.num_keypoints_for_image(i)) for i in images}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
        pairs = []
        for pid, n in zip(pair_ids, inliers):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            pairs.append((images.get(a, str(a)), images.get(b, str(b)), int(n)))
    finally:
        db.close()
    verified = [p for p in pairs if p[2] > 0]
    per_image_matches = {n: 0 for n in names}
    for a, b, n in verified:
        per_image_matches[a] = per_image_matches.get(a, 0) + n
        per_image_matches[b] = per_image_matches.get(b, 0) + n
    return {
        "features": {n: features.get(n, 0) for n in names},
        "verified_pairs": len(verified),
        "total_pairs": len(names) * (len(names) - 1) // 2,
        "inlier_matches": int(sum(p[2] for p in verified)),
        "inlier_matches_per_image": per_image_matches,
    }


def _publish(staging: Path, out_dir: Path) -> None:
    """Move the finished outputs from ``staging`` into ``out_dir``, each by a rename."""
    if not out_dir.exists():
        os.replace(staging, out_dir)
        return
    for item in staging.iterdir():
        dest = out_dir / item.name
        if item.is_dir() and dest.exists():
            old = out_dir / f".{item.name}.old-{os.getpid()}"
            os.replace(dest, old)
            os.replace(item, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(item, dest)
    shutil.rmtree(staging, ignore_errors=True)


def estimate_poses(images: Sequence[str | os.PathLike], out_dir: str | os.PathLike | None, options: ColmapOptions | None = None) -> PoseResult:
    """Estimate the cameras of ``images`` (one object, one camera) by incremental SfM.

    Args:
        images: image files (RGB or RGBA; all the same size).
        out_dir: where to write ``sparse/`` (COLMAP text model), ``cameras.json`` (project
            convention, registered images) and ``report.json``; everything is built in a
            temporary folder and renamed into place. None: write nothing.
        options: :class:`ColmapOptions`.

    Returns:
        :class:`PoseResult` for the registered views.

    Raises:
        PoseEstimationError: fewer than 2 views registered (the message gives the feature and
            match counts); P2VError: unreadable input.
    """
    import pycolmap

    options = options or ColmapOptions()
    images = [Path(p) for p in images]
    if len(images) < 2:
        raise PoseEstimationError(f"structure from motion needs at least 2 images, got {len(images)}", {"registered": [], "dropped": [p.name for p in images]})
    if options.camera_model not in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "PINHOLE", "RADIAL", "OPENCV"):
        raise P2VError(f"unsupported camera model {options.camera_model!r} (use SIMPLE_PINHOLE or SIMPLE_RADIAL)")
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    configure_colmap_log(_COLMAP_LOG["verbose"] if options.verbose is None else options.verbose)
    pycolmap.set_random_seed(options.seed)
    parent = Path(out_dir).parent if out_dir is not None else None
    if parent is not None:
        parent.mkdir(parents=True, exist_ok=True)
    cpu_times: dict[str, float] = {}

    def phase(name: str, since: float, cpu_since: float) -> tuple[float, float]:
        now, cpu_now = time.perf_counter(), time.process_time()
        times[name], cpu_times[name] = now - since, cpu_now - cpu_since
        return now, cpu_now

    with tempfile.TemporaryDirectory(prefix="p2v-colmap-") as tmp:
        work = Path(tmp)
        mark = (t0, time.process_time())
        names, size, original, mask_source = _prepare_images(images, work, options)
        has_masks = mask_source is not None
        name_to_path = dict(zip(names, images))
        db_path = work / "database.db"
        known = _known_camera(options, size, original)
        mark = phase("prepare", *mark)
        extraction_threads = _extract_features(db_path, work, names, known, has_masks, size, options)
        mark = phase("extract", *mark)
        _match_features(db_path, options)
        mark = phase("match", *mark)
        rec, trials, check = _map(db_path, work, options, known is not None, len(names), size)
        if rec is not None and rec.num_reg_images() >= 2:
            rec.extract_colors_for_all_images(str(work / "images"))
        mark = phase("map", *mark)

        stats = _database_stats(db_path, names)
        n_reg = rec.num_reg_images() if rec is not None else 0
        report: dict[str, Any] = {
            "images": names,
            "image_size": list(original),
            "colmap_image_size": list(size),
            "extraction_threads": extraction_threads,
            "masks": has_masks,
            "mask_source": mask_source,
            "camera": known[0] if known else options.camera_model,
            "known_intrinsics": known is not None,
            "mapper_trials": trials,
            "check": check,
            **stats,
        }
        if n_reg < 2:
            feats = list(stats["features"].values())
            report.update(registered=[], dropped=names, seconds=time.perf_counter() - t0, timings=times, cpu_timings=cpu_times)
            raise PoseEstimationError(
                f"structure from motion registered {n_reg} of {len(names)} views (need 2): "
                f"features per image median {int(np.median(feats))} (min {min(feats)}), "
                f"{stats['verified_pairs']} of {stats['total_pairs']} image pairs verified with {stats['inlier_matches']} inlier matches; "
                "the object probably has too little texture, or the views overlap too little",
                report,
            )

        cams, reg_names = cameras_from_reconstruction(rec, dtype=torch.float64)
        if tuple(size) != tuple(original):
            cams = cams.resized(*original)  # COLMAP saw downscaled copies: cameras of the images themselves
        order = sorted(range(len(reg_names)), key=lambda i: names.index(reg_names[i]))
        cams = cams[torch.tensor(order, dtype=torch.long)]
        reg_names = [reg_names[i] for i in order]
        dropped = [n for n in names if n not in reg_names]
        # COLMAP's names are the copies' (<stem>.png); callers match the images' own names.
        own = {n: Path(name_to_path[n]).name for n in names}
        reg_paths = [name_to_path[n] for n in reg_names]
        reg_names, dropped = [own[n] for n in reg_names], [own[n] for n in dropped]
        points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
        cam = next(iter(rec.cameras.values()))
        report.update(
            registered=reg_names,
            dropped=dropped,
            **({"colmap_names": {own[n]: n for n in names}} if any(own[n] != n for n in names) else {}),
            num_registered=len(reg_names),
            num_points=int(rec.num_points3D()),
            mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
            mean_track_length=float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            camera_params={"model": cam.model.name, "params": [float(x) for x in cam.params], "width": int(cam.width), "height": int(cam.height)},
            options={k: (v.tolist() if isinstance(v, np.ndarray) else os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in asdict(options).items()},
            timings=times,
            cpu_timings=cpu_times,
        )

        written = None
        if out_dir is not None:
            out_dir = Path(out_dir)
            staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
            try:
                (staging / "sparse").mkdir()
                rec.write_text(str(staging / "sparse"))
                write_json(staging / "cameras.json", cameras_to_json_dict(cams, reg_names))
                if options.keep_database:
                    shutil.copy2(db_path, staging / "database.db")
                report["seconds"] = time.perf_counter() - t0
                write_json(staging / "report.json", report)
                _publish(staging, out_dir)
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise
            written = out_dir
        report["seconds"] = time.perf_counter() - t0
    return PoseResult(cams.to(torch.float32), reg_names, dropped, report, rec, points, written, reg_paths)

