"""Benchmark poses from the shape prior (calib.shape_poses) and the calibrated route they feed.

For each test object of an R2N2-layout data set (``--objects-per-category`` per category) and
each view count n of ``--views``: Pix2Vox++ (``--model``) reconstructs from the first n views,
the shape prior poses those views against their alpha masks (no COLMAP, no cameras), and
LSM-Ctx-Fusion (``--lsm-model``) reconstructs with those poses. Recorded per n:

* rotation error of every view against the data set's camera (degrees, in the object's
  canonical frame: no alignment), also modulo a half turn about +Y (what a silhouette of a
  table, a cabinet or a sofa cannot tell), and camera-centre error in % of the true distance;
* IoU@0.3 of ``uncalibrated``, ``calibrated-shape`` and ``calibrated-gt`` (the data set's
  cameras) on the same objects and views (``calibrated-auto``, which adds COLMAP at ~10 s per
  object and view count, is a row of ``p2v compare --routes ... calibrated-auto``);
* seconds of pose estimation per object (wall; the machine's load average is recorded);
* with ``--aligned-prior-weights W …``: IoU@0.3 of ``calibrated-shape`` given its prior (Pix2Vox++'s
  reconstruction from the same views, ungated: the poses are that prior aligned) with
  ``LSMConfig.aligned_prior_blend_logit`` set to each W (rows ``calibrated-shape+prior@W``): how the
  bundled model's weight was chosen, on the training data's validation split (``--subset val``).

    python scripts/bench_shape_poses.py --data data/r2n2 --model runs/f32 --objects-per-category 20 --views 2 4 8 --out runs/shape_poses

Writes ``OUT/bench_shape_poses.json`` and ``OUT/bench_shape_poses.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import load, machine

from calib.cameras import Cameras
from calib.shape_poses import ShapePoseError, ShapePoseOptions, r2n2_options
from p2v.io import atomic_path, write_json

HALF_TURN_Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))


def rotation_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """Angles ``(V,)`` between rotations ``(V, 3, 3)``."""
    M = Ra.double() @ Rb.double().transpose(-1, -2)
    return torch.rad2deg(torch.arccos(((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))).float()


def pose_errors(est: Cameras, gt: Cameras) -> dict[str, list[float]]:
    """Rotation error, the same modulo a half turn of the object about +Y, centre error (% of the distance)."""
    rot = rotation_deg(est.R, gt.R)
    rot_sym = torch.minimum(rot, rotation_deg(est.R, gt.R @ HALF_TURN_Y))
    cen = 100 * (est.centers - gt.centers).norm(dim=-1) / gt.centers.norm(dim=-1)
    return {"rotation_deg": rot.tolist(), "rotation_mod_half_turn_deg": rot_sym.tolist(), "center_pct": cen.tolist()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/r2n2")
    ap.add_argument("--model", help="uncalibrated checkpoint (default: bundled Pix2Vox++/F)")
    ap.add_argument("--lsm-model", help="calibrated checkpoint (default: bundled LSM-Ctx-Fusion)")
    ap.add_argument("--objects-per-category", type=int, default=2)
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--subset", default="test")
    ap.add_argument("--prior", default="r2n2", choices=["r2n2", "none"], help="r2n2: search and refine within R2N2's camera distribution (calib.shape_poses.r2n2_options); none: the broad defaults of user photos (default: %(default)s)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a ShapePoseOptions field (JSON value), e.g. --set min_iou=0.6")
    ap.add_argument("--gt-shape", action="store_true", help="pose against the ground-truth voxels instead of the reconstruction (the estimator's upper bound)")
    ap.add_argument("--aligned-prior-weights", type=float, nargs="*", default=[], metavar="W", help="also calibrated-shape with its prior at each LSMConfig.aligned_prior_blend_logit W")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.compare import pre_crop
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.evaluate import predict_view_counts
    from p2v.grid import GridPlacement
    from p2v.metrics import iou
    from p2v.models.inference import inference_autocast, inference_model
    from p2v.pose_prior import crop_masks, shape_poses
    from p2v.routes import get_route
    from p2v.synth import CATEGORIES

    if args.threads:
        torch.set_num_threads(args.threads)
    views = tuple(sorted(set(args.views)))
    over = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    options = r2n2_options(**over) if args.prior == "r2n2" else ShapePoseOptions(**over)
    uncal, umeta = load_checkpoint(resolve_model(args.model, "uncalibrated"))
    cal, cmeta = load_checkpoint(resolve_model(args.lsm_model, "calibrated"))
    uncal, cal = inference_model(uncal, "cpu", True), inference_model(cal, "cpu", True)
    res = umeta["model_config"]["resolution"]
    pre = Preprocess(train=False)
    ds = R2N2Dataset(args.data, split=args.subset, n_views=views[-1], resolution=res, preprocess=pre, random_views=False, max_objects_per_category=args.objects_per_category)
    u_route, c_route = get_route("uncalibrated"), get_route("calibrated")
    crop = tuple(int(v) for v in pre_crop(pre))
    names = dict(CATEGORIES)
    routes = ["uncalibrated", "calibrated-shape", "calibrated-gt"] + [f"calibrated-shape+prior@{w:g}" for w in args.aligned_prior_weights]
    scores: dict[tuple[str, int], list[float]] = defaultdict(list)
    errors: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    per_cat: dict[tuple[str, int], list[float]] = defaultdict(list)
    pose_seconds: dict[int, list[float]] = defaultdict(list)
    failed: dict[tuple[str, int], int] = defaultdict(int)
    ambiguous: dict[int, list[int]] = defaultdict(list)
    load_before = load()
    t_start = time.perf_counter()
    with torch.inference_mode():
        for idx in tqdm(range(len(ds)), desc="objects"):
            sample = collate([ds[idx]])
            tax, mid = sample["taxonomy_id"][0], sample["model_id"][0]
            view_ids = [int(v) for v in sample["view_ids"][0]]
            folder = Path(args.data) / "ShapeNetRendering" / tax / mid / "rendering"
            alphas = [np.asarray(Image.open(folder / f"{v:02d}.png"))[..., 3] for v in view_ids]
            masks = crop_masks(alphas, [crop] * len(alphas), 224)
            gt_cams = Cameras(sample["K"][0], sample["R"][0], sample["t"][0], sample["image_size"][0])
            grid = GridPlacement(res, tuple(float(v) for v in sample["grid_translate"][0]), float(sample["grid_scale"][0]))
            gt = sample["voxels"][0]
            with inference_autocast(uncal):
                u_pred = predict_view_counts(uncal, u_route, sample, views)

            def calibrated(cams: Cameras, n: int, sample: dict = sample) -> torch.Tensor:
                sub = {**sample, "K": cams.K[None], "R": cams.R[None], "t": cams.t[None], "image_size": cams.size[None]}
                with inference_autocast(cal):
                    return c_route.forward(cal, sub, n).volume[0]

            def with_prior(cams: Cameras, n: int, prior: torch.Tensor, w: float, sample: dict = sample, masks: torch.Tensor = masks) -> torch.Tensor:
                """The calibrated model on shape-prior poses given that prior (ungated), its aligned weight ``w``."""
                base = cal.config
                cal.config = dataclasses.replace(base, aligned_prior_blend_logit=w)
                try:
                    with inference_autocast(cal):
                        out = cal(
                            sample["images"][:, :n], cams.K[None].float(), cams.R[None].float(), cams.t[None].float(), cams.size[None].float(),
                            sample["grid_translate"], sample["grid_scale"], masks=masks[None, :n, None].float(), prior=prior[None].float(), gate_prior=False,
                        )
                finally:
                    cal.config = base
                return out.volume[0]

            def score(route: str, n: int, prob: torch.Tensor, gt: torch.Tensor = gt, tax: str = tax) -> None:
                v = float(iou(prob[None], gt[None], thresholds=(0.3,))[0, 0])
                scores[(route, n)].append(v)
                per_cat[(f"{route}/{tax}", n)].append(v)

            for n in views:
                score("uncalibrated", n, u_pred[n][0])
                score("calibrated-gt", n, calibrated(gt_cams[:n], n))
                t0 = time.perf_counter()
                try:
                    est = shape_poses(gt.float() if args.gt_shape else u_pred[n][0], grid, masks[:n], gt_cams.K[:n], options)
                except ShapePoseError:
                    est = None
                pose_seconds[n].append(time.perf_counter() - t0)
                if est is None:
                    failed[("calibrated-shape", n)] += 1
                    score("calibrated-shape", n, u_pred[n][0])
                    for w in args.aligned_prior_weights:
                        score(f"calibrated-shape+prior@{w:g}", n, u_pred[n][0])
                    continue
                for k, v in pose_errors(est.cameras, gt_cams[:n]).items():
                    errors[n][k].extend(v)
                errors[n]["silhouette_iou"].extend(est.confidence.tolist())
                ambiguous[n].append(est.report["views_ambiguous"])
                score("calibrated-shape", n, calibrated(est.cameras, n))
                for w in args.aligned_prior_weights:
                    score(f"calibrated-shape+prior@{w:g}", n, with_prior(est.cameras, n, u_pred[n][0], w))
    summary: dict = {
        "data": args.data,
        "subset": args.subset,
        "objects": len(ds),
        "views": list(views),
        "uncalibrated_model": umeta.get("name", str(args.model or "bundled")),
        "calibrated_model": cmeta.get("name", str(args.lsm_model or "bundled")),
        "shape": "ground truth" if args.gt_shape else "reconstruction",
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(options).items()},
        "load_before": load_before,
        "load_after": load(),
        "threads": torch.get_num_threads(),
        "machine": machine(),
        "seconds": time.perf_counter() - t_start,
        "routes": {},
        "poses": {},
    }
    for r in routes:
        summary["routes"][r] = {
            str(n): {
                "iou": float(np.mean(scores[(r, n)])) if scores[(r, n)] else None,
                "failed_poses": failed.get((r, n), 0),
                "per_category": {t: {"name": names.get(t, t), "iou": float(np.mean(per_cat[(f"{r}/{t}", n)]))} for t in sorted({k[0].split("/")[1] for k in per_cat if k[0].startswith(r + "/") and k[1] == n})},
            }
            for n in views
        }
    for n in views:
        e = errors[n]
        rot, sym = np.asarray(e["rotation_deg"]), np.asarray(e["rotation_mod_half_turn_deg"])
        summary["poses"][str(n)] = {
            "views_posed": len(rot),
            "median_rotation_deg": float(np.median(rot)) if len(rot) else None,
            "within_15deg": float(np.mean(rot <= 15)) if len(rot) else None,
            "median_rotation_mod_half_turn_deg": float(np.median(sym)) if len(sym) else None,
            "within_15deg_mod_half_turn": float(np.mean(sym <= 15)) if len(sym) else None,
            "median_center_pct": float(np.median(e["center_pct"])) if len(rot) else None,
            "mean_silhouette_iou": float(np.mean(e["silhouette_iou"])) if len(rot) else None,
            "ambiguous_views_per_object": float(np.mean(ambiguous[n])) if ambiguous[n] else None,
            "seconds_per_object": float(np.mean(pose_seconds[n])),
            "failed_objects": failed.get(("calibrated-shape", n), 0),
        }
    out = Path(args.out)
    write_json(out / "bench_shape_poses.json", summary)
    plot(summary, out / "bench_shape_poses.png")
    for n in views:
        p = summary["poses"][str(n)]
        row = "  ".join(f"{r} {summary['routes'][r][str(n)]['iou']:.3f}" for r in routes)
        print(f"{n} views: {row} | rotation median {p['median_rotation_deg']:.1f}° ({p['median_rotation_mod_half_turn_deg']:.1f}° mod half turn), "
              f"within 15° {p['within_15deg']:.2f}, centre {p['median_center_pct']:.1f} %, {p['seconds_per_object']:.2f} s/object")
    print(f"wrote {out / 'bench_shape_poses.json'}, bench_shape_poses.png")
    return 0


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = summary["views"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for r, per in summary["routes"].items():
        a.plot(views, [per[str(n)]["iou"] for n in views], marker="o", label=r)
    a.set(xlabel="views", ylabel="IoU@0.3", title=f"reconstruction ({summary['objects']} objects)", xticks=views)
    a.legend()
    p = summary["poses"]
    b.plot(views, [p[str(n)]["median_rotation_deg"] for n in views], marker="o", label="median rotation error")
    b.plot(views, [p[str(n)]["median_rotation_mod_half_turn_deg"] for n in views], marker="o", label="... modulo a half turn about +Y")
    b.plot(views, [100 * (1 - p[str(n)]["within_15deg"]) for n in views], marker="s", label="% of views off by > 15°")
    b.set(xlabel="views", ylabel="degrees / %", title="poses from the shape prior", xticks=views)
    b.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
