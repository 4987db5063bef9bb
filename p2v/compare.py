"""Compare reconstruction routes on exactly the same objects and views.

A row of the comparison is a **pose source** (where the cameras of the first ``n`` views come
from) paired with a **method** (what turns views and cameras into a volume). Every row is one
entry of :data:`ENTRIES`; the comparison loop (:func:`compare`) asks each row the same two
questions for every object and view count: *cameras for these views, or why not*
(:meth:`Row.cameras`, a :class:`Poses`) and *a volume from them* (:meth:`Row.volume`, a
:class:`Volume`). Adding a route is one entry.

Pose sources:

* ``none``: no cameras (the uncalibrated route needs none).
* ``gt``: the data set's cameras.
* ``colmap``: COLMAP on the high-resolution copies (``ShapeNetRenderingHR``) of the same n
  views, brought into the data set's frame by a Sim(3) alignment of the camera centres (what
  an evaluation with reference poses can do).
* ``colmap-free``: the same COLMAP poses brought into the grid frame by the reference-free
  normalisation (what real use can do); the volume is then resampled into the data set's
  frame for scoring through the similarity between the two camera sets.
* ``shape``: poses from the shape prior: the uncalibrated prediction from the same n views
  posed against their alpha masks (``p2v.pose_prior``, R2N2's camera distribution as the
  prior), in the object frame, no alignment to the reference.
* ``coherence``: silhouette coherence (:func:`p2v.pose_prior.coherence_poses`: the n views'
  masks against each other, SIFT pairs of the input images; R2N2's camera band as the prior),
  no category prior, in a reference-free frame; its volume is resampled into the data set's
  frame through the similarity fixed by the **first view's ground-truth camera only**
  (:func:`calib.align.first_view_gauge`: rotation ``R0_gtᵀ R0_est``, the point the estimate's
  cameras look at onto the data set's origin, scale from camera 0's distance to it; no search
  against the ground-truth shape or the other cameras). Its rotation errors are relative to
  the first view.
* ``auto``: what ``--poses auto`` does: COLMAP where it registers ≥ 3 of the n views, passes
  its check and explains their silhouettes (:func:`p2v.pose_prior.colmap_explains_silhouettes`),
  merged into the shape frame; else the shape prior or coherence, whichever the image check of
  :func:`p2v.pose_prior.choose_by_check` prefers; else none. ``pose_branches`` counts the
  branches.

Methods:

* ``uncalibrated``: Pix2Vox++ on the first n views.
* ``calibrated``: LSM-Ctx-Fusion with the row's cameras (the views' silhouettes as ``masks``
  where the model takes them, the uncalibrated prediction as ``prior`` where it takes one).
* ``visual-hull``: silhouette carving (:func:`calib.hull.visual_hull`): the voxels whose
  projection touches every view's silhouette (so the hull contains the voxelised object, as
  in the accuracy tables); no learning, the classical anchor.

Every method sees the same views: the images and masks of the network input (the test crop,
resized to 224², :func:`p2v.data.augment.preprocess_masks` for the masks), the cameras of those
images, and the voxel file's grid placement.

When a pose source gives no cameras (COLMAP registers fewer than three of the n views, always
at n = 1 and 2: the Sim(3) alignment and the scoring similarity need three camera centres; the
shape prior at one view), the object is counted in ``failed_poses`` and scored by the
fallback, the uncalibrated route, never dropped. Views a source did not pose are left out of
that row's reconstruction.

Timings per row and view count, per object: ``pose_seconds_per_object`` (rows whose source
estimates poses) is what getting the cameras cost, including what the estimator needs first
(the uncalibrated reconstruction of the shape prior, COLMAP for ``auto`` and the alignment);
``seconds_per_object`` is the reconstruction from those cameras (the uncalibrated one where
a row falls back, plus the uncalibrated prior where the calibrated model takes one). A pose
estimate shared by two rows (``calibrated-shape``, ``visual-hull-shape``) is computed once and
its cost reported in both.
"""

from __future__ import annotations

import tempfile
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from calib.align import first_view_gauge, gauge_ref_to_est
from calib.cameras import Cameras
from p2v.errors import P2VError
from p2v.grid import GridPlacement


