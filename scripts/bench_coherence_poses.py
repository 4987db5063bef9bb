"""Benchmark poses from silhouette coherence (calib.coherence_poses), no category prior.

For each set (``--set NAME=ROOT``: an R2N2-layout data root, e.g. the 13 categories, the
held-out categories of ``p2v render --categories heldout``, the out-of-distribution family of
``--categories ood``), every object (all splits unless ``--subset``) and every view count n of
``--views``: the first n views' masks (the test crop of the 137² alpha, resized to the 224²
network input, exactly as the network sees them) and, with ``--features``, SIFT matches of the
same crops (:func:`calib.coherence_poses.match_views`) are posed by
:func:`calib.coherence_poses.estimate_coherence_poses` with the input views' intrinsics and,
unless ``--no-photo``, the crops' colours (their photo-consistency, :mod:`calib.photo_consistency`).

**Gauge.** Only poses relative to the first view are measured: the estimate and the data set's
cameras are related by the similarity fixed by the first view's ground-truth camera alone
(:func:`calib.align.first_view_gauge`: rotation ``R0_gtᵀ R0_est``, the point the estimate's
cameras look at onto the data set's origin, which its cameras look at, scale from camera 0's
distance to that point); there is no search against the ground-truth shape or the other cameras. Recorded per n:

* rotation error of views 1…n−1 relative to view 0 (``angle(R_i R_0ᵀ, R_i,gt R_0,gtᵀ)``), also
  modulo a half turn of the object about its vertical axis (what the silhouettes of a
  half-turn-symmetric object, a bathtub, a bed, a guitar, cannot tell);
* camera-centre error in % of the true distance after that similarity;
* seconds per object (wall and process CPU, feature matching apart; the load average is
  recorded: timings on a busy machine are upper bounds);
* with ``--shape``, the same errors for the shape prior's poses (the uncalibrated
  reconstruction's silhouettes, :mod:`p2v.pose_prior`) on the same views;
* with ``--iou``, IoU@0.3 of the uncalibrated route, the calibrated route with the data set's
  cameras, and the calibrated route with the coherence poses (its volume, reconstructed in the
  coherence frame, resampled into the data set's frame through the same first-view similarity).

    python scripts/bench_coherence_poses.py --set categories=/tmp/poses_cats --set heldout=/tmp/poses_heldout \\
        --views 2 4 8 --features --shape --iou --out-json docs/results/bench_coherence_poses.json \\
        --out-png docs/images/bench_coherence_poses.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import load, machine

from calib.align import first_view_gauge, gauge_ref_to_est
from calib.cameras import Cameras
from calib.coherence_poses import (
    CoherencePoseError,
    CoherencePoseOptions,
    alternate,
    estimate_coherence_poses,
    match_views,
    pose_check,
    r2n2_coherence_options,
    relative_rotation_deg,
)
from p2v.errors import P2VError
from p2v.io import atomic_path, write_json

HALF_TURN_Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
GAUGE = (
    "rotations relative to the first view; the estimate is put in the data set's frame by the similarity fixed by the "
    "first view's ground-truth camera only (rotation R0_gt^T R0_est; the point the estimate's cameras look at onto the "
    "data set's origin, which its cameras look at; scale from camera 0's distance to that point): "
    "no search against the ground-truth shape or the other cameras"
)


def pose_errors(est: Cameras, gt: Cameras, look_at: torch.Tensor | None = None) -> dict[str, list[float]]:
    """Relative rotation errors of views 1… (also modulo a half turn about the object's vertical axis) and centre errors (%)."""
    rot = relative_rotation_deg(est.R, gt.R)[1:]
    gt_flip = Cameras(gt.K, gt.R.double() @ HALF_TURN_Y, gt.t.double(), gt.size)
    flips = []
    for i in range(1, len(gt)):  # flip view i's object alone: R_i H against the unflipped view 0
        R = gt.R.double().clone()
        R[i] = gt_flip.R[i]
        flips.append(float(relative_rotation_deg(est.R, R)[i]))
    sym = np.minimum(rot.numpy(), np.asarray(flips))
    s, M, L = first_view_gauge(est, gt, look_at)
    C = s * (est.centers.double() - torch.from_numpy(L)) @ torch.from_numpy(M).T
    cen = 100 * (C - gt.centers.double()).norm(dim=-1) / gt.centers.double().norm(dim=-1)
    return {"rotation_deg": rot.tolist(), "rotation_mod_half_turn_deg": sym.tolist(), "center_pct": cen[1:].tolist(), "gauge_scale": [s]}


def crop_rgb(rgb: np.ndarray, box: tuple[int, int, int, int], size: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 cropped by ``(left, top, width, height)`` (inside the image) and resized to ``size²``."""
    import cv2

    left, top, w, h = box
    return cv2.resize(np.ascontiguousarray(rgb[top : top + h, left : left + w]), (size, size), interpolation=cv2.INTER_LINEAR)


def summarise(errors: dict[str, list[float]]) -> dict:
    rot, sym, cen = (np.asarray(errors.get(k, []), dtype=float) for k in ("rotation_deg", "rotation_mod_half_turn_deg", "center_pct"))
    if not len(rot):
        return {"views_measured": 0}
    return {
        "views_measured": len(rot),
        "median_rotation_deg": float(np.median(rot)),
        "mean_rotation_deg": float(np.mean(rot)),
        "within_10deg": float(np.mean(rot <= 10)),
        "within_20deg": float(np.mean(rot <= 20)),
        "median_rotation_mod_half_turn_deg": float(np.median(sym)),
        "within_10deg_mod_half_turn": float(np.mean(sym <= 10)),
        "median_center_pct": float(np.median(cen)),
        # true / estimated distance of camera 0 from the object's centre: how far the frame's scale
        # (the hull's box diagonal set to hull_diagonal) is from the training objects' (diagonal 1)
        "median_gauge_scale": float(np.median(errors["gauge_scale"])) if errors.get("gauge_scale") else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=ROOT", help="a named R2N2-layout data root (repeatable)")
    ap.add_argument("--merge", nargs="+", metavar="JSON", help="instead of measuring: put the sets of these earlier runs' JSONs (one machine, one setting) into --out-json and --out-png")
    ap.add_argument("--baseline-json", help="with --out-png: also draw this run's median rotations (e.g. a --no-photo run of the same sets) as the baseline")
    ap.add_argument("--views", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--subset", default="all", help="split to read (train/val/test) or 'all' (no model is trained on these sets; default: %(default)s)")
    ap.add_argument("--objects-per-category", type=int, default=None)
    ap.add_argument("--prior", default="r2n2", choices=["r2n2", "none"], help="r2n2: the R2N2 elevation band and no roll (calib.coherence_poses.r2n2_coherence_options); none: the broad defaults of user photos")
    ap.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="override a CoherencePoseOptions field (JSON value)")
    ap.add_argument("--features", action="store_true", help="add SIFT two-view rotations (match_views) as the extra term")
    ap.add_argument("--no-photo", action="store_true", help="silhouettes (and --features) only: no photo-consistency of the images (CoherencePoseOptions.photo_weight)")
    ap.add_argument("--shape", action="store_true", help="also measure the shape prior's poses on the same views (bundled Pix2Vox++/F)")
    ap.add_argument("--iou", action="store_true", help="IoU@0.3: uncalibrated, calibrated with true cameras, calibrated with the coherence poses (bundled weights)")
    ap.add_argument(
        "--alternate", type=int, default=0, metavar="ROUNDS",
        help="with --iou: also alternate the poses with the calibrated reconstruction (calib.coherence_poses.alternate) and report those poses' errors and IoU",
    )
    ap.add_argument("--model", help="uncalibrated checkpoint (default: bundled)")
    ap.add_argument("--lsm-model", help="calibrated checkpoint (default: bundled)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out-json", required=True)
    ap.add_argument("--out-png", default=None)
    args = ap.parse_args()

    if args.merge:
        return merge(args)
    if not args.set:
        ap.error("give --set NAME=ROOT (or --merge JSON...)")
    if args.threads:
        torch.set_num_threads(args.threads)
    over = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.opt)}
    options = r2n2_coherence_options(**over) if args.prior == "r2n2" else CoherencePoseOptions(**over)
    views = tuple(sorted(set(args.views)))
    sets = [tuple(s.split("=", 1)) for s in args.set]

    summary: dict = {
        "gauge": GAUGE,
        "views": list(views),
        "prior": args.prior,
        "features": args.features,
        "photo": not args.no_photo,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(options).items()},
        "threads": torch.get_num_threads(),
        "machine": machine(),
        "load_before": load(),
        "sets": {},
    }
    models = _models(args) if (args.iou or args.shape) else None
    t_all = time.perf_counter()
    for name, root in sets:
        summary["sets"][name] = run_set(name, root, views, options, args, models)
    summary["load_after"] = load()
    summary["seconds"] = time.perf_counter() - t_all
    write_json(Path(args.out_json), summary)
    print_table(summary)
    if args.out_png:
        plot(summary, Path(args.out_png), _read_json(args.baseline_json))
    print(f"wrote {args.out_json}{', ' + args.out_png if args.out_png else ''}")
    return 0


def _read_json(path: str | None) -> dict | None:
    return json.loads(Path(path).read_text()) if path else None


def merge(args) -> int:
    """``--merge``: the sets of several runs (each set measured in one of them) in one summary, with each run's machine and load."""
    runs = [json.loads(Path(p).read_text()) for p in args.merge]
    summary = {k: v for k, v in runs[0].items() if k not in ("sets", "load_before", "load_after", "seconds")}
    summary["sets"], summary["runs"] = {}, []
    for path, run in zip(args.merge, runs):
        if run.get("options") != summary.get("options") or run.get("features") != summary.get("features") or run.get("photo", True) != summary.get("photo", True):
            raise SystemExit(f"{path}: measured with other options than {args.merge[0]}: not merged")
        summary["sets"].update(run["sets"])
        summary["runs"].append({"sets": list(run["sets"]), "load_before": run.get("load_before"), "load_after": run.get("load_after"), "seconds": run.get("seconds")})
    write_json(Path(args.out_json), summary)
    print_table(summary)
    if args.out_png:
        plot(summary, Path(args.out_png), _read_json(args.baseline_json))
    print(f"wrote {args.out_json}{', ' + args.out_png if args.out_png else ''}")
    return 0


def _models(args):
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.models.inference import inference_model

    uncal, umeta = load_checkpoint(resolve_model(args.model, "uncalibrated"))
    cal, cmeta = load_checkpoint(resolve_model(args.lsm_model, "calibrated"))
    return {
        "uncal": inference_model(uncal, "cpu", True),
        "cal": inference_model(cal, "cpu", True),
        "uncalibrated_model": umeta.get("name", str(args.model or "bundled")),
        "calibrated_model": cmeta.get("name", str(args.lsm_model or "bundled")),
    }


def run_set(name: str, root: str, views: tuple[int, ...], options: CoherencePoseOptions, args, models) -> dict:
    from PIL import Image
    from tqdm import tqdm

    from p2v.compare import pre_crop, resample_to_frame
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.grid import GridPlacement
    from p2v.pose_prior import crop_masks

    pre = Preprocess(train=False)
    crop = tuple(int(v) for v in pre_crop(pre))
    splits = ["train", "val", "test"] if args.subset == "all" else [args.subset]
    datasets = []
    for split in splits:
        try:
            datasets.append(R2N2Dataset(root, split=split, n_views=views[-1], resolution=32, preprocess=pre, random_views=False, max_objects_per_category=args.objects_per_category))
        except P2VError:  # an empty split (a small render has no val objects)
            if args.subset != "all":
                raise
    errors: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    alt_errors: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    alt_kept: dict[int, list[bool]] = defaultdict(list)
    shape_errors: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    seconds: dict[int, list[float]] = defaultdict(list)
    cpu: dict[int, list[float]] = defaultdict(list)
    feat_seconds: dict[int, list[float]] = defaultdict(list)
    pairs_found: dict[int, list[int]] = defaultdict(list)
    ambiguous: dict[int, list[bool]] = defaultdict(list)
    failed: dict[int, list[str]] = defaultdict(list)
    ious: dict[tuple[str, int], list[float]] = defaultdict(list)
    per_object = []
    n_objects = sum(len(d) for d in datasets)
    bar = tqdm(total=n_objects, desc=name)
    with torch.inference_mode():
        for ds in datasets:
            for idx in range(len(ds)):
                sample = collate([ds[idx]])
                tax, mid = sample["taxonomy_id"][0], sample["model_id"][0]
                view_ids = [int(v) for v in sample["view_ids"][0]]
                folder = Path(root) / "ShapeNetRendering" / tax / mid / "rendering"
                rgba = [np.asarray(Image.open(folder / f"{v:02d}.png").convert("RGBA")) for v in view_ids]
                masks = crop_masks([a[..., 3] for a in rgba], [crop] * len(rgba), 224)
                rgb = [crop_rgb(a[..., :3], crop, 224) for a in rgba]
                gt = Cameras(sample["K"][0], sample["R"][0], sample["t"][0], sample["image_size"][0])
                grid = GridPlacement(32, tuple(float(v) for v in sample["grid_translate"][0]), float(sample["grid_scale"][0]))
                u_pred = None
                if models is not None:
                    from p2v.evaluate import predict_view_counts
                    from p2v.models.inference import inference_autocast
                    from p2v.routes import get_route

                    with inference_autocast(models["uncal"]):
                        u_pred = predict_view_counts(models["uncal"], get_route("uncalibrated"), sample, views)
                row = {"set": name, "taxonomy_id": tax, "model_id": mid, "views": {}}
                for n in views:
                    t0, c0 = time.perf_counter(), time.process_time()
                    pairs = match_views(rgb[:n], masks[:n], gt.K[:n]) if args.features else []
                    t1, c1 = time.perf_counter(), time.process_time()
                    try:
                        est = estimate_coherence_poses(masks[:n], gt.K[:n], options, pairs=pairs, images=None if args.no_photo else rgb[:n])
                    except CoherencePoseError as e:
                        failed[n].append(f"{tax}/{mid}: {e}")
                        continue
                    seconds[n].append(time.perf_counter() - t1)
                    cpu[n].append(time.process_time() - c1)
                    feat_seconds[n].append(t1 - t0)
                    pairs_found[n].append(len(pairs))
                    ambiguous[n].append(bool(est.report["ambiguous"]))
                    e = pose_errors(est.cameras, gt[:n], est.look_at)
                    for k, v in e.items():
                        errors[n][k].extend(v)
                    row["views"][str(n)] = {"rotation_deg": e["rotation_deg"], "gauge_scale": e["gauge_scale"][0], "score": est.score, "pairs": len(pairs), "feature_cpu_s": c1 - c0}
                    with_iou = args.iou and models is not None
                    if with_iou:  # the calibrated route on the coherence poses, in its own frame, scored in the data set's
                        gt_vox, own = sample["voxels"][0], GridPlacement(32)
                        to_est = gauge_ref_to_est(*first_view_gauge(est.cameras, gt[:n], est.look_at))
                        coherence_iou = _iou(resample_to_frame(_calibrated(models["cal"], sample, masks[:n], est.cameras, own), own, grid, to_est), gt_vox)
                    if args.shape and u_pred is not None:
                        from calib.shape_poses import ShapePoseError, r2n2_options
                        from p2v.pose_prior import shape_poses

                        try:
                            sp = shape_poses(u_pred[n][0], grid, masks[:n], gt.K[:n], r2n2_options() if args.prior == "r2n2" else None)
                            se = pose_errors(sp.cameras, gt[:n])
                            for k, v in se.items():
                                shape_errors[n][k].extend(v)
                            # what --poses auto would see: both candidates' image check (no COLMAP here)
                            row["views"][str(n)].update(
                                shape_rotation_deg=se["rotation_deg"],
                                check_shape=pose_check(masks[:n], sp.cameras, pairs, options)["score"],
                                check_coherence=pose_check(masks[:n], est.cameras, pairs, options)["score"],
                            )
                            if with_iou:  # per object, for choosing --poses auto's rule
                                row["views"][str(n)].update(iou_shape=_iou(_calibrated(models["cal"], sample, masks[:n], sp.cameras, grid), gt_vox), iou_coherence=coherence_iou)
                        except ShapePoseError:
                            pass
                    if with_iou:
                        ious[("uncalibrated", n)].append(_iou(u_pred[n][0], gt_vox))
                        ious[("calibrated-gt", n)].append(_iou(_calibrated(models["cal"], sample, masks[:n], gt[:n], grid), gt_vox))
                        ious[("calibrated-coherence", n)].append(coherence_iou)
                        if args.alternate > 0:  # poses → reconstruct → poses fitted to it too → …
                            alt = alternate(masks[:n], est, lambda cams: (_calibrated(models["cal"], sample, masks[:n], cams, own), own), args.alternate, options=options)
                            ae = pose_errors(alt.cameras, gt[:n], est.look_at)
                            for k, v in ae.items():
                                alt_errors[n][k].extend(v)
                            alt_kept[n].append(bool(alt.report["alternation"]["kept"]))
                            to_alt = gauge_ref_to_est(*first_view_gauge(alt.cameras, gt[:n], est.look_at))
                            prob = _calibrated(models["cal"], sample, masks[:n], alt.cameras, own)
                            ious[("calibrated-alternated", n)].append(_iou(resample_to_frame(prob, own, grid, to_alt), gt_vox))
                            row["views"][str(n)]["alternated_rotation_deg"] = ae["rotation_deg"]
                per_object.append(row)
                bar.update(1)
    bar.close()
    out = {"root_name": Path(root).name, "objects": n_objects, "per_view_count": {}, "per_object": per_object}
    for n in views:
        entry = {
            "coherence": summarise(errors[n]),
            "seconds_per_object": float(np.mean(seconds[n])),
            "cpu_seconds_per_object": float(np.mean(cpu[n])),
            "feature_seconds_per_object": float(np.mean(feat_seconds[n])),
            "feature_pairs_per_object": float(np.mean(pairs_found[n])),
            "ambiguous_objects": float(np.mean(ambiguous[n])),
            "failed": failed[n],
        }
        if args.shape:
            entry["shape_prior"] = summarise(shape_errors[n])
            entry["auto_by_margin"] = _auto_sweep(per_object, n)
        if args.iou:
            entry["iou"] = {r: float(np.mean(ious[(r, n)])) for r in ("uncalibrated", "calibrated-gt", "calibrated-coherence", "calibrated-alternated") if ious[(r, n)]}
        if alt_errors[n]:
            entry["alternated"] = {**summarise(alt_errors[n]), "kept": float(np.mean(alt_kept[n]))}
        out["per_view_count"][str(n)] = entry
    if models is not None:
        out["uncalibrated_model"], out["calibrated_model"] = models["uncalibrated_model"], models["calibrated_model"]
    return out


def _auto_sweep(per_object: list[dict], n: int, margins=(0.0, 0.005, 0.01, 0.02, 0.05, 1.0)) -> dict:
    """Median rotation error of the ``--poses auto`` choice between the shape prior and coherence
    (the shape prior unless coherence's check is better by more than the margin), per margin."""
    out = {}
    rows = [o["views"][str(n)] for o in per_object if "check_shape" in o["views"].get(str(n), {})]
    for m in margins:
        errs = []
        for r in rows:
            errs.extend(r["shape_rotation_deg"] if r["check_shape"] >= r["check_coherence"] - m else r["rotation_deg"])
        out[str(m)] = {"median_rotation_deg": float(np.median(errs)) if errs else None, "shape_chosen": float(np.mean([r["check_shape"] >= r["check_coherence"] - m for r in rows])) if rows else None}
    return out


def _iou(prob: torch.Tensor, gt: torch.Tensor) -> float:
    from p2v.metrics import iou

    return float(iou(prob[None].float(), gt[None], thresholds=(0.3,))[0, 0])


def _calibrated(model, sample: dict, masks: torch.Tensor, cams: Cameras, grid) -> torch.Tensor:
    """The calibrated route on the first ``len(cams)`` views with ``cams`` on ``grid`` (the views' masks where the model takes them)."""
    from p2v.models.inference import inference_autocast

    n = len(cams)
    extra = {}
    if getattr(model.config, "needs_masks", False):
        extra["masks"] = masks[None, :, None].float()
    with inference_autocast(model):
        out = model(
            sample["images"][:, :n],
            cams.K[None].float(),
            cams.R[None].float(),
            cams.t[None].float(),
            cams.size[None].float(),
            torch.tensor([grid.translate], dtype=torch.float32),
            torch.tensor([grid.scale], dtype=torch.float32),
            **extra,
        )
    return out.volume[0].float()


def print_table(summary: dict) -> None:
    print(f"gauge: {summary['gauge']}")
    print("| set | views | median rel. rotation ° | mod half turn ° | ≤ 10° | centre % | shape prior ° | s/object (CPU) | IoU unc / gt / coherence |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name, st in summary["sets"].items():
        for n, e in st["per_view_count"].items():
            c = e["coherence"]
            sp = e.get("shape_prior", {}).get("median_rotation_deg")
            iou = e.get("iou", {})
            ious = " / ".join(f"{iou[r]:.3f}" for r in ("uncalibrated", "calibrated-gt", "calibrated-coherence") if r in iou) or "–"
            print(
                f"| {name} ({st['objects']}) | {n} | {c.get('median_rotation_deg', float('nan')):.1f} | {c.get('median_rotation_mod_half_turn_deg', float('nan')):.1f} | "
                f"{c.get('within_10deg', float('nan')):.2f} | {c.get('median_center_pct', float('nan')):.1f} | {'–' if sp is None else f'{sp:.1f}'} | "
                f"{e['seconds_per_object'] + e['feature_seconds_per_object']:.2f} ({e['cpu_seconds_per_object']:.2f}) | {ious} |"
            )


def plot(summary: dict, path: Path, baseline: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(summary["sets"].items())
    fig, axes = plt.subplots(1, len(sets), figsize=(4.2 * len(sets), 3.8), squeeze=False)
    views = summary["views"]
    for ax, (name, st) in zip(axes[0], sets):
        per = st["per_view_count"]
        label = "coherence" + (" + photo-consistency" if summary.get("photo", False) else "")
        ax.plot(views, [per[str(n)]["coherence"].get("median_rotation_deg") for n in views], marker="o", label=label)
        base = (baseline or {}).get("sets", {}).get(name)
        if base:
            ax.plot(views, [base["per_view_count"][str(n)]["coherence"].get("median_rotation_deg") for n in views], marker="x", color="grey", label="silhouettes and SIFT pairs only")
        ax.plot(views, [per[str(n)]["coherence"].get("median_rotation_mod_half_turn_deg") for n in views], marker="o", ls=":", label="coherence, mod half turn")
        if "shape_prior" in per[str(views[0])]:
            ax.plot(views, [per[str(n)]["shape_prior"].get("median_rotation_deg") for n in views], marker="s", label="shape prior")
        ax.plot([2, 4, 8], [20, 10, 10], color="grey", ls="--", lw=1, label="target")
        ax.set(xlabel="views", ylabel="median rotation error rel. to view 0 (°)", title=f"{name} ({st['objects']} objects)", xticks=views)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    fig.suptitle("gauge: first view's ground-truth camera only", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
