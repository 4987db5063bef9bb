"""Pix2Vox++ fusion benchmark on the procedural r2n2 set: train through both stages, then
evaluate mctx, ctx and avg fusion on the test split at 1/2/3/4/5/8 views.

Stage 1 (single view, no fusion) is trained once and shared; stage 2 (1..k views, encoder and
decoder frozen) is trained for mctx and ctx from it; avg has no parameters and is the stage-1
network with average fusion. Writes OUT/bench_fusion.json and OUT/bench_fusion.png.

    python scripts/bench_fusion.py --data data/r2n2 --out runs/bench_fusion --stage1-epochs 20 --stage2-epochs 6
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--variant", default="F")
    ap.add_argument("--stage1-epochs", type=int, default=20)
    ap.add_argument("--stage2-epochs", type=int, default=6)
    ap.add_argument("--max-views", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 3, 4, 5, 8])
    ap.add_argument("--fusions", nargs="+", default=["mctx", "ctx", "avg"])
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=False)
    args = ap.parse_args()

    import torch

    from p2v.checkpoint import load_checkpoint, load_state, save_checkpoint
    from p2v.cpu import describe
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.io import write_json
    from p2v.models import ModelConfig, Pix2VoxPP
    from p2v.plots import plot_iou_vs_views
    from p2v.routes import get_route
    from p2v.train import Stage, TrainConfig, make_dataset, train

    out = Path(args.out)
    refiner = args.variant == "A"
    common = dict(data=args.data, route="uncalibrated", batch_size=args.batch_size, workers=args.workers, bf16=args.bf16, val_views=0)
    results: dict = {"data": args.data, "machine": describe(), "variant": args.variant, "stage1_epochs": args.stage1_epochs, "stage2_epochs": args.stage2_epochs, "runs": {}}

    t0 = time.perf_counter()
    s1 = TrainConfig(out=str(out / "stage1"), model=ModelConfig(args.variant, 32, "mctx", refiner).to_dict(), stages=[Stage("single-view", args.stage1_epochs, 1, False, False, 1e-3, int(0.6 * args.stage1_epochs) or None)], **common)
    h1 = train(s1)
    results["stage1"] = {"seconds": time.perf_counter() - t0, "best_val_iou": h1["best_val_iou"], "samples_per_s": [r["samples_per_s"] for r in h1["history"]]}

    route = get_route("uncalibrated")
    test = make_dataset(TrainConfig(out="", model={}, **common), "test", max(args.views), train=False)
    for fusion in args.fusions:
        t0 = time.perf_counter()
        if fusion == "avg":
            model = Pix2VoxPP(ModelConfig(args.variant, 32, "avg", refiner))
            state, _ = load_state(out / "stage1" / "last")
            model.load_state_dict({k: v for k, v in state.items() if not k.startswith("fusion.")}, strict=False)
            save_checkpoint(out / "avg" / "best", model, {"route": "uncalibrated", "model_config": model.config.to_dict(), "note": "stage-1 weights with average fusion"})
            train_info = {"seconds": 0.0}
        else:
            cfg = TrainConfig(
                out=str(out / fusion),
                model=ModelConfig(args.variant, 32, fusion, refiner).to_dict(),
                stages=[Stage("multi-view", args.stage2_epochs, args.max_views, True, True, 1e-3, int(0.6 * args.stage2_epochs) or None)],
                init_from=str(out / "stage1" / "last"),
                **common,
            )
            h = train(cfg)
            train_info = {"seconds": time.perf_counter() - t0, "best_val_iou": h["best_val_iou"], "samples_per_s": [r["samples_per_s"] for r in h["history"]]}
        model, _ = load_checkpoint(out / fusion / "best")
        summary = evaluate(model, route, test, EvalConfig(view_counts=tuple(args.views), batch_size=8, workers=args.workers))
        results["runs"][fusion] = {
            "train": train_info,
            "iou@0.3": {n: summary["results"][str(n)]["mean_over_samples"]["iou@0.3"] for n in args.views},
            "iou@0.3_mean_over_categories": {n: summary["results"][str(n)]["mean_over_categories"]["iou@0.3"] for n in args.views},
            "fscore@1%": {n: summary["results"][str(n)]["mean_over_samples"]["fscore@1%"] for n in args.views},
            "test_samples": summary["samples"],
            "seconds_per_sample": summary["seconds_per_sample"],
        }
        write_json(out / "bench_fusion.json", results)
        print(json.dumps({fusion: results["runs"][fusion]["iou@0.3"]}))
    plot_iou_vs_views({f"Pix2Vox++/{args.variant} {f}": r["iou@0.3"] for f, r in results["runs"].items()}, out / "bench_fusion.png", title="Fusion ablation on the procedural r2n2 test split (IoU@0.3)")
    write_json(out / "bench_fusion.json", results)


if __name__ == "__main__":
    main()