@dataclass
class CompareConfig:
    data: str
    out: str
    views: tuple[int, ...] = (1, 2, 4, 8)
    routes: tuple[str, ...] = ("uncalibrated", "calibrated-gt", "calibrated-colmap", "visual-hull-gt")
    split_file: str | None = None
    subset: str = "test"
    categories: list[str] | None = None
    max_objects_per_category: int | None = None
    threshold: float = 0.3
    fscore: bool = True
    uncalibrated_model: str | None = None
    calibrated_model: str | None = None
    bf16: bool = True  # the inference fast path's bf16 (where the CPU has it)


# --------------------------------------------------------------------------- the two answers


@dataclass
class Poses:
    """A pose source's answer for the first ``n`` views of one object.

    Attributes:
        cameras: ``(len(keep),)`` cameras of the network input views (224² pixels), in the
            object's grid frame unless ``grid`` is set; ``None``: no cameras, ``reason`` says why.
        keep: indices (into the first n views) of the views with a camera.
        reason: why there are no cameras (or how they were chosen).
        seconds: what getting them cost (module docstring, "Timings").
        branch: the ``auto``/``shape`` branch taken (counted in ``pose_branches``); ``None``
            for sources without branches.
        registered: views COLMAP registered (COLMAP sources; 0 where it did not run).
        rotation_errors_deg: per posed view, the angle to the data set's rotation.
        grid: the grid the cameras' frame calls its own (reference-free frames), with
            ``to_grid``: the 4×4 similarity taking object-frame points into that frame.
    """

    cameras: Cameras | None
    keep: list[int] = field(default_factory=list)
    reason: str = ""
    seconds: float = 0.0
    branch: str | None = None
    registered: int | None = None
    rotation_errors_deg: list[float] = field(default_factory=list)
    grid: GridPlacement | None = None
    to_grid: np.ndarray | None = None


@dataclass
class Volume:
    """A method's answer: occupancy probabilities ``(R, R, R)`` on the object's grid, what they cost, and whether they are the fallback."""

    prob: torch.Tensor
    seconds: float
    fallback: bool = False


class PoseSource(Protocol):
    key: str  # names the cached answer, shared by every row with this source
    estimates: bool  # True: report pose_seconds_per_object (the cameras are estimated, not given)

    def poses(self, obj: ObjectViews, n: int) -> Poses: ...


class Method(Protocol):
    needs_cameras: bool
    checkpoint: str | None  # "uncalibrated" / "calibrated": the model it runs (loaded once); None: no network

    def volume(self, obj: ObjectViews, n: int, poses: Poses) -> Volume: ...


@dataclass(frozen=True)
class Row:
    """One row of ``p2v compare``: a pose source and a method."""

    source: PoseSource
    method: Method

    def cameras(self, obj: ObjectViews, n: int) -> Poses:
        """Cameras for the first ``n`` views of ``obj``, or why not (computed once per object, source and n)."""
        return obj.poses(self.source, n)

    def volume(self, obj: ObjectViews, n: int, poses: Poses) -> Volume:
        """A volume on the object's grid from ``poses``: the fallback where the method needs cameras and there are none."""
        if self.method.needs_cameras and poses.cameras is None:
            u = obj.uncalibrated(n)
            return Volume(u.prob, u.seconds, fallback=True)
        vol = self.method.volume(obj, n, poses)
        if poses.to_grid is not None:  # reference-free frame: resampled into the data set's for scoring
            t0 = time.perf_counter()
            prob = resample_to_frame(vol.prob, poses.grid, obj.grid, poses.to_grid)
            vol = Volume(prob, vol.seconds + time.perf_counter() - t0)
        return vol


# --------------------------------------------------------------------------- one object


@dataclass
class Setting:
    """What every object of a comparison shares: config, models, data root, scratch folder."""

    cfg: CompareConfig
    uncal: torch.nn.Module
    cal: torch.nn.Module | None
    tmp: Path
    crop: tuple[float, float, float, float]  # the test crop of a 137² render (pre_crop)
    colmap_options: Any = None
    shape_options: Any = None
    coherence_options: Any = None


