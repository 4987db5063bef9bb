"""Compare the routes on exactly the same objects and views.

Routes:

* ``uncalibrated``: Pix2Vox++ on the first n views.
* ``calibrated-gt``: LSM-Ctx-Fusion with the data set's cameras.
* ``calibrated-colmap``: LSM-Ctx-Fusion with poses estimated by COLMAP from the
  high-resolution copies of the same n views, brought into the data set's frame by a Sim(3)
  alignment of the camera centres (what an evaluation with reference poses can do).
* ``calibrated-colmap-free``: the same COLMAP poses brought into the grid frame by the
  reference-free normalisation (what real use can do); the prediction is then resampled into
  the data set's frame for scoring through the similarity between the two camera sets.

* ``calibrated-shape``: LSM-Ctx-Fusion with poses from the shape prior: the uncalibrated
  prediction from the same n views posed against their alpha masks (``p2v.pose_prior``,
  R2N2's camera distribution as the prior), in the object frame, no alignment to the reference.
* ``calibrated-auto``: what ``--poses auto`` does: COLMAP where it registers ≥ 3 of the n
  views and passes its check, merged into the shape frame; else the shape prior; else the
  uncalibrated route (counted in ``failed_poses``). ``pose_branches`` counts the branches.

When COLMAP registers fewer than three of the n views (always at n = 1 and 2: the Sim(3)
alignment and the scoring similarity need three camera centres), the object is counted
in ``failed_poses`` and scored by the fallback, the uncalibrated route, never dropped.
Views COLMAP did not register are left out of the calibrated reconstruction.
"""

from __future__ import annotations

import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from p2v.errors import P2VError

ROUTES = ("uncalibrated", "calibrated-gt", "calibrated-colmap", "calibrated-colmap-free", "calibrated-shape", "calibrated-auto")


@dataclass
class CompareConfig:
    data: str
    out: str
    views: tuple[int, ...] = (1, 2, 4, 8)
    routes: tuple[str, ...] = ("uncalibrated", "calibrated-gt", "calibrated-colmap")
    split_file: str | None = None
    subset: str = "test"
    categories: list[str] | None = None
    max_objects_per_category: int | None = None
    threshold: float = 0.3
    fscore: bool = True
    uncalibrated_model: str | None = None
    calibrated_model: str | None = None
    bf16: bool = True  # the inference fast path's bf16 (where the CPU has it)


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


def _hr_paths(data: Path, taxonomy_id: str, model_id: str, view_ids: list[int]) -> list[Path]:
    folder = data / "ShapeNetRenderingHR" / taxonomy_id / model_id / "rendering"
    return [folder / f"{v:02d}.png" for v in view_ids]


def _colmap_cameras_to_input_frame(cams, lr_size: float, crop: tuple[float, float, float, float], out_size: int):
    """COLMAP cameras of the HR copies → cameras of the network's input views (crop + resize as the loader)."""
    return cams.resized(int(lr_size), int(lr_size)).cropped(*crop).resized(out_size, out_size)


