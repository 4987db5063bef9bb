"""Poses without given cameras: the shape prior, silhouette coherence, and COLMAP merged with them.

:mod:`calib.shape_poses` (the uncalibrated route's reconstruction posed against each view's
mask) and :mod:`calib.coherence_poses` (the views posed against each other's silhouettes, no
category prior) do the geometry and know nothing of networks; this module feeds them: the
masks of the network's input views (alpha cropped and resized exactly as the images were), the
same crops of the images for feature matches, and the intrinsics of those views. It merges
COLMAP's poses with the shape prior's where COLMAP registered only some views, and makes the
``--poses auto`` choice between COLMAP, the shape prior and coherence by a check measured on
the images (:func:`choose_by_check`).

The focal length of user photos is unknown: the network input views are given the focal of
the R2N2 test inputs (Blender's 35 mm lens, a 128-pixel centre crop of a 137-pixel render
resized to 224), which is what the calibrated route was trained with; the distance then comes
out of the silhouette size, so only the perspective strength is assumed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from typing import Any

import cv2
import numpy as np
import torch

from calib.cameras import Cameras, r2n2_intrinsics
from calib.shape_poses import ShapePoseOptions, ShapePoseResult, estimate_shape_poses
from p2v.grid import GridPlacement

R2N2_TEST_CROP = 128 / 137  # the official centre crop of a 137² render
POSE_METHODS = ("shape", "coherence", "auto")  # what --poses / poses= answer through choose_poses
# --poses auto: COLMAP's cameras are used where they explain the silhouettes of the views it
# registered at least this well (pose_check's coherence; exact cameras score 0.98-1.0) ...
COLMAP_MIN_COHERENCE = 0.95
# ... else the first of the shape prior and coherence whose check (silhouette coherence +
# feature agreement) reaches the same bar, kept outright (its cameras explain the silhouettes);
# where neither does, the shape prior unless coherence's check beats it by more than AUTO_MARGIN.
# Chosen on validation data (mix2:val, 1 object per class, and val-clusters, 10 objects; 2/4/8
# views, the calibrated route's IoU@0.3 on each candidate's poses): mean 0.505 against 0.486 for
# the margin alone (coherence's poses score higher on their own measure, and won for 14 of 26
# category objects at 8 views although the shape prior's gave the better reconstruction).
AUTO_KEEP_SCORE = COLMAP_MIN_COHERENCE
AUTO_MARGIN = 0.01
# With fewer views than this the check cannot rank cameras (two silhouettes are as coherent under
# many wrong cameras as under the true ones: docs/poses.md) and the preferred order decides.
AUTO_CHECK_MIN_VIEWS = 3


def input_intrinsics(size: int = 224) -> torch.Tensor:
    """``(3, 3)`` K of a network input view (``size²``) made from an R2N2 render by the test crop."""
    K = r2n2_intrinsics(137)
    K[0, 2] -= (137 - 128) // 2
    K[1, 2] -= (137 - 128) // 2
    K[:2] *= size / 128
    return torch.tensor(K, dtype=torch.float32)


def crop_images(images: Sequence[np.ndarray], boxes: Sequence[tuple[int, int, int, int]], size: int = 224) -> list[np.ndarray]:
    """RGB(A) images ``(H_i, W_i, C)`` uint8 cropped by ``(left, top, width, height)`` (zeros outside) and resized → ``size²`` RGB uint8."""
    out = []
    for img, (left, top, w, h) in zip(images, boxes):
        a = np.asarray(img)[..., :3]
        crop = np.zeros((h, w, 3), np.uint8)
        y0, x0 = max(0, top), max(0, left)
        y1, x1 = min(a.shape[0], top + h), min(a.shape[1], left + w)
        if y1 > y0 and x1 > x0:
            crop[y0 - top : y1 - top, x0 - left : x1 - left] = a[y0:y1, x0:x1]
        out.append(cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if w > size else cv2.INTER_LINEAR))
    return out


def crop_masks(alphas: Sequence[np.ndarray], boxes: Sequence[tuple[int, int, int, int]], size: int = 224) -> torch.Tensor:
    """Alpha/masks ``(H_i, W_i)`` uint8 cropped by ``(left, top, width, height)`` (zeros outside) and resized → ``(V, size, size)`` in [0, 1]."""
    out = []
    for a, (left, top, w, h) in zip(alphas, boxes):
        a = np.asarray(a, dtype=np.float32) / (255.0 if np.asarray(a).dtype == np.uint8 else 1.0)
        crop = np.zeros((h, w), np.float32)
        y0, x0 = max(0, top), max(0, left)
        y1, x1 = min(a.shape[0], top + h), min(a.shape[1], left + w)
        if y1 > y0 and x1 > x0:
            crop[y0 - top : y1 - top, x0 - left : x1 - left] = a[y0:y1, x0:x1]
        interp = cv2.INTER_AREA if w > size else cv2.INTER_LINEAR
        out.append(cv2.resize(crop, (size, size), interpolation=interp))
    return torch.from_numpy(np.stack(out))


def shape_poses(
    probabilities: np.ndarray | torch.Tensor,
    placement: GridPlacement,
    masks: torch.Tensor,
    K: torch.Tensor | None = None,
    options: ShapePoseOptions | None = None,
    names: Sequence[str] | None = None,
) -> ShapePoseResult:
    """Cameras of the network input views ``masks (V, S, S)`` in the reconstruction's frame.

    ``K`` defaults to :func:`input_intrinsics` of the masks' size.
    """
    if K is None:
        K = input_intrinsics(masks.shape[-1])
    return estimate_shape_poses(torch.as_tensor(probabilities), placement, masks, K, options, names)


def _sim3_from_rotations(R_colmap: np.ndarray, R_shape: np.ndarray, C_colmap: np.ndarray, C_shape: np.ndarray, max_deg: float) -> tuple[Any, list[int]]:
    """Sim(3) COLMAP world → shape frame, robust to the shape prior's wrong views.

    Each view proposes the world rotation ``R_shapeᵀ R_colmap``; the proposal closest to the
    others (the medoid) picks the inliers within ``max_deg`` of it, whose proposals are averaged
    (chordal mean); scale and translation then fit the inliers' camera centres.
    """
    from calib.align import Sim3, _rotation_angle_deg

    prop = np.swapaxes(R_shape, -1, -2) @ R_colmap  # (N, 3, 3)
    n = len(prop)
    dist = np.stack([_rotation_angle_deg(prop, np.repeat(prop[k : k + 1], n, 0)) for k in range(n)])
    medoid = int(np.argmin(np.median(dist, axis=1)))
    inliers = [k for k in range(n) if dist[medoid, k] <= max_deg]
    U, _, Vt = np.linalg.svd(prop[inliers].sum(0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a = C_colmap[inliers] @ R.T
    b = C_shape[inliers]
    am, bm = a.mean(0), b.mean(0)
    s = float(((a - am) * (b - bm)).sum() / max(((a - am) ** 2).sum(), 1e-12))
    return Sim3(max(s, 1e-9), R, bm - max(s, 1e-9) * am), inliers


def merge_colmap_and_shape(colmap: Cameras, colmap_index: Sequence[int], shape: ShapePoseResult, max_deg: float = 20.0) -> tuple[Cameras, dict]:
    """COLMAP's cameras brought into the shape's frame; the views COLMAP dropped keep the shape prior's.

    The Sim(3) from COLMAP's world to the shape frame comes from the views both posed
    (:func:`_sim3_from_rotations`: rotation from the camera rotations, robust to views the shape
    prior got wrong, e.g. by a half turn; scale and translation from the centres). Views COLMAP
    registered keep COLMAP's (more accurate) pose. ``colmap`` are cameras of the same pixels as
    ``shape.cameras`` (already cropped and resized) for the views ``colmap_index``.

    Returns:
        ``(cameras (V,), report)`` with the similarity, the views that agreed, the rotation and
        centre disagreement of the two sources after alignment, and each view's source.

    Raises:
        ValueError: fewer than 3 views posed by both, or fewer than 2 of them agreeing.
    """
    from calib.align import _rotation_angle_deg

    idx = [int(i) for i in colmap_index]
    both = [k for k, i in enumerate(idx) if bool(shape.ok[i])]
    if len(both) < 3:
        raise ValueError(f"merging needs 3 views posed by both COLMAP and the shape prior, got {len(both)}")
    sel = torch.tensor([idx[k] for k in both])
    cb = colmap[torch.tensor(both)].to(torch.float64)
    ref = shape.cameras[sel].to(torch.float64)
    sim, inl = _sim3_from_rotations(cb.R.numpy(), ref.R.numpy(), cb.centers.numpy(), ref.centers.numpy(), max_deg)
    if len(inl) < 2:
        raise ValueError(f"only {len(inl)} of {len(both)} views agree between COLMAP and the shape prior")
    aligned = sim.apply_cameras(colmap.to(torch.float64))
    a_both = aligned[torch.tensor(both)]
    rot = _rotation_angle_deg(a_both.R.numpy(), ref.R.numpy())
    cen = 100 * np.linalg.norm(a_both.centers.numpy() - ref.centers.numpy(), axis=1) / np.linalg.norm(ref.centers.numpy(), axis=1)
    K, R, t = shape.cameras.K.clone(), shape.cameras.R.clone(), shape.cameras.t.clone()
    aligned = aligned.to(torch.float32)
    for k, i in enumerate(idx):
        R[i], t[i], K[i] = aligned.R[k], aligned.t[k], colmap.K[k].float()
    source = ["shape"] * len(shape.cameras)
    for i in idx:
        source[i] = "colmap"
    report = {
        "sim3_colmap_to_shape": sim.to_dict(),
        "views_compared": len(both),
        "views_agreeing": len(inl),
        "median_rotation_disagreement_deg": float(np.median(rot)),
        "median_center_disagreement_pct": float(np.median(cen)),
        "source": source,
    }
    return Cameras(K, R, t, shape.cameras.size.clone()), report


def view_masks(rgba_list: Sequence[np.ndarray], info: dict, size: int = 224) -> torch.Tensor:
    """Masks ``(V, size, size)`` of the views :func:`p2v.data.folder.prepare_views` made, from its ``info``.

    The alpha of each view is recomputed with the mask mode that view used and cropped by its
    crop box, so mask and network input share their pixels. A view without a mask (mode
    ``none``) has no silhouette to align: :class:`calib.shape_poses.ShapePoseError`.
    """
    from calib.shape_poses import ShapePoseError
    from p2v.data.folder import compute_alpha

    alphas, boxes = [], []
    for rgba, v in zip(rgba_list, info["views"]):
        if v["mask_mode"] == "none":
            raise ShapePoseError(f"{v['name']} has no object mask (no transparency, no uniform background): the shape prior needs silhouettes (try --mask grabcut)")
        alpha, _ = compute_alpha(rgba, v["mask_mode"], v["name"])
        alphas.append(alpha)
        boxes.append(tuple(int(x) for x in v["crop"]))
    return crop_masks(alphas, boxes, size)


def to_image_cameras(cams: Cameras, info: dict, image_sizes: Sequence[tuple[int, int]]) -> Cameras:
    """Cameras of the network input views (``info`` of ``prepare_views``) → cameras of the original images ``(W, H)``."""
    out = []
    for i, v in enumerate(info["views"]):
        left, top, side, _ = (float(x) for x in v["crop"])
        c = cams[i : i + 1].resized(int(side), int(side)).cropped(-left, -top, *image_sizes[i])
        out.append(c)
    return Cameras.stack([c[0] for c in out])


def to_input_cameras(cams: Cameras, info: dict, size: int = 224) -> Cameras:
    """Cameras of the original images → cameras of the network input views (the crop and resize of ``prepare_views``).

    Views decoded at a working size (``image_size`` in their info) get the cameras scaled to it first.
    """
    sizes = [v.get("image_size") for v in info["views"]]
    if all(sz is not None for sz in sizes):
        from p2v.data.folder import match_image_sizes

        cams = match_image_sizes(cams, [tuple(sz) for sz in sizes], [v.get("name", "view") for v in info["views"]], warn=False)
    c = torch.tensor([v["crop"] for v in info["views"]], dtype=cams.K.dtype)
    return cams.cropped(c[:, 0], c[:, 1], c[:, 2], c[:, 3]).resized(size, size)


def _colmap_usable(result, min_views: int = 3) -> tuple[bool, str]:
    """Whether a COLMAP result may be used by ``--poses auto``, and why not."""
    n = len(result.registered)
    check = result.report.get("check") or {}
    if n < min_views:
        return False, f"COLMAP registered {n} of {n + len(result.dropped)} views (needs {min_views})"
    if check and not check.get("passed", True):
        return False, "the COLMAP model failed its epipolar check"
    return True, f"COLMAP registered {n} of {n + len(result.dropped)} views and passed its check"


@dataclass
class PoseChoice:
    """The poses ``--poses shape|coherence|auto`` settled on.

    Attributes:
        branch: ``"colmap+shape"``, ``"colmap"``, ``"shape"``, ``"coherence"`` or ``"none"``.
        keep: indices of the views with a camera.
        cameras: their cameras ``(len(keep),)`` in the network input views' pixels, grid frame.
        reasons: why this branch, in the order the sources were tried.
        sim: COLMAP world → grid frame (None without COLMAP); points: COLMAP's sparse points.
        report: ``pose_estimation`` (COLMAP), ``shape_poses``, ``coherence_poses``, ``pose_merge``,
            ``pose_check`` entries.
        frame: ``"object"``: the uncalibrated reconstruction's canonical frame (shape prior,
            COLMAP merged into it), where that reconstruction may serve as the calibrated
            model's ``prior``; ``"free"``: a reference-free frame of the cameras' own (COLMAP
            alone, coherence: +Y up, the object centred, no canonical yaw), where it may not.
    """

    branch: str
    keep: list[int]
    cameras: Cameras | None
    reasons: list[str]
    sim: Any = None
    points: np.ndarray | None = None
    report: dict = dataclass_field(default_factory=dict)
    frame: str = "object"


def coherence_options(options: Any = None):
    """:class:`calib.coherence_poses.CoherencePoseOptions` for user photos (``options`` as given where set)."""
    from calib.coherence_poses import CoherencePoseOptions

    return options if options is not None else CoherencePoseOptions()


def coherence_poses(masks: torch.Tensor, images: Sequence[np.ndarray] | None = None, K: torch.Tensor | None = None, options: Any = None, names: Sequence[str] | None = None, features: bool = True):
    """Cameras of the network input views ``masks (V, S, S)`` from silhouette coherence, the SIFT pairs of
    ``images`` and their photo-consistency (``CoherencePoseOptions.photo_weight``).

    ``K`` defaults to :func:`input_intrinsics` of the masks' size. Returns ``(result, pairs)``:
    a :class:`calib.coherence_poses.CoherencePoseResult` (reference-free frame) and the feature
    pairs used.
    """
    from calib.coherence_poses import estimate_coherence_poses, match_views

    if K is None:
        K = input_intrinsics(masks.shape[-1])
    pairs = match_views(images, masks, K) if features and images is not None else []
    return estimate_coherence_poses(masks, K, coherence_options(options), names, pairs, images=images), pairs


def colmap_explains_silhouettes(masks: torch.Tensor, cams: Cameras, index: Sequence[int], pairs: Sequence[Any] = (), options: Any = None) -> tuple[bool, dict]:
    """Whether COLMAP's cameras ``cams`` of the views ``index`` (network input pixels) pass ``--poses auto``'s image check.

    COLMAP's own check is epipolar (its matches); this one asks the silhouettes: the coherence of
    the registered views' masks under its cameras must reach :data:`COLMAP_MIN_COHERENCE`. A
    few-view model that registered with wrong poses fails it.
    """
    from calib.coherence_poses import pose_check

    keep = list(index)
    remap = {k: i for i, k in enumerate(keep)}
    sub = [type(p)(remap[p.i], remap[p.j], p.rotation, p.inliers, p.weight) for p in pairs if p.i in remap and p.j in remap]
    check = pose_check(masks[torch.tensor(keep)], cams, sub, coherence_options(options))
    return check["coherence"] >= COLMAP_MIN_COHERENCE, check


def calibrated_reconstructor(model: Any, images: torch.Tensor, masks: torch.Tensor | None = None, bf16: bool = True):
    """The calibrated route as a :data:`calib.coherence_poses.Reconstructor` for :func:`calib.coherence_poses.alternate`.

    Args:
        model: a calibrated (LSM-Ctx-Fusion) model; images: ``(V, 3, S, S)`` the network input
            views; masks: ``(V, S, S)`` their silhouettes (for a model that takes them).

    Returns:
        ``cameras (V,) → (probabilities (R, R, R), placement)`` on the model's default grid in
        the cameras' frame (no prior: the frame is the cameras' own).
    """
    from p2v.reconstruct import reconstruct_calibrated

    def run(cams: Cameras):
        rec = reconstruct_calibrated(model, images, cams, bf16=bf16, masks=None if masks is None else masks[:, None].float())
        return torch.as_tensor(np.asarray(rec.probabilities)), rec.placement

    return run


def choose_by_check(
    candidates: Sequence[tuple[str, Cameras, Sequence[int]]],
    masks: torch.Tensor,
    pairs: Sequence[Any] = (),
    options: Any = None,
    margin: float = AUTO_MARGIN,
    keep_at: float | None = AUTO_KEEP_SCORE,
) -> tuple[int, list[str], dict]:
    """The ``--poses auto`` decision: the candidates' cameras scored against the images.

    Every candidate ``(name, cameras of its views, indices of those views)`` gets
    :func:`calib.coherence_poses.pose_check` on its views' masks (silhouette coherence plus the
    agreement with the feature pairs among those views). The candidates are listed in order of
    preference (COLMAP, the shape prior, coherence: the first two are the more accurate where
    they work); the first whose score reaches ``keep_at`` is chosen (its cameras explain the
    silhouettes: a source's own measure cannot outbid it there), else the first whose score is
    within ``margin`` of the best. With fewer than :data:`AUTO_CHECK_MIN_VIEWS` views the scores
    are reported but the first candidate is chosen: two silhouettes cannot tell right cameras
    from wrong ones (coherence's own 2-view poses fail on every set, and scored higher than the
    shape prior's on a category object whose reconstruction they cost 0.4 IoU).

    Returns:
        ``(index of the chosen candidate, reasons, report {name: check})``.
    """
    from calib.coherence_poses import pose_check

    report, scores = {}, []
    for name, cams, keep in candidates:
        keep = list(keep)
        sub = [p for p in pairs if p.i in keep and p.j in keep]
        remap = {k: i for i, k in enumerate(keep)}
        sub = [type(p)(remap[p.i], remap[p.j], p.rotation, p.inliers, p.weight) for p in sub]
        try:
            check = pose_check(masks[torch.tensor(keep)], cams, sub, coherence_options(options))
        except ValueError as e:  # e.g. fewer than two views
            check = {"score": float("-inf"), "error": str(e)}
        report[name] = check
        scores.append(check["score"])
    best = max(scores)
    listed = ", ".join(f"{n} {sc:.3f}" for (n, _, _), sc in zip(candidates, scores))
    explains = [i for i, sc in enumerate(scores) if keep_at is not None and sc >= keep_at]
    if len(masks) < AUTO_CHECK_MIN_VIEWS:
        pick = 0
        rule = f"with {len(masks)} views the check cannot rank cameras: the preferred order"
    elif explains:
        pick = explains[0]
        rule = f"the first in the preferred order that reaches {keep_at:g}"
    else:
        pick = next(i for i, sc in enumerate(scores) if sc >= best - margin)
        rule = (f"none reaches {keep_at:g}; " if keep_at is not None else "") + f"preferred order within {margin:g} of the best"
    reasons = [f"chose {candidates[pick][0]} by the image check (silhouette coherence + feature agreement: {listed}; {rule})"]
    return pick, reasons, report


def choose_poses(
    method: str,
    image_paths: Sequence,
    rgba: Sequence[np.ndarray],
    info: dict,
    shape_volume: Any,
    out,
    options: ShapePoseOptions | None = None,
    colmap_options: Any = None,
    coherence_opts: Any = None,
) -> PoseChoice:
    """The poses of ``--poses shape|coherence|auto``.

    ``shape``: the shape prior's views, if it posed at least 2. ``coherence``: silhouette
    coherence with SIFT pairs (:func:`coherence_poses`; reference-free frame). ``auto``: COLMAP
    if it registers ≥ 3 views, passes its epipolar check and its cameras explain the registered
    views' silhouettes (:func:`colmap_explains_silhouettes`), brought into the shape frame by a
    Sim(3) with the views it dropped posed by the shape prior (:func:`merge_colmap_and_shape`),
    else alone in the reference-free frame of :func:`calib.align.normalize_frame`; else the
    shape prior or coherence, whichever the check measured on the images prefers
    (:func:`choose_by_check`); the checks in ``report["pose_check"]``. No candidate: branch
    ``"none"``.

    Args:
        info: ``prepare_views``'s info for ``rgba``; shape_volume: the uncalibrated
            :class:`p2v.reconstruct.Reconstruction` of the same views (unused by ``coherence``).
        options, colmap_options, coherence_opts: the sources' options.
    """
    import time
    from pathlib import Path

    from calib.align import Sim3, normalize_frame
    from calib.coherence_poses import CoherencePoseError
    from calib.colmap import ColmapOptions, PoseEstimationError, estimate_poses
    from calib.shape_poses import ShapePoseError
    from p2v.errors import P2VError

    if method not in POSE_METHODS:
        raise P2VError(f"pose method must be one of {', '.join(POSE_METHODS)}, got {method!r}")
    names = [Path(p).name for p in image_paths]
    report: dict = {}
    reasons: list[str] = []
    colmap = None
    if method == "auto":
        t0 = time.perf_counter()
        try:
            colmap = estimate_poses(list(image_paths), Path(out) / "colmap", colmap_options or ColmapOptions())
            report["pose_estimation"] = {**colmap.report, "seconds": time.perf_counter() - t0}
            usable, why = _colmap_usable(colmap)
        except PoseEstimationError as e:
            usable, why = False, f"COLMAP failed ({e})"
        reasons.append(why)
        if not usable:
            colmap = None

    masks = None
    try:
        masks = view_masks(rgba, info)
    except ShapePoseError as e:
        reasons.append(f"no silhouettes ({e})")
        report["shape_poses"] = {"error": str(e)}

    shape = None
    if method in ("shape", "auto") and masks is not None:
        t0 = time.perf_counter()
        try:
            shape = shape_poses(shape_volume.probabilities, shape_volume.placement, masks, options=options, names=names)
            report["shape_poses"] = {**shape.report, "seconds": time.perf_counter() - t0}
            if int(shape.ok.sum()) < 2:
                reasons.append(f"the shape prior posed {int(shape.ok.sum())} of {len(names)} views (needs 2)")
                shape = None
        except ShapePoseError as e:
            reasons.append(f"the shape prior failed ({e})")
            report["shape_poses"] = {"error": str(e)}

    coherence, pairs = None, []
    if method in ("coherence", "auto") and masks is not None:
        t0 = time.perf_counter()
        try:
            images = crop_images(rgba, [tuple(int(x) for x in v["crop"]) for v in info["views"]], masks.shape[-1])
            coherence, pairs = coherence_poses(masks, images, options=coherence_opts, names=names)
            report["coherence_poses"] = {**coherence.report, "seconds": time.perf_counter() - t0}
        except CoherencePoseError as e:
            reasons.append(f"silhouette coherence failed ({e})")
            report["coherence_poses"] = {"error": str(e)}

    if colmap is not None and masks is not None:
        index = [names.index(n) for n in colmap.registered]
        ok, check = colmap_explains_silhouettes(masks, to_input_cameras(colmap.cameras, {"views": [info["views"][i] for i in index]}), index, pairs, coherence_opts)
        report["pose_check"] = {"colmap": check}
        if not ok:
            reasons.append(f"COLMAP's cameras do not explain the silhouettes (coherence {check['coherence']:.3f} < {COLMAP_MIN_COHERENCE:g})")
            colmap = None
    candidates: list[PoseChoice] = []
    if colmap is not None:
        index = [names.index(n) for n in colmap.registered]
        sub = {"views": [info["views"][i] for i in index]}
        merged_choice = None
        if shape is not None:
            try:
                merged, merge_report = merge_colmap_and_shape(to_input_cameras(colmap.cameras, sub), index, shape)
                keep = [i for i in range(len(names)) if i in index or bool(shape.ok[i])]
                report["pose_merge"] = merge_report
                d = merge_report["sim3_colmap_to_shape"]
                sim = Sim3(d["s"], np.asarray(d["R"]), np.asarray(d["t"]))
                why = f"merged with the shape prior's poses ({len(keep) - len(index)} view(s) COLMAP dropped)"
                merged_choice = PoseChoice("colmap+shape", keep, merged[torch.tensor(keep)], [why], sim, colmap.points, {}, "object")
            except ValueError as e:
                reasons.append(f"COLMAP not merged with the shape prior ({e})")
        if merged_choice is None:
            cams, sim = normalize_frame(colmap.cameras, colmap.points)
            merged_choice = PoseChoice("colmap", index, to_input_cameras(cams, sub), [], sim, colmap.points, {}, "free")
        candidates.append(merged_choice)
    if shape is not None:
        keep = [i for i in range(len(names)) if bool(shape.ok[i])]
        candidates.append(PoseChoice("shape", keep, shape.cameras[torch.tensor(keep)], [], None, None, {}, "object"))
    if coherence is not None:
        candidates.append(PoseChoice("coherence", list(range(len(names))), coherence.cameras, [], None, None, {}, "free"))
    if not candidates:
        return PoseChoice("none", [], None, reasons, None, None, report)
    pick = 0
    if method == "auto" and len(candidates) > 1 and candidates[0].branch not in ("colmap", "colmap+shape"):
        pick, why, checks = choose_by_check([(c.branch, c.cameras, c.keep) for c in candidates], masks, pairs, coherence_opts)
        report["pose_check"] = {**report.get("pose_check", {}), **checks}
        reasons.extend(why)
    chosen = candidates[pick]
    chosen.report, chosen.reasons = report, reasons + chosen.reasons
    return chosen


def reconstruct_with_pose_prior(
    method: str,
    image_paths: Sequence,
    rgba: Sequence[np.ndarray],
    out,
    report: dict,
    model: str | None = None,
    lsm_model: str | None = None,
    mask_mode: str = "auto",
    chunk: int = 16,
    bf16: bool = True,
    options: ShapePoseOptions | None = None,
    colmap_options: Any = None,
):
    """``p2v reconstruct --poses shape|auto``: choose the poses (:func:`choose_poses`), run the route they allow.

    The uncalibrated reconstruction is made first (the shape prior needs it, and it is the
    result where no poses are found). ``report`` gets ``route``, ``poses`` (the branch),
    ``pose_reason`` and the pose sources' reports.

    Returns:
        ``(reconstruction, info, sim, points, cameras)``: ``info`` of ``prepare_views``; ``sim``
        the similarity COLMAP world → grid frame and ``points`` COLMAP's sparse points (None
        without COLMAP), for the outputs in COLMAP's frame; ``cameras`` of the views used, in
        the original images' pixels and the grid frame (None on the uncalibrated fallback).
    """
    from pathlib import Path

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.folder import prepare_views
    from p2v.reconstruct import reconstruct_calibrated, reconstruct_uncalibrated

    names = [Path(p).name for p in image_paths]
    views, _, info = prepare_views(rgba, None, mask_mode=mask_mode, names=names)
    net, meta = load_checkpoint(resolve_model(model, "uncalibrated"))
    uncal = reconstruct_uncalibrated(net, views, chunk=chunk, bf16=bf16)
    report["uncalibrated_model"] = meta.get("name", str(model or "bundled"))
    choice = choose_poses(method, image_paths, rgba, info, uncal, out, options, colmap_options)
    report.update(choice.report)
    reason = "; ".join(choice.reasons) if choice.reasons else "poses from the shape prior, as asked"
    if choice.branch == "none":
        report.update(route="uncalibrated (fallback)", poses="none", pose_reason=reason, fallback_reason=reason)
        return uncal, info, None, None, None
    if choice.sim is not None:
        report["similarity_colmap_to_grid"] = choice.sim.matrix().tolist()
    keep = choice.keep
    lsm, lmeta = load_checkpoint(resolve_model(lsm_model, "calibrated"))
    recon = reconstruct_calibrated(lsm, views[torch.tensor(keep)], choice.cameras, bf16=bf16)
    report.update(
        route="calibrated",
        poses=choice.branch,
        pose_reason=reason,
        model=lmeta.get("name", str(lsm_model or "bundled")),
        views_used=[names[i] for i in keep],
        dropped=[n for i, n in enumerate(names) if i not in keep],
    )
    shown = to_image_cameras(choice.cameras, {"views": [info["views"][i] for i in keep]}, [(rgba[i].shape[1], rgba[i].shape[0]) for i in keep])
    return recon, info, choice.sim, choice.points, shown


def poses_for_images(
    method: str,
    image_paths: Sequence,
    out,
    model: str | None = None,
    mask_mode: str = "auto",
    options: ShapePoseOptions | None = None,
    colmap_options: Any = None,
    masks: Any = None,
    coherence_opts: Any = None,
):
    """``p2v poses --method shape|coherence|auto``: cameras of the images ``(len(names),)`` in their own pixels, the grid frame.

    The views are decoded at the working size (:func:`p2v.data.folder.load_views`); ``masks``:
    a folder of the user's mask files (mask mode ``file``).

    Returns:
        ``(cameras, names, report)`` for the views that got a camera; raises
        :class:`calib.shape_poses.ShapePoseError` when no source posed the views.
    """
    from pathlib import Path

    from calib.shape_poses import ShapePoseError
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.folder import load_views, match_image_sizes, prepare_views
    from p2v.reconstruct import reconstruct_uncalibrated

    loaded = load_views(image_paths, masks=masks)
    rgba = [im.rgba for im in loaded]
    if masks is not None:
        mask_mode = "file"
    names = [Path(p).name for p in image_paths]
    views, _, info = prepare_views(rgba, None, mask_mode=mask_mode, names=names)
    uncal = None
    if method != "coherence":  # coherence needs no network
        net, _ = load_checkpoint(resolve_model(model, "uncalibrated"))
        uncal = reconstruct_uncalibrated(net, views)
    choice = choose_poses(method, image_paths, rgba, info, uncal, out, options, colmap_options, coherence_opts)
    if choice.branch == "none":
        raise ShapePoseError("; ".join(choice.reasons))
    keep = choice.keep
    cams = to_image_cameras(choice.cameras, {"views": [info["views"][i] for i in keep]}, [(rgba[i].shape[1], rgba[i].shape[0]) for i in keep])
    cams = match_image_sizes(cams, [loaded[i].original_size for i in keep], [names[i] for i in keep], warn=False)
    report = {
        **choice.report,
        "method": method,
        "poses": choice.branch,
        "frame": choice.frame,
        "pose_reason": "; ".join(choice.reasons),
        "registered": [names[i] for i in keep],
        "dropped": [n for i, n in enumerate(names) if i not in keep],
    }
    return cams, [names[i] for i in keep], report


def dataset_view_masks(data, taxonomy_id: str, model_id: str, view_ids: Sequence[int], crop: tuple[float, float, float, float], size: int = 224) -> torch.Tensor:
    """Alpha masks ``(V, size, size)`` of an R2N2-layout object's views, cropped and resized like the test inputs."""
    from pathlib import Path

    from PIL import Image

    folder = Path(data) / "ShapeNetRendering" / taxonomy_id / model_id / "rendering"
    alphas = [np.asarray(Image.open(folder / f"{int(v):02d}.png").convert("RGBA"))[..., 3] for v in view_ids]
    box = tuple(round(c) for c in crop)
    return crop_masks(alphas, [box] * len(alphas), size)


def poses_for_sample(
    volume: torch.Tensor,
    placement: GridPlacement,
    masks: torch.Tensor,
    K: torch.Tensor,
    colmap: tuple[Cameras, list[int]] | None = None,
    options: ShapePoseOptions | None = None,
) -> PoseChoice:
    """``calibrated-shape`` / ``calibrated-auto`` of ``p2v compare``: the poses of one data-set sample's views.

    Args:
        volume: ``(R, R, R)`` the uncalibrated prediction from the same views.
        masks: ``(V, S, S)`` masks of the network input views; K ``(V, 3, 3)`` their intrinsics.
        colmap: a usable COLMAP result (``≥ 3`` views, check passed) as cameras of the input
            views it registered and their indices; merged into the shape frame as in ``auto``,
            COLMAP alone (reference-free frame) where the shape prior cannot be merged.
    """
    from calib.align import normalize_frame
    from calib.shape_poses import ShapePoseError

    reasons: list[str] = []
    report: dict = {}
    shape = None
    try:
        shape = shape_poses(volume, placement, masks, K, options)
        report["shape_poses"] = shape.report
        if int(shape.ok.sum()) < 2:
            reasons.append(f"the shape prior posed {int(shape.ok.sum())} views")
            shape = None
    except ShapePoseError as e:
        reasons.append(f"the shape prior failed ({e})")
    if colmap is not None:
        cams, index = colmap
        if shape is not None:
            try:
                merged, rep = merge_colmap_and_shape(cams, index, shape)
                keep = [i for i in range(len(masks)) if i in index or bool(shape.ok[i])]
                report["pose_merge"] = rep
                return PoseChoice("colmap+shape", keep, merged[torch.tensor(keep)], reasons, None, None, report)
            except ValueError as e:
                reasons.append(f"not merged ({e})")
        normed, sim = normalize_frame(cams)
        return PoseChoice("colmap", list(index), normed, reasons, sim, None, report)
    if shape is not None:
        keep = [i for i in range(len(masks)) if bool(shape.ok[i])]
        return PoseChoice("shape", keep, shape.cameras[torch.tensor(keep)], reasons, None, None, report)
    return PoseChoice("none", [], None, reasons, None, None, report)