class ObjectViews:
    """One data-set object (a collated sample of one) and the answers computed for it so far.

    The uncalibrated prediction, COLMAP's result and each pose source's cameras are computed
    at most once per view count and shared by the rows that need them, with their cost.
    """

    def __init__(self, setting: Setting, sample: dict[str, Any], index: int):
        self.setting, self.sample, self.index = setting, sample, index
        self.taxonomy_id, self.model_id = sample["taxonomy_id"][0], sample["model_id"][0]
        self.view_ids = [int(v) for v in sample["view_ids"][0]]
        self.gt_cameras = Cameras(sample["K"][0], sample["R"][0], sample["t"][0], sample["image_size"][0])
        resolution = int(sample["voxels"].shape[-1])
        self.grid = GridPlacement(resolution, tuple(float(v) for v in sample["grid_translate"][0]), float(sample["grid_scale"][0]))
        self._masks: torch.Tensor | None = None
        self._cache: dict[tuple[str, int], Any] = {}

    @property
    def masks(self) -> torch.Tensor:
        """``(V, 1, S, S)`` silhouettes of the input views in [0, 1] (the sample's, else read from the renders)."""
        if self._masks is None:
            if "masks" in self.sample:
                self._masks = self.sample["masks"][0].float()
            else:
                from p2v.pose_prior import dataset_view_masks

                size = int(self.sample["images"].shape[-1])
                m = dataset_view_masks(self.setting.cfg.data, self.taxonomy_id, self.model_id, self.view_ids, self.setting.crop, size)
                self._masks = m.float()[:, None]
        return self._masks

    def hr_paths(self, n: int) -> list[Path]:
        folder = Path(self.setting.cfg.data) / "ShapeNetRenderingHR" / self.taxonomy_id / self.model_id / "rendering"
        return [folder / f"{v:02d}.png" for v in self.view_ids[:n]]

    def _once(self, key: tuple[str, int], make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def poses(self, source: PoseSource, n: int) -> Poses:
        return self._once(("poses:" + source.key, n), lambda: source.poses(self, n))

    def uncalibrated(self, n: int) -> Volume:
        """Pix2Vox++ on the first ``n`` views, timed alone."""

        def run() -> Volume:
            from p2v.evaluate import predict_view_counts
            from p2v.models.inference import inference_autocast
            from p2v.routes import get_route

            t0 = time.perf_counter()
            with inference_autocast(self.setting.uncal):
                prob = predict_view_counts(self.setting.uncal, get_route("uncalibrated"), {"images": self.sample["images"][:, :n]}, (n,))[n][0]
            return Volume(prob, time.perf_counter() - t0)

        return self._once(("uncalibrated", n), run)

    def colmap(self, n: int) -> tuple[Any, float]:
        """COLMAP on the HR copies of the first ``n`` views: ``(result or None where it failed, seconds)``."""

        def run():
            from calib.colmap import ColmapOptions, PoseEstimationError, estimate_poses

            paths = self.hr_paths(n)
            if not all(p.exists() for p in paths):
                raise P2VError("COLMAP routes need the high-resolution copies (ShapeNetRenderingHR); render with --hr-size", paths[0].parent)
            t0 = time.perf_counter()
            try:
                res = estimate_poses(paths, self.setting.tmp / f"{self.index}-{n}", self.setting.colmap_options or ColmapOptions())
            except PoseEstimationError:
                res = None
            return res, time.perf_counter() - t0

        return self._once(("colmap", n), run)

    def colmap_input_cameras(self, result) -> tuple[Cameras, list[int]]:
        """A COLMAP result's cameras as cameras of the network input views, and the indices of those views."""
        names = [p.name for p in self.hr_paths(len(self.view_ids))]
        keep = [names.index(r) for r in result.registered]
        return _colmap_cameras_to_input_frame(result.cameras, 137, self.setting.crop, int(self.sample["images"].shape[-1])), keep


# --------------------------------------------------------------------------- pose sources


class NoPoses:
    key, estimates = "none", False

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        return Poses(None, list(range(n)), "no cameras needed")


class DatasetPoses:
    key, estimates = "gt", False

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        return Poses(obj.gt_cameras[:n], list(range(n)), "the data set's cameras")


class ColmapPoses:
    """COLMAP, aligned to the reference by a Sim(3) of the camera centres (``frame="aligned"``) or reference-free (``"free"``)."""

    estimates = True

    def __init__(self, frame: str = "aligned"):
        self.frame = frame
        self.key = "colmap" if frame == "aligned" else f"colmap-{frame}"

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        from calib.align import align_cameras, normalize_frame, umeyama

        if n < 2:
            return Poses(None, reason="COLMAP needs at least two views", registered=0)
        result, seconds = obj.colmap(n)
        registered = 0 if result is None else len(result.registered)
        if registered < 3:  # a Sim(3) from camera centres needs three
            return Poses(None, reason=f"COLMAP registered {registered} of {n} views (needs 3)", seconds=seconds, registered=registered)
        t0 = time.perf_counter()
        est, keep = obj.colmap_input_cameras(result)
        ref = obj.gt_cameras[keep]
        if self.frame == "aligned":
            aligned, _, errs = align_cameras(est, ref)
            rot = np.asarray(errs["rotation_deg"]).tolist()
            return Poses(aligned, keep, "COLMAP, Sim(3) to the reference", seconds + time.perf_counter() - t0, registered=registered, rotation_errors_deg=rot)
        normed, _ = normalize_frame(est, result.points)
        # The similarity taking data-set-frame points into the normalised frame, from the camera centres.
        s, Rm, tv = umeyama(ref.centers.double().numpy(), normed.centers.double().numpy())
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = s * Rm, tv
        own = GridPlacement(obj.grid.resolution)
        return Poses(normed, keep, "COLMAP, reference-free frame", seconds + time.perf_counter() - t0, registered=registered, grid=own, to_grid=m)


class ShapePriorPoses:
    """The shape prior (``method="shape"``), or COLMAP merged into it where usable (``"auto"``)."""

    estimates = True

    def __init__(self, method: str = "shape"):
        self.key = self.method = method

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        from calib.align import _rotation_angle_deg, align_cameras
        from calib.shape_poses import r2n2_options
        from p2v.pose_prior import poses_for_sample

        if n < 2:
            return Poses(None, reason="the shape prior needs at least two views", branch="none")
        seconds, colmap = 0.0, None
        if self.method == "auto" and n >= 3:
            res, seconds = obj.colmap(n)
            check = (res.report.get("check") or {}) if res is not None else {}
            if res is not None and len(res.registered) >= 3 and check.get("passed", True):
                colmap = obj.colmap_input_cameras(res)
        if self.method == "auto" and colmap is None:  # no usable COLMAP: the shape prior's answer, computed once
            shape = obj.poses(SHAPE, n)
            return replace(shape, seconds=seconds + shape.seconds)
        u = obj.uncalibrated(n)
        t0 = time.perf_counter()
        choice = poses_for_sample(u.prob, obj.grid, obj.masks[:n, 0], obj.gt_cameras.K[:n], colmap, obj.setting.shape_options or r2n2_options())
        seconds += u.seconds + time.perf_counter() - t0
        reason = "; ".join(choice.reasons)
        if choice.branch == "none":
            return Poses(None, reason=reason, seconds=seconds, branch="none")
        keep, cams, ref = choice.keep, choice.cameras, obj.gt_cameras[torch.tensor(choice.keep)]
        errors: list[float] = []
        if choice.branch == "colmap":  # reference-free frame: aligned to the reference for scoring, as calibrated-colmap
            cams, _, _ = align_cameras(cams, ref)
        else:
            errors = _rotation_angle_deg(cams.R.double().numpy(), ref.R.double().numpy()).tolist()
        return Poses(cams, list(keep), reason, seconds, branch=choice.branch, rotation_errors_deg=errors)


def input_rgb(sample: dict[str, Any], n: int) -> list[np.ndarray]:
    """The first ``n`` network input images of a collated sample as ``(S, S, 3)`` uint8 RGB (undoing the mean/std 0.5 normalisation)."""
    x = (sample["images"][0, :n].float() * 0.5 + 0.5).clamp(0, 1) * 255
    return [np.ascontiguousarray(v.permute(1, 2, 0).round().to(torch.uint8).numpy()) for v in x]


class CoherencePoses:
    """Silhouette coherence with SIFT pairs and photo-consistency, no category prior; a reference-free frame (module docstring)."""

    key, estimates = "coherence", True

    def pairs(self, obj: ObjectViews, n: int) -> list:
        from calib.coherence_poses import match_views

        return obj._once(("coherence-pairs", n), lambda: match_views(input_rgb(obj.sample, n), obj.masks[:n, 0], obj.gt_cameras.K[:n]))

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        from calib.coherence_poses import CoherencePoseError, estimate_coherence_poses, r2n2_coherence_options, relative_rotation_deg

        if n < 2:
            return Poses(None, reason="silhouette coherence needs at least two views", branch="none")
        t0 = time.perf_counter()
        try:
            pairs = self.pairs(obj, n)
            res = estimate_coherence_poses(
                obj.masks[:n, 0], obj.gt_cameras.K[:n], obj.setting.coherence_options or r2n2_coherence_options(), pairs=pairs, images=input_rgb(obj.sample, n)
            )
        except CoherencePoseError as e:
            return Poses(None, reason=f"silhouette coherence failed ({e})", seconds=time.perf_counter() - t0, branch="none")
        gt = obj.gt_cameras[:n]
        to_est = gauge_ref_to_est(*first_view_gauge(res.cameras, gt, res.look_at))
        errors = relative_rotation_deg(res.cameras.R, gt.R)[1:].tolist()
        return Poses(res.cameras, list(range(n)), "silhouette coherence, first-view gauge", time.perf_counter() - t0, branch="coherence",
                     rotation_errors_deg=errors, grid=GridPlacement(obj.grid.resolution), to_grid=to_est)


class AutoPoses:
    """What ``--poses auto`` chooses: COLMAP (merged with the shape prior), the shape prior or coherence, by the image check."""

    key, estimates = "auto", True

    def poses(self, obj: ObjectViews, n: int) -> Poses:
        from p2v.pose_prior import choose_by_check, colmap_explains_silhouettes

        if n < 2:
            return Poses(None, reason="poses need at least two views", branch="none")
        found, reasons, seconds = [], [], 0.0
        if n >= 3 and all(p.exists() for p in obj.hr_paths(n)):
            res, sec = obj.colmap(n)
            check = (res.report.get("check") or {}) if res is not None else {}
            if res is not None and len(res.registered) >= 3 and check.get("passed", True):
                t0 = time.perf_counter()
                cams, keep = obj.colmap_input_cameras(res)
                ok, _ = colmap_explains_silhouettes(obj.masks[:n, 0], cams, keep, COHERENCE.pairs(obj, n), obj.setting.coherence_options)
                if ok:  # COLMAP merged into the shape frame (or alone), as --poses auto
                    chosen = SHAPE_AUTO.poses(obj, n)
                    return replace(chosen, reason="COLMAP explains the silhouettes; " + chosen.reason, seconds=chosen.seconds + time.perf_counter() - t0)
                seconds += sec + time.perf_counter() - t0
                reasons.append("COLMAP's cameras do not explain the silhouettes")
            else:
                seconds += sec
                reasons.append("COLMAP not usable")
        found = [obj.poses(source, n) for source in (SHAPE, COHERENCE)]
        cands = [p for p in found if p.cameras is not None]
        seconds += sum(p.seconds for p in found)
        if not cands:
            return Poses(None, reason="; ".join(reasons + [p.reason for p in found]), seconds=seconds, branch="none")
        t0 = time.perf_counter()
        pick, why, _ = choose_by_check([(p.branch, p.cameras, p.keep) for p in cands], obj.masks[:n, 0], COHERENCE.pairs(obj, n), obj.setting.coherence_options)
        chosen = cands[pick]
        return replace(chosen, reason="; ".join(reasons + why), seconds=seconds + time.perf_counter() - t0)


# --------------------------------------------------------------------------- methods


class Uncalibrated:
    needs_cameras, checkpoint = False, "uncalibrated"

    def volume(self, obj: ObjectViews, n: int, poses: Poses) -> Volume:
        return obj.uncalibrated(n)


class Calibrated:
    """LSM-Ctx-Fusion from the posed views; ``masks=`` and ``prior=`` where the model's config asks for them."""

    needs_cameras, checkpoint = True, "calibrated"

    def volume(self, obj: ObjectViews, n: int, poses: Poses) -> Volume:
        from p2v.models.inference import inference_autocast

        model, keep, cams = obj.setting.cal, torch.tensor(poses.keep), poses.cameras
        grid = poses.grid or obj.grid
        cfg = model.config
        extra, seconds = {}, 0.0
        if getattr(cfg, "needs_masks", False):
            extra["masks"] = obj.masks[keep][None]
        if getattr(cfg, "prior_input", False) and poses.grid is None:  # the prior lives in the object's grid frame
            u = obj.uncalibrated(n)
            extra["prior"], seconds = u.prob[None], u.seconds
            extra["gate_prior"] = poses.branch != "shape"  # shape-prior poses are that prior aligned: no gate
        t0 = time.perf_counter()
        with inference_autocast(model):
            out = model(
                obj.sample["images"][:, keep],
                cams.K[None].float(),
                cams.R[None].float(),
                cams.t[None].float(),
                cams.size[None].float(),
                torch.tensor([grid.translate], dtype=torch.float32),
                torch.tensor([grid.scale], dtype=torch.float32),
                **extra,
            )
        return Volume(out.volume[0].float(), seconds + time.perf_counter() - t0)


class VisualHull:
    """Silhouette carving on the grid from the posed views' masks (:func:`calib.hull.visual_hull`).

    ``footprint=True``: a voxel is kept where its projection touches every silhouette, so the
    hull contains the voxelised object (the data sets' "touch" voxels; the accuracy tables'
    hull); ``False``: where its centre projects inside every silhouette.
    """

    needs_cameras, checkpoint = True, None

    def __init__(self, footprint: bool = True):
        self.footprint = footprint

    def volume(self, obj: ObjectViews, n: int, poses: Poses) -> Volume:
        from calib.hull import visual_hull

        grid = poses.grid or obj.grid
        t0 = time.perf_counter()
        occ = visual_hull(obj.masks[torch.tensor(poses.keep), 0], poses.cameras, grid.centers(), footprint=self.footprint)
        return Volume(occ.float(), time.perf_counter() - t0)


# --------------------------------------------------------------------------- the rows

NO_POSES, GT, COLMAP, COLMAP_FREE, SHAPE, SHAPE_AUTO = NoPoses(), DatasetPoses(), ColmapPoses("aligned"), ColmapPoses("free"), ShapePriorPoses("shape"), ShapePriorPoses("auto")
COHERENCE, AUTO = CoherencePoses(), AutoPoses()
UNCALIBRATED, CALIBRATED, VISUAL_HULL = Uncalibrated(), Calibrated(), VisualHull()

ENTRIES: dict[str, Row] = {
    # name: Row(pose source, method). A new route (a pose method, a reconstruction method) is one entry.
    "uncalibrated": Row(NO_POSES, UNCALIBRATED),
    "calibrated-gt": Row(GT, CALIBRATED),
    "calibrated-colmap": Row(COLMAP, CALIBRATED),
    "calibrated-colmap-free": Row(COLMAP_FREE, CALIBRATED),
    "calibrated-shape": Row(SHAPE, CALIBRATED),
    "calibrated-coherence": Row(COHERENCE, CALIBRATED),
    "calibrated-auto": Row(AUTO, CALIBRATED),
    "visual-hull-gt": Row(GT, VISUAL_HULL),
    "visual-hull-shape": Row(SHAPE, VISUAL_HULL),
    "visual-hull-colmap": Row(COLMAP, VISUAL_HULL),
}
ROUTES = tuple(ENTRIES)


# --------------------------------------------------------------------------- the comparison


def compare(cfg: CompareConfig, progress: bool = True, predictions=None) -> dict[str, Any]:
    """Score every row in ``cfg.routes`` at every view count; the summary dict of compare.json.

    ``predictions`` (a :class:`p2v.report.PredictionStore`) receives every scored prediction
    with its IoU, and keeps what compare.html shows.
    """
    from tqdm import tqdm

    from p2v.data.r2n2 import collate

    rows, views = _check(cfg)
    ds, uncal, cal = _setup(cfg, rows)
    stats = RowStats(cfg, predictions)
    with torch.inference_mode(), tempfile.TemporaryDirectory(prefix="p2v-compare-") as tmp:
        setting = Setting(cfg, uncal, cal, Path(tmp), pre_crop(ds.preprocess))
        for idx in tqdm(range(len(ds)), desc="comparing", disable=not progress):
            obj = ObjectViews(setting, collate([ds[idx]]), idx)
            for name, row in rows.items():
                for n in views:
                    poses = row.cameras(obj, n)
                    stats.add(name, n, obj.sample, row.source, poses, row.volume(obj, n, poses))
    return stats.summary(cfg, views, len(ds))


def _check(cfg: CompareConfig) -> tuple[dict[str, Row], tuple[int, ...]]:
    bad = [r for r in cfg.routes if r not in ENTRIES]
    if bad:
        raise P2VError(f"unknown route(s) {bad}; choose from {', '.join(ENTRIES)}")
    views = tuple(sorted(set(cfg.views)))
    if not views or views[0] < 1:
        raise P2VError("view counts must be at least 1")
    return {r: ENTRIES[r] for r in cfg.routes}, views


def _setup(cfg: CompareConfig, rows: dict[str, Row]):
    """The data set and the models the rows need: ``(dataset, uncalibrated, calibrated or None)``."""
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.models.inference import inference_model

    uncal, meta = load_checkpoint(resolve_model(cfg.uncalibrated_model, "uncalibrated"))  # every row's fallback
    uncal = inference_model(uncal, "cpu", cfg.bf16)
    cal = None
    if any(row.method.checkpoint == "calibrated" for row in rows.values()):
        cal = inference_model(load_checkpoint(resolve_model(cfg.calibrated_model, "calibrated"))[0], "cpu", cfg.bf16)
    views = max(cfg.views)
    ds = R2N2Dataset(cfg.data, split=cfg.subset, n_views=views, resolution=meta["model_config"]["resolution"], split_file=cfg.split_file, categories=cfg.categories, preprocess=Preprocess(train=False), random_views=False, max_objects_per_category=cfg.max_objects_per_category)
    if len(ds) == 0:
        raise P2VError(f"the {cfg.subset} split is empty", cfg.data)
    return ds, uncal, cal


class RowStats:
    """Scores, timings and pose statistics per (row, view count); :meth:`summary` is compare.json's dict."""

    def __init__(self, cfg: CompareConfig, predictions=None):
        from p2v.metrics import MetricAccumulator
        from p2v.synth.categories import SYNSET_NAMES  # the 13 and the held-out categories

        self.cfg, self.predictions = cfg, predictions
        self.acc = MetricAccumulator(taxonomy_names=SYNSET_NAMES)
        self.seconds: dict[tuple[str, int], float] = defaultdict(float)
        self.pose_seconds: dict[tuple[str, int], float] = defaultdict(float)
        self.failed: dict[tuple[str, int], int] = defaultdict(int)
        self.registered: dict[tuple[str, int], list[int]] = defaultdict(list)
        self.rotation: dict[tuple[str, int], list[float]] = defaultdict(list)
        self.branches: dict[tuple[str, int], Counter] = defaultdict(Counter)
        self.estimates: dict[str, bool] = {}

    def add(self, name: str, n: int, sample: dict, source: PoseSource, poses: Poses, vol: Volume) -> None:
        from p2v.metrics import fscore, iou

        key, cfg = (name, n), self.cfg
        self.estimates[name] = source.estimates
        self.seconds[key] += vol.seconds
        self.pose_seconds[key] += poses.seconds
        self.failed[key] += int(vol.fallback)
        self.rotation[key].extend(poses.rotation_errors_deg)
        if poses.registered is not None:
            self.registered[key].append(poses.registered)
        if poses.branch is not None:
            self.branches[key][poses.branch] += 1
        gt, prob = sample["voxels"][0], vol.prob
        metrics = {f"iou@{cfg.threshold:g}": iou(prob[None], gt[None], thresholds=(cfg.threshold,))[:, 0]}
        if cfg.fscore:
            metrics["fscore@1%"] = [fscore(prob.cpu(), gt.cpu(), level=cfg.threshold)]
        self.acc.add(sample["taxonomy_id"], metrics, key=key, sample_ids=sample["model_id"])
        if self.predictions is not None:
            self.predictions.add(name, n, sample, prob, float(metrics[f"iou@{cfg.threshold:g}"][0]))

    def summary(self, cfg: CompareConfig, views: tuple[int, ...], objects: int) -> dict[str, Any]:
        summary, m = self.acc.summary(), f"iou@{cfg.threshold:g}"
        result: dict[str, Any] = {"data": str(cfg.data), "subset": cfg.subset, "objects": objects, "views": list(views), "threshold": cfg.threshold, "routes": {}}
        for name in cfg.routes:
            entry = {}
            for n in views:
                s, key = summary[f"{name}/{n}"], (name, n)
                e = {
                    "iou": s["mean_over_samples"][m],
                    "iou_mean_over_categories": s["mean_over_categories"][m],
                    "fscore": s["mean_over_samples"].get("fscore@1%"),
                    "objects": s["n_samples"],
                    "failed_poses": self.failed[key],
                    "seconds_per_object": self.seconds[key] / objects,
                    "per_category": {t: {"name": c["name"], "n": c["n"], "iou": c[m], "fscore": c.get("fscore@1%")} for t, c in s["per_category"].items()},
                }
                if self.estimates.get(name):
                    e["pose_seconds_per_object"] = self.pose_seconds[key] / objects
                if self.branches[key]:
                    e["pose_branches"] = dict(self.branches[key])
                if self.registered[key]:
                    e["views_registered_mean"] = float(np.mean(self.registered[key]))
                if self.rotation[key]:
                    e["rotation_error_deg_median"] = float(np.median(self.rotation[key]))
                entry[str(n)] = e
            result["routes"][name] = entry
        return result


# --------------------------------------------------------------------------- helpers


def resample_to_frame(prob: torch.Tensor, src_grid, dst_grid, dst_to_src: np.ndarray) -> torch.Tensor:
    """Resample ``prob`` (R,R,R) defined on ``src_grid`` at the voxel centres of ``dst_grid``
    mapped by the 4×4 similarity ``dst_to_src`` (trilinear, zeros outside)."""
    centers = dst_grid.centers(dtype=torch.float64).reshape(-1, 3).numpy()
    pts = centers @ dst_to_src[:3, :3].T + dst_to_src[:3, 3]
    idx = src_grid.world_to_index(pts)  # continuous index, centres at integers
    r = src_grid.resolution
    norm = (idx + 0.5) / r * 2 - 1  # align_corners=False
    # grid_sample wants (x, y, z) → (W, H, D) of a (D, H, W) volume: our volume is [x, y, z].
    vol = prob.float()[None, None].permute(0, 1, 4, 3, 2)  # (1,1,z,y,x)
    grid = torch.tensor(norm, dtype=torch.float32).reshape(1, dst_grid.resolution, dst_grid.resolution, dst_grid.resolution, 3)
    out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[0, 0]  # indexed like grid, i.e. [x, y, z] of dst


def _colmap_cameras_to_input_frame(cams, lr_size: float, crop: tuple[float, float, float, float], out_size: int):
    """COLMAP cameras of the HR copies → cameras of the network's input views (crop + resize as the loader)."""
    return cams.resized(int(lr_size), int(lr_size)).cropped(*crop).resized(out_size, out_size)


def pre_crop(pre) -> tuple[float, float, float, float]:
    """The (left, top, width, height) crop the test preprocessing applies to a 137² R2N2 render."""
    b = pre.crop_box(137, 137)
    return (float(b.left), float(b.top), float(b.width), float(b.height))