def compare(cfg: CompareConfig, progress: bool = True, predictions=None) -> dict[str, Any]:
    """Score every route in ``cfg.routes`` at every view count; the summary dict of compare.json.

    ``predictions`` (a :class:`p2v.report.PredictionStore`) receives every scored prediction
    with its IoU, and keeps what compare.html shows.
    """
    from tqdm import tqdm

    from calib import Cameras
    from calib.align import align_cameras, normalize_frame, umeyama
    from calib.colmap import ColmapOptions, PoseEstimationError, estimate_poses
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.evaluate import predict_view_counts
    from p2v.grid import GridPlacement
    from p2v.metrics import MetricAccumulator, fscore, iou
    from p2v.routes import get_route
    from p2v.synth.categories import SYNSET_NAMES  # the 13 and the held-out categories

    bad = [r for r in cfg.routes if r not in ROUTES]
    if bad:
        raise P2VError(f"unknown route(s) {bad}; choose from {', '.join(ROUTES)}")
    views = tuple(sorted(set(cfg.views)))
    if views[0] < 1:
        raise P2VError("view counts must be at least 1")
    data = Path(cfg.data)
    uncal, uncal_meta = load_checkpoint(resolve_model(cfg.uncalibrated_model, "uncalibrated"))
    cal = cal_meta = None
    if any(r.startswith("calibrated") for r in cfg.routes):
        cal, cal_meta = load_checkpoint(resolve_model(cfg.calibrated_model, "calibrated"))
    from p2v.models.inference import inference_autocast, inference_model

    uncal = inference_model(uncal, "cpu", cfg.bf16)
    if cal is not None:
        cal = inference_model(cal, "cpu", cfg.bf16)
    resolution = uncal_meta["model_config"]["resolution"]
    pre = Preprocess(train=False)
    ds = R2N2Dataset(cfg.data, split=cfg.subset, n_views=views[-1], resolution=resolution, split_file=cfg.split_file, categories=cfg.categories, preprocess=pre, random_views=False, max_objects_per_category=cfg.max_objects_per_category)
    if len(ds) == 0:
        raise P2VError(f"the {cfg.subset} split is empty", cfg.data)
    acc = MetricAccumulator(taxonomy_names=SYNSET_NAMES)
    seconds: dict[tuple[str, int], float] = defaultdict(float)
    pose_seconds: dict[int, float] = defaultdict(float)
    failed: dict[tuple[str, int], int] = defaultdict(int)
    registered: dict[int, list[float]] = defaultdict(list)
    pose_errors: dict[int, list[float]] = defaultdict(list)
    u_route, c_route = get_route("uncalibrated"), get_route("calibrated")
    colmap_opts = ColmapOptions()
    prior_seconds: dict[tuple[str, int], float] = defaultdict(float)
    branches: dict[tuple[str, int], dict[str, int]] = defaultdict(lambda: defaultdict(int))
    prior_errors: dict[tuple[str, int], list[float]] = defaultdict(list)

    def score(route: str, n: int, sample: dict, prob: torch.Tensor) -> None:
        gt = sample["voxels"][0]
        metrics = {f"iou@{cfg.threshold:g}": iou(prob[None], gt[None], thresholds=(cfg.threshold,))[:, 0]}
        if cfg.fscore:
            metrics["fscore@1%"] = [fscore(prob.cpu(), gt.cpu(), level=cfg.threshold)]
        acc.add(sample["taxonomy_id"], metrics, key=(route, n), sample_ids=sample["model_id"])
        if predictions is not None:
            predictions.add(route, n, sample, prob, float(metrics[f"iou@{cfg.threshold:g}"][0]))

    with torch.inference_mode(), tempfile.TemporaryDirectory(prefix="p2v-compare-") as tmp:
        for idx in tqdm(range(len(ds)), desc="comparing", disable=not progress):
            sample = collate([ds[idx]])
            tax, mid = sample["taxonomy_id"][0], sample["model_id"][0]
            t0 = time.perf_counter()
            with inference_autocast(uncal):
                u_pred = predict_view_counts(uncal, u_route, sample, views)
            dt = (time.perf_counter() - t0) / len(views)
            if "uncalibrated" in cfg.routes:
                for n in views:
                    score("uncalibrated", n, sample, u_pred[n][0])
                    seconds[("uncalibrated", n)] += dt
            if "calibrated-gt" in cfg.routes:
                for n in views:
                    t0 = time.perf_counter()
                    with inference_autocast(cal):
                        prob = c_route.forward(cal, sample, n).volume[0]
                    seconds[("calibrated-gt", n)] += time.perf_counter() - t0
                    score("calibrated-gt", n, sample, prob)
            gt_cams = Cameras(sample["K"][0], sample["R"][0], sample["t"][0], sample["image_size"][0])
            grid = GridPlacement(resolution, tuple(float(v) for v in sample["grid_translate"][0]), float(sample["grid_scale"][0]))
            view_ids = [int(v) for v in sample["view_ids"][0]]
            colmap_cache: dict[int, Any] = {}

            def run_colmap(n: int, idx: int = idx, tax: str = tax, mid: str = mid, view_ids: list[int] = view_ids, cache: dict = colmap_cache):
                """COLMAP on the HR copies of the first n views, once per object and n (None when it fails)."""
                if n not in cache:
                    paths = _hr_paths(data, tax, mid, view_ids[:n])
                    if not all(p.exists() for p in paths):
                        raise P2VError("COLMAP routes need the high-resolution copies (ShapeNetRenderingHR); render with --hr-size", paths[0].parent)
                    t0 = time.perf_counter()
                    try:
                        cache[n] = estimate_poses(paths, Path(tmp) / f"{idx}-{n}", colmap_opts)
                    except PoseEstimationError:
                        cache[n] = None
                    pose_seconds[n] += time.perf_counter() - t0
                return cache[n]

            prior_routes = [r for r in cfg.routes if r in ("calibrated-shape", "calibrated-auto")]
            if prior_routes:
                _prior_rows(prior_routes, views, sample, u_pred, gt_cams, grid, run_colmap, pre, data, cal, c_route, score, prior_seconds, branches, prior_errors, failed)
            colmap_routes = [r for r in cfg.routes if r.startswith("calibrated-colmap")]
            if not colmap_routes:
                continue
            for n in views:
                result = None
                if n >= 2:
                    result = run_colmap(n)
                    if result is not None and len(result.registered) < 3:
                        result = None  # a Sim(3) from camera centres needs three: counted as failed
                registered[n].append(0 if result is None else len(result.registered))
                for route in colmap_routes:
                    if result is None:
                        failed[(route, n)] += 1
                        score(route, n, sample, u_pred[n][0])
                        continue
                    keep = [i for i, p in enumerate(_hr_paths(data, tax, mid, view_ids[:n])) if p.name in result.registered]
                    est = result.cameras
                    est_in = _colmap_cameras_to_input_frame(est, 137, pre_crop(pre), 224)
                    ref = gt_cams[keep]
                    t0 = time.perf_counter()
                    sub = {**sample, "images": sample["images"][:, keep]}
                    if route == "calibrated-colmap":
                        aligned, _, errs = align_cameras(est_in, ref)
                        pose_errors[n].extend(np.asarray(errs["rotation_deg"]).tolist())
                        sub.update(K=aligned.K[None], R=aligned.R[None], t=aligned.t[None], image_size=aligned.size[None])
                        with inference_autocast(cal):
                            prob = c_route.forward(cal, sub, len(keep)).volume[0]
                    else:
                        normed, _ = normalize_frame(est_in, result.points)
                        own = GridPlacement(resolution)
                        sub.update(K=normed.K[None], R=normed.R[None], t=normed.t[None], image_size=normed.size[None], grid_translate=torch.tensor([own.translate]), grid_scale=torch.tensor([own.scale]))
                        with inference_autocast(cal):
                            prob_n = c_route.forward(cal, sub, len(keep)).volume[0]
                        # Similarity taking data-set-frame points into the normalised frame, from the camera centres.
                        s, Rm, tv = umeyama(ref.centers.double().numpy(), normed.centers.double().numpy())
                        m = np.eye(4)
                        m[:3, :3], m[:3, 3] = s * Rm, tv
                        prob = resample_to_frame(prob_n, own, grid, m)
                    seconds[(route, n)] += time.perf_counter() - t0
                    score(route, n, sample, prob)
    summary = acc.summary()
    objects = len(ds)
    result: dict[str, Any] = {"data": str(cfg.data), "subset": cfg.subset, "objects": objects, "views": list(views), "threshold": cfg.threshold, "routes": {}}
    for route in cfg.routes:
        entry = {}
        for n in views:
            s = summary[f"{route}/{n}"]
            e = {
                "iou": s["mean_over_samples"][f"iou@{cfg.threshold:g}"],
                "iou_mean_over_categories": s["mean_over_categories"][f"iou@{cfg.threshold:g}"],
                "fscore": s["mean_over_samples"].get("fscore@1%"),
                "objects": s["n_samples"],
                "failed_poses": failed.get((route, n), 0),
                "seconds_per_object": seconds[(route, n)] / objects,
                "per_category": {t: {"name": c["name"], "n": c["n"], "iou": c[f"iou@{cfg.threshold:g}"], "fscore": c.get("fscore@1%")} for t, c in s["per_category"].items()},
            }
            if route in ("calibrated-shape", "calibrated-auto"):
                e["pose_seconds_per_object"] = (prior_seconds[(route, n)] + (pose_seconds[n] if route == "calibrated-auto" else 0.0)) / objects
                e["pose_branches"] = dict(branches[(route, n)])
                if prior_errors[(route, n)]:
                    e["rotation_error_deg_median"] = float(np.median(prior_errors[(route, n)]))
            if route.startswith("calibrated-colmap"):
                e["pose_seconds_per_object"] = pose_seconds[n] / objects
                e["views_registered_mean"] = float(np.mean(registered[n])) if registered[n] else 0.0
                if pose_errors[n]:
                    e["rotation_error_deg_median"] = float(np.median(pose_errors[n]))
            entry[str(n)] = e
        result["routes"][route] = entry
    return result


