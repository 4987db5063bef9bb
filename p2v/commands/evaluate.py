"""``p2v eval``: IoU (0.2/0.3/0.4/0.5) and F-Score@1 % per category and view count, JSON + Markdown + plot."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint on a data root's test split", description=__doc__)
    p.add_argument("--model", help="checkpoint (NAME.json/.safetensors or a run folder); default: the bundled weights of --route")
    p.add_argument("--route", choices=["uncalibrated", "calibrated"], help="route of the bundled default when --model is not given")
    p.add_argument("--data", required=True, help="data root in the ShapeNet/R2N2 layout")
    p.add_argument("--split", dest="split_file", help="split JSON (default DATA/split.json)")
    p.add_argument("--subset", default="test", choices=["train", "val", "test"])
    p.add_argument("--views", type=int, nargs="+", default=[1, 2, 3, 4, 5, 8, 12, 16, 20], help="view counts (first n views)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    p.add_argument("--no-fscore", action="store_true", help="skip F-Score@1%% (marching cubes + point sampling)")
    p.add_argument("--hires", type=int, choices=[256], help="high-resolution protocol: upsample predictions to 256³ (needs ShapeNetVox256)")
    p.add_argument("--categories", help="comma-separated synset ids")
    p.add_argument("--max-objects-per-category", type=int)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-baseline", action="store_true", help="skip the category-mean floor (mean training grid per category, threshold chosen on val)")
    p.add_argument("--fp32", action="store_true", help="float32 throughout (default: bf16 weights and autocast where the CPU or GPU supports bf16)")
    p.add_argument("--out", required=True, help="folder for eval.json, eval.md, iou_vs_views.png")
    from p2v.commands.train import add_bad_sample_options

    add_bad_sample_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from p2v.checkpoint import load_checkpoint, read_metadata, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.binvox import read_binvox
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.errors import P2VError
    from p2v.evaluate import EvalConfig, evaluate, per_category_table, summary_table
    from p2v.io import write_json, write_text
    from p2v.plots import markdown_table, plot_iou_vs_views
    from p2v.routes import route_for_model

    if args.model is None and args.route is None:
        raise P2VError("give --model CHECKPOINT or --route to use the bundled weights")
    stem = resolve_model(args.model, args.route or "uncalibrated")
    meta = read_metadata(stem)
    model, meta = load_checkpoint(stem)
    route = route_for_model(model, meta["route"])
    resolution = meta["model_config"]["resolution"]
    if min(args.views) < 1:
        raise P2VError("--views must be at least 1")
    dataset = R2N2Dataset(
        args.data,
        split=args.subset,
        n_views=max(args.views),
        resolution=resolution,
        split_file=args.split_file,
        categories=args.categories.split(",") if args.categories else None,
        preprocess=Preprocess(train=False),
        random_views=False,
        max_objects_per_category=args.max_objects_per_category,
        on_bad_sample=args.on_bad_sample,
        max_bad_fraction=args.max_bad_fraction,
    )
    if len(dataset) == 0:
        raise P2VError(f"the {args.subset} split is empty", args.data)
    gt_hires = None
    if args.hires:
        root = Path(args.data) / f"ShapeNetVox{args.hires}"

        def gt_hires(model_id: str, taxonomy_id: str) -> np.ndarray:
            return read_binvox(root / taxonomy_id / model_id / "model.binvox")[0].astype(np.float32)

    cfg = EvalConfig(view_counts=tuple(args.views), thresholds=tuple(args.thresholds), fscore=not args.no_fscore, hires=args.hires, batch_size=args.batch_size, workers=args.workers, bf16=not args.fp32)
    summary = evaluate(model, route, dataset, cfg, gt_hires=gt_hires)
    summary.update(model=str(stem), route=route.name, model_config=meta["model_config"], data=str(args.data), subset=args.subset)
    if dataset.bad_samples is not None:
        summary["bad_samples"] = dataset.bad_samples.summary()
    out = Path(args.out)
    write_json(out / "eval.json", summary)  # the primary result first: nothing below may lose it
    floor = None
    if not args.no_baseline:
        from p2v.baseline import category_mean_floor

        if args.hires:
            entry = {"skipped": "the floor is scored at the network's resolution, not with --hires"}
        else:
            categories = args.categories.split(",") if args.categories else None
            entry = category_mean_floor(args.data, args.subset, args.split_file, resolution, categories, args.max_objects_per_category)
        summary["baseline"] = {"category-mean": entry}
        if "skipped" in entry:
            print(f"p2v eval: note: category-mean floor skipped ({entry['skipped']})", file=sys.stderr)
        else:
            floor = entry
        write_json(out / "eval.json", summary)
    headers, rows = summary_table(summary)
    if floor is not None:
        rows.append(["category-mean floor (any views)", f"{floor['mean_over_samples']['iou@0.3']:.4f}", f"{floor['mean_over_categories']['iou@0.3']:.4f}", "–"])
    table = markdown_table(rows, headers)
    cat_headers, cat_rows = per_category_table(summary)
    per_cat = markdown_table(cat_rows, cat_headers)
    write_text(out / "eval.md", f"# Evaluation of {stem.name} ({route.name}) on {args.data} [{args.subset}]\n\n{table}\n\n## IoU@0.3 per category\n\n{per_cat}\n")
    written = [out / "eval.json", out / "eval.md"]
    ious = {n: summary["results"][str(n)]["mean_over_samples"]["iou@0.3"] for n in summary["view_counts"]}
    series = {f"{stem.name} ({route.name})": ious}
    if floor is not None:
        series["category-mean floor"] = {n: floor["mean_over_samples"]["iou@0.3"] for n in summary["view_counts"]}
    try:
        plot_iou_vs_views(series, out / "iou_vs_views.png", title=f"IoU@0.3 against views — {args.subset} split")
        written.append(out / "iou_vs_views.png")
    except Exception as e:  # noqa: BLE001 - an optional extra: a warning, the results stay
        print(f"p2v eval: warning: iou_vs_views.png not written ({type(e).__name__}: {e})", file=sys.stderr)
    print(table)
    if dataset.bad_samples is not None and dataset.bad_samples.entries:
        print(f"skipped {len(dataset.bad_samples.entries)} bad samples of {dataset.bad_samples.total} (listed in eval.json)")
    print(f"wrote {', '.join(map(str, written))}")
    return 0
