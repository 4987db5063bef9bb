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

``--speed`` instead times the calibrated route alone (no data, no runs): the bundled
LSM-Ctx-Fusion configuration (random weights; ``--model`` for a checkpoint's) at 1/4/8 views
(disc silhouettes where the model takes them), the inference fast path as ``p2v reconstruct``
runs it (``p2v.models.inference`` with this CPU's choices, :mod:`p2v.cpu`) against the model
as it is (``eager``: fp32, eager, NCHW, views in one batch, ``p2v reconstruct --no-fast``'s
path) and, for models without silhouette inputs, a naive reference (``loop``: the same with a
Python loop over views through encoder, unprojection and per-view 3-D block), interleaved, in
ms per view; it writes ``docs/results/bench_lsm_speed_<cpu kind>.json`` (a minute or two)::

    python scripts/bench_lsm.py --speed [--threads 2] [--precision auto]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench.py, benchlib.py
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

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


def speed(args: argparse.Namespace) -> None:
    """``--speed``: ms per view of the calibrated route, fast path against the naive reference."""
    import torch
    from bench import agreement, lsm_inputs, naive_lsm_forward, summary
    from benchlib import CLOCKS, machine

    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v.cpu import cpu_kind, use_bf16
    from p2v.io import write_json
    from p2v.models.inference import inference_autocast, inference_model

    if args.threads:
        torch.set_num_threads(args.threads)
    clock = CLOCKS[args.clock]
    if args.clock == "thread" and torch.get_num_threads() != 1:
        raise SystemExit("--clock thread measures one thread's CPU time: use it with --threads 1")
    device = torch.device("cpu")
    torch.manual_seed(0)
    if args.model:
        from p2v.checkpoint import load_checkpoint

        model, _ = load_checkpoint(args.model)
        label = str(args.model)
    else:
        cfg = json.loads((Path(__file__).resolve().parents[1] / "p2v" / "weights" / "lsm-ctx-fusion-32.json").read_text())["model_config"]
        model = LSMFusionNet(LSMConfig.from_dict(cfg))
        label = "the bundled LSM-Ctx-Fusion configuration, random weights"
    model = model.eval()
    needs_masks = bool(getattr(model.config, "needs_masks", False))
    bf16 = use_bf16(device, args.precision)
    fast = inference_model(model, device, "bf16" if bf16 else "fp32")
    out_path = Path(args.speed_out or Path(__file__).resolve().parents[1] / "docs" / "results" / f"bench_lsm_speed_{cpu_kind()}.json")
    result: dict = {
        "machine": machine(device),
        "model": label,
        "model_config": model.config.to_dict(),
        "precision": args.precision,
        "bf16": bf16,
        "clock": args.clock,
        "fast_path": "p2v.models.inference.inference_model (p2v reconstruct's), this CPU's choices (p2v.cpu)",
        "reference": {
            "eager": "the model as it is: fp32, eager, NCHW, views in one batch (torch.no_grad)",
            "loop": "fp32 eager NCHW, a Python loop over views through encoder, unprojection and per-view 3-D block"
            + (" (not for models with silhouette inputs)" if needs_masks else ""),
        },
        "views": {},
    }
    for v in args.speed_views:
        inputs = lsm_inputs(v, device)
        kw: dict = {}
        if needs_masks:
            yy, xx = torch.meshgrid(torch.arange(224.0), torch.arange(224.0), indexing="ij")
            disc = (((yy - 111.5) ** 2 + (xx - 111.5) ** 2) < 75.0**2).float()
            kw["masks"] = disc.expand(1, v, 1, 224, 224).contiguous()

        def eager(inputs: tuple = inputs, kw: dict = kw) -> torch.Tensor:
            with torch.no_grad():
                return model(*inputs, **kw).volume

        def fst(inputs: tuple = inputs, kw: dict = kw) -> torch.Tensor:
            with torch.inference_mode(), inference_autocast(fast, device):
                return fast(*inputs, **kw).volume

        fns = {"eager": eager, "fast": fst}
        if not needs_masks:
            fns["loop"] = lambda inputs=inputs: naive_lsm_forward(model, *inputs)
        for fn in fns.values():  # warm-up
            with torch.no_grad():
                fn()
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.repeats):
            for name, fn in fns.items():
                t0 = clock()
                with torch.no_grad():
                    fn()
                times[name].append((clock() - t0) * 1000)
        e = {k: summary(t) for k, t in times.items()}
        for k in times:
            e[k]["median_ms_per_view"] = e[k]["median_ms"] / v
        for k in times:
            if k != "fast":
                e[f"speedup_vs_{k}"] = e[k]["median_ms"] / e["fast"]["median_ms"]
        e["fast_vs_fp32"] = agreement(eager(), fst())
        result["views"][str(v)] = e
        refs = "  ".join(f"{k} {e[k]['median_ms_per_view']:.1f} ms/view (x{e[f'speedup_vs_{k}']:.2f})" for k in times if k != "fast")
        print(f"calibrated {v} views: fast {e['fast']['median_ms_per_view']:.1f} ms/view;  {refs}", flush=True)
        write_json(out_path, result)
    print(f"wrote {out_path}")


def per_views(summary: dict, views: list[int], key: str = "iou@0.3") -> dict[str, float]:
    return {str(n): summary["results"][str(n)]["mean_over_samples"][key] for n in views}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="procedural r2n2 data root (with ShapeNetRenderingHR for COLMAP); required without --speed")
    ap.add_argument("--runs", help="folder with (or for) the gru/avg/mctx training runs; required without --speed")
    ap.add_argument("--out", help="output folder; required without --speed")
    ap.add_argument("--speed", action="store_true", help="only time the calibrated route: fast path vs naive reference, ms per view")
    ap.add_argument("--speed-views", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--speed-out", help="--speed: JSON file (default docs/results/bench_lsm_speed_<cpu kind>.json)")
    ap.add_argument("--repeats", type=int, default=5, help="--speed: timed runs of each path per view count")
    ap.add_argument("--threads", type=int, default=0, help="--speed: torch threads (0: torch's default)")
    ap.add_argument("--clock", choices=["wall", "thread"], default="wall", help="--speed: wall, or CPU time of the thread (with --threads 1)")
    ap.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto", help="--speed: the fast path's dtype (auto: p2v.cpu's)")
    ap.add_argument("--model", help="--speed: a calibrated checkpoint instead of the bundled configuration with random weights")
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
    if args.speed:
        speed(args)
        return
    if not (args.data and args.runs and args.out):
        ap.error("--data, --runs and --out are required (or --speed)")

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