def _prior_rows(routes, views, sample, u_pred, gt_cams, grid, run_colmap, pre, data, cal, c_route, score, prior_seconds, branches, prior_errors, failed) -> None:
    """Score ``calibrated-shape`` and ``calibrated-auto`` for one sample at every view count (see the module doc)."""
    from calib.shape_poses import r2n2_options
    from p2v.models.inference import inference_autocast
    from p2v.pose_prior import dataset_view_masks, poses_for_sample

    view_ids = [int(v) for v in sample["view_ids"][0]]
    masks = dataset_view_masks(data, sample["taxonomy_id"][0], sample["model_id"][0], view_ids, pre_crop(pre))
    options = r2n2_options()
    for n in views:
        for route in routes:
            t0 = time.perf_counter()
            colmap = None
            if route == "calibrated-auto" and n >= 3:
                res = run_colmap(n)
                check = (res.report.get("check") or {}) if res is not None else {}
                if res is not None and len(res.registered) >= 3 and check.get("passed", True):
                    names = [p.name for p in _hr_paths(Path(data), sample["taxonomy_id"][0], sample["model_id"][0], view_ids[:n])]
                    index = [names.index(r) for r in res.registered]
                    colmap = (_colmap_cameras_to_input_frame(res.cameras, 137, pre_crop(pre), 224), index)
            choice = poses_for_sample(u_pred[n][0], grid, masks[:n], gt_cams.K[:n], colmap, options) if n >= 2 else None
            prior_seconds[(route, n)] += time.perf_counter() - t0
            branch = "none" if choice is None else choice.branch
            branches[(route, n)][branch] += 1
            if branch == "none":
                failed[(route, n)] += 1
                score(route, n, sample, u_pred[n][0])
                continue
            keep = torch.tensor(choice.keep)
            cams = choice.cameras
            if branch == "colmap":  # reference-free frame: aligned to the reference for scoring, as calibrated-colmap
                from calib.align import align_cameras

                cams, _, _ = align_cameras(cams, gt_cams[keep])
            else:
                from calib.align import _rotation_angle_deg

                prior_errors[(route, n)].extend(_rotation_angle_deg(cams.R.double().numpy(), gt_cams.R[keep].double().numpy()).tolist())
            sub = {**sample, "images": sample["images"][:, keep], "K": cams.K[None].float(), "R": cams.R[None].float(), "t": cams.t[None].float(), "image_size": cams.size[None].float()}
            with inference_autocast(cal):
                prob = c_route.forward(cal, sub, len(keep)).volume[0]
            score(route, n, sample, prob)


def pre_crop(pre) -> tuple[float, float, float, float]:
    """The (left, top, width, height) crop the test preprocessing applies to a 137² R2N2 render."""
    b = pre.crop_box(137, 137)
    return (float(b.left), float(b.top), float(b.width), float(b.height))
