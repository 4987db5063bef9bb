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

ROUTES = ("uncalibrated", "calibrated-gt", "calibrated-colmap", "calibrated-colmap-free")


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
    from p2v.synth import CATEGORIES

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
    acc = MetricAccumulator(taxonomy_names=dict(CATEGORIES))
    seconds: dict[tuple[str, int], float] = defaultdict(float)
    pose_seconds: dict[int, float] = defaultdict(float)
    failed: dict[tuple[str, int], int] = defaultdict(int)
    registered: dict[int, list[float]] = defaultdict(list)
    pose_errors: dict[int, list[float]] = defaultdict(list)
    u_route, c_route = get_route("uncalibrated"), get_route("calibrated")
    colmap_opts = ColmapOptions()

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
            colmap_routes = [r for r in cfg.routes if r.startswith("calibrated-colmap")]
            if not colmap_routes:
                continue
            gt_cams = Cameras(sample["K"][0], sample["R"][0], sample["t"][0], sample["image_size"][0])
            grid = GridPlacement(resolution, tuple(float(v) for v in sample["grid_translate"][0]), float(sample["grid_scale"][0]))
            view_ids = [int(v) for v in sample["view_ids"][0]]
            for n in views:
                result = None
                if n >= 2:
                    paths = _hr_paths(data, tax, mid, view_ids[:n])
                    if not all(p.exists() for p in paths):
                        raise P2VError("calibrated-colmap needs the high-resolution copies (ShapeNetRenderingHR); render with --hr-size", paths[0].parent)
                    t0 = time.perf_counter()
                    try:
                        result = estimate_poses(paths, Path(tmp) / f"{idx}-{n}", colmap_opts)
                    except PoseEstimationError:
                        result = None
                    if result is not None and len(result.registered) < 3:
                        result = None  # a Sim(3) from camera centres needs three: counted as failed
                    pose_seconds[n] += time.perf_counter() - t0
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
            if route.startswith("calibrated-colmap"):
                e["pose_seconds_per_object"] = pose_seconds[n] / objects
                e["views_registered_mean"] = float(np.mean(registered[n])) if registered[n] else 0.0
                if pose_errors[n]:
                    e["rotation_error_deg_median"] = float(np.median(pose_errors[n]))
            entry[str(n)] = e
        result["routes"][route] = entry
    return result


def pre_crop(pre) -> tuple[float, float, float, float]:
    """The (left, top, width, height) crop the test preprocessing applies to a 137² R2N2 render."""
    b = pre.crop_box(137, 137)
    return (float(b.left), float(b.top), float(b.width), float(b.height))
