"""Calibrated-route benchmark (the paper's "Effectiveness of the Camera Parameters").

On one procedural ``r2n2`` test split, IoU@0.3 (and F-Score@1 %) at 1/2/4/8 views of:

* **LSM-GRU**, **LSM-avg**, **LSM-Ctx-Fusion** with the data set's cameras: three LSM
  networks that differ only in the fusion (``lsm_fusion.LSMConfig.fusion`` = gru / avg /
  mctx), trained with the same trainer, schedule, data, seed and number of steps;
* **LSM-Ctx-Fusion with COLMAP poses** from the 512² copies of the same views, framed by a
  Sim(3) alignment to the reference cameras and, separately, by the reference-free
  normalisation (``p2v.compare`` routes ``calibrated-colmap`` and
  ``calibrated-colmap-free``), on a per-category subset (COLMAP costs seconds per object);
  objects where COLMAP fails count as failures and are scored by the uncalibrated route;
* **Pix2Vox++/F** (the uncalibrated route) for reference, on the full split and on the subset.

Training (``--train``) writes ``RUNS/{gru,avg,mctx}``; without it the runs must exist.
Writes ``OUT/bench_lsm.json`` and ``OUT/bench_lsm.png``.

    python scripts/bench_lsm.py --data data/r2n2 --runs runs/lsm --out runs/lsm --train \\
        --epochs 8 --steps-per-epoch 30 --colmap-per-category 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

FUSIONS = {"gru": "LSM-GRU", "avg": "LSM-avg", "mctx": "LSM-Ctx-Fusion"}


def train_config(args: argparse.Namespace, fusion: str):
    """The one training configuration all three fusions share (only ``fusion`` differs)."""
    from lsm_fusion import LSMConfig
    from p2v.train import TrainConfig, default_stages

    model = LSMConfig(
        encoder=args.encoder,
        fusion=fusion,
        resolution=32,
        grid_channels=args.grid_channels,
        feature_channels=32,
        unet3d_channels=tuple(args.unet3d_channels),
    ).to_dict()
    return TrainConfig(
        data=args.data,
        out=str(Path(args.runs) / fusion),
        route="calibrated",
        model=model,
        resolution=32,
        stages=default_stages("calibrated", 0, args.epochs, args.max_views, False),
        batch_size=args.batch_size,
        workers=args.workers,
        seed=args.seed,
        random_yaw=True,
        steps_per_epoch=args.steps_per_epoch,
        bf16=args.bf16,
    )


def per_views(summary: dict, views: list[int], key: str = "iou@0.3") -> dict[str, float]:
    return {str(n): summary["results"][str(n)]["mean_over_samples"][key] for n in views}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="procedural r2n2 data root (with ShapeNetRenderingHR for COLMAP)")
    ap.add_argument("--runs", required=True, help="folder with (or for) the gru/avg/mctx training runs")
    ap.add_argument("--out", required=True)
    ap.add_argument("--train", action="store_true", help="train the three fusions first (resumes finished/partial runs)")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=False, help="bf16 autocast in training (the recorded runs: fp32)")
    ap.add_argument("--steps-per-epoch", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--max-views", type=int, default=4)
    ap.add_argument("--encoder", default="resnet", choices=["resnet", "unet"])
    ap.add_argument("--grid-channels", type=int, default=16)
    ap.add_argument("--unet3d-channels", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--uncalibrated-model", help="Pix2Vox++ checkpoint (default: the bundled Pix2Vox++/F 32³)")
    ap.add_argument("--colmap-per-category", type=int, default=2, help="objects per category for the COLMAP rows (0: skip)")
    args = ap.parse_args()

    from p2v.checkpoint import load_checkpoint, read_metadata, resolve_model
    from p2v.compare import CompareConfig, compare
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.io import write_json
    from p2v.plots import plot_iou_vs_views
    from p2v.routes import get_route

    out = Path(args.out)
    views = sorted(set(args.views))
    result: dict = {"data": args.data, "views": views, "threshold": 0.3, "train": {}, "gt_poses": {}, "colmap_subset": {}}

    for fusion in FUSIONS:
        cfg = train_config(args, fusion)
        run = Path(cfg.out)
        if args.train:
            from p2v.train import train

            t0 = time.perf_counter()
            train(cfg)
            seconds = time.perf_counter() - t0
        else:
            seconds = None
        meta = read_metadata(run / "last")
        log = (run / "log.csv").read_text().splitlines()[1:]
        logged = sum(float(line.split(",")[-1]) for line in log if line)
        result["train"][fusion] = {
            "config": meta["train_config"],
            "best_epoch": meta.get("best_epoch"),
            "best_val_iou@0.3": meta.get("best_val_iou"),
            "epochs": len(log),
            "seconds_logged": logged,
            "seconds_this_call": seconds,
        }

    full = R2N2Dataset(args.data, split="test", n_views=max(views), resolution=32, preprocess=Preprocess(train=False), random_views=False)
    ecfg = EvalConfig(view_counts=tuple(views), batch_size=8, workers=args.workers)
    models = {FUSIONS[f]: (resolve_model(str(Path(args.runs) / f / "best"), "calibrated"), "calibrated") for f in FUSIONS}
    models["Pix2Vox++/F"] = (resolve_model(args.uncalibrated_model, "uncalibrated"), "uncalibrated")
    for label, (stem, route) in models.items():
        model, meta = load_checkpoint(stem)
        summary = evaluate(model, get_route(route), full, ecfg)
        result["gt_poses"][label] = {
            "iou@0.3": per_views(summary, views),
            "iou@0.3_mean_over_categories": {str(n): summary["results"][str(n)]["mean_over_categories"]["iou@0.3"] for n in views},
            "fscore@1%": per_views(summary, views, "fscore@1%"),
            "objects": summary["samples"],
            "seconds_per_object": summary["seconds_per_sample"],
            "per_category": {str(n): {t: c["iou@0.3"] for t, c in summary["results"][str(n)]["per_category"].items()} for n in views},
        }
        write_json(out / "bench_lsm.json", result)
        print(json.dumps({label: result["gt_poses"][label]["iou@0.3"]}))

    if args.colmap_per_category > 0:
        ccfg = CompareConfig(
            data=args.data,
            out=str(out),
            views=tuple(views),
            routes=("uncalibrated", "calibrated-gt", "calibrated-colmap", "calibrated-colmap-free"),
            max_objects_per_category=args.colmap_per_category,
            uncalibrated_model=args.uncalibrated_model,
            calibrated_model=str(Path(args.runs) / "mctx" / "best"),
        )
        cmp = compare(ccfg)
        result["colmap_subset"] = {"objects": cmp["objects"], "routes": cmp["routes"]}
        write_json(out / "bench_lsm.json", result)

    lines = {label: {n: r["iou@0.3"][str(n)] for n in views} for label, r in result["gt_poses"].items()}
    names = {"calibrated-colmap": "LSM-Ctx-Fusion, COLMAP poses (Sim(3))", "calibrated-colmap-free": "LSM-Ctx-Fusion, COLMAP poses (reference-free)"}
    for route, label in names.items():
        if route in result["colmap_subset"].get("routes", {}):
            n_obj = result["colmap_subset"]["objects"]
            lines[f"{label}, {n_obj} objects"] = {n: result["colmap_subset"]["routes"][route][str(n)]["iou"] for n in views}
    plot_iou_vs_views(lines, out / "bench_lsm.png", title="Calibrated vs uncalibrated, procedural r2n2 test split (IoU@0.3)")
    write_json(out / "bench_lsm.json", result)


if __name__ == "__main__":
    main()
