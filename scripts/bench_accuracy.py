"""Accuracy of trained checkpoints beside the category-mean floor, with the budget that made them.

Evaluates every ``LABEL=CHECKPOINT`` on one data root's test split (``p2v.evaluate``, first
n views, IoU@0.3 and F-Score@1 %), fits the category-mean floor once (mean training grid per
category, threshold chosen on val: ``p2v.baseline``), and writes

* ``OUT.json``: per model the mean over samples and over categories at each view count, the
  per-category IoU, the margin over the floor, and the training budget read from the
  checkpoint's metadata (samples seen, wall seconds, legs and their machines);
* ``OUT.md``: the tables (all models, then IoU@0.3 per category at 1 view and at the largest
  view count);
* ``OUT.png``: IoU@0.3 against views for every model and the floor.

Checkpoints of the uncalibrated route can also be re-fused: ``LABEL=CHECKPOINT@avg`` runs the
checkpoint's encoder and decoder with average fusion (the paper's "avg" ablation, which has
no parameters to train). A calibrated checkpoint that takes the uncalibrated prior
(``prior_input``) gets it from the bundled Pix2Vox++/F; ``LABEL=CHECKPOINT@noprior`` runs it
without. ``LABEL=hull`` is the visual hull (silhouette carving, :mod:`calib.hull`) from the
same masks and true cameras: the classical anchor of the calibrated rows.

``--floor-data ROOT`` fits the floor on another root (the training set, when ``--data`` is
an evaluation root of unseen objects); categories that root has no training objects of
(the held-out categories, shape families) get the mean of all its training grids.

    python scripts/bench_accuracy.py --data data/r2n2 --out docs/results/accuracy \\
        F-mctx=runs/f32-mctx/best F-avg=runs/f32-mctx/best@avg LSM-Ctx-Fusion=runs/lsm-mctx/best
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any


def _budget(meta: dict[str, Any]) -> dict[str, Any]:
    curve = meta.get("curve", [])
    seconds = sum(float(r.get("seconds", 0.0)) for r in curve if isinstance(r.get("seconds"), (int, float)) and math.isfinite(float(r["seconds"])))
    return {
        "samples_seen": meta.get("samples_seen"),
        "train_seconds": seconds,
        "epochs": len(curve),
        "best_val_iou": meta.get("best_val_iou"),
        "legs": meta.get("legs", []),
    }


def _load(spec: str):
    from p2v.checkpoint import load_checkpoint, resolve_model

    path, _, fusion = spec.partition("@")
    if path == "hull":
        return None, {"route": "visual-hull", "model_config": {"resolution": 32}}
    model, meta = load_checkpoint(resolve_model(path, "uncalibrated"))
    if fusion == "noprior":
        return model, {**meta, "no_prior": True}
    if fusion:
        from p2v.models import ModelConfig, Pix2VoxPP

        if meta["route"] != "uncalibrated":
            raise SystemExit(f"{spec}: re-fusion (@{fusion}) is for Pix2Vox++ checkpoints")
        cfg = {**meta["model_config"], "fusion": fusion}
        other = Pix2VoxPP(ModelConfig.from_dict(cfg))
        own = model.state_dict()
        other.load_state_dict({k: v for k, v in own.items() if not k.startswith("fusion.")}, strict=False)
        model, meta = other.eval(), {**meta, "model_config": cfg}
    return model, meta


def _with_pooled_floor(base, data: str):
    """``base`` with a floor for every category of ``data``'s test split that it has no training
    objects of: the mean of all its training grids (weighted by their counts), thresholded at
    the median of its categories' thresholds."""
    import json

    import numpy as np

    split = json.loads((Path(data) / "split.json").read_text())
    missing = [c["taxonomy_id"] for c in split if c.get("test") and c["taxonomy_id"] not in base.means]
    if missing:
        total = sum(base.train_counts.values())
        pooled = sum(base.means[t] * (base.train_counts[t] / total) for t in base.means).astype(np.float32)
        threshold = float(np.median(list(base.thresholds.values())))
        for t in missing:
            base.means[t], base.thresholds[t], base.train_counts[t] = pooled, threshold, 0
    return base


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", help="LABEL=CHECKPOINT[@FUSION]")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True, help="path stem: OUT.json, OUT.md, OUT.png")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 3, 4, 5, 8])
    ap.add_argument("--max-objects-per-category", type=int)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--title", default="")
    ap.add_argument("--floor-data", help="root whose training split the floor is fitted on (default: --data)")
    args = ap.parse_args(argv)

    from p2v.baseline import CategoryMeanBaseline
    from p2v.cpu import describe
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.io import write_json, write_text
    from p2v.plots import markdown_table, plot_iou_vs_views
    from p2v.routes import VisualHullRoute, get_route, route_for_model

    out = Path(args.out)
    base = CategoryMeanBaseline.fit(args.floor_data or args.data)
    floor = _with_pooled_floor(base, args.data).score(args.data, "test", max_objects_per_category=args.max_objects_per_category)
    results: dict[str, Any] = {"data": str(args.data), "views": args.views, "machine": describe(), "floor": floor, "models": {}}
    for item in args.models:
        label, _, spec = item.partition("=")
        if not spec:
            raise SystemExit(f"expected LABEL=CHECKPOINT, got {item!r}")
        model, meta = _load(spec)
        ds = R2N2Dataset(
            args.data, split="test", n_views=max(args.views), resolution=meta["model_config"]["resolution"],
            preprocess=Preprocess(train=False), random_views=False, max_objects_per_category=args.max_objects_per_category,
        )
        t0 = time.perf_counter()
        if meta["route"] == "visual-hull":
            route = VisualHullRoute()
        elif meta.get("no_prior"):
            route = get_route(meta["route"])
        else:
            route = route_for_model(model, meta["route"])
        summary = evaluate(model, route, ds, EvalConfig(view_counts=tuple(args.views), workers=args.workers))
        entry = {
            "checkpoint": spec,
            "route": meta["route"],
            "model_config": meta["model_config"],
            "eval_seconds": time.perf_counter() - t0,
            "budget": _budget(meta),
            "iou@0.3": {n: summary["results"][str(n)]["mean_over_samples"]["iou@0.3"] for n in args.views},
            "iou@0.3_over_categories": {n: summary["results"][str(n)]["mean_over_categories"]["iou@0.3"] for n in args.views},
            "fscore@1%": {n: summary["results"][str(n)]["mean_over_samples"].get("fscore@1%") for n in args.views},
            "per_category": {n: {t: c["iou@0.3"] for t, c in summary["results"][str(n)]["per_category"].items()} for n in args.views},
            "names": {t: c["name"] for t, c in summary["results"][str(args.views[0])]["per_category"].items()},
        }
        entry["above_floor"] = {n: v - floor["mean_over_samples"]["iou@0.3"] for n, v in entry["iou@0.3"].items()}
        results["models"][label] = entry
        print(f"{label}: " + "  ".join(f"{n}v {v:.4f}" for n, v in entry["iou@0.3"].items()), flush=True)
        write_json(out.with_suffix(".json"), results)

    headers = ["model"] + [f"{n} view{'s' if n > 1 else ''}" for n in args.views] + ["samples seen", "training (min)"]
    rows = []
    for label, e in results["models"].items():
        b = e["budget"]
        rows.append([label] + [f"{e['iou@0.3'][n]:.3f}" for n in args.views] + [f"{b['samples_seen'] or 0:,}", f"{b['train_seconds'] / 60:.0f}"])
    f = floor["mean_over_samples"]["iou@0.3"]
    rows.append(["category-mean floor"] + [f"{f:.3f}"] * len(args.views) + ["–", "–"])
    md = [f"# {args.title or 'Accuracy'} ({args.data}, test split, IoU@0.3, mean over samples)", "", markdown_table(rows, headers), ""]
    any_model = next(iter(results["models"].values()))
    cats = list(any_model["names"])
    cat_headers = ["category", "floor"] + [f"{label} ({n}v)" for label in results["models"] for n in (args.views[0], args.views[-1])]
    cat_rows = []
    for t in cats:
        row = [f"{any_model['names'][t]}", f"{floor['per_category'].get(t, {}).get('iou@0.3', float('nan')):.3f}"]
        for e in results["models"].values():
            row += [f"{e['per_category'][n].get(t, float('nan')):.3f}" for n in (args.views[0], args.views[-1])]
        cat_rows.append(row)
    md += ["## IoU@0.3 per category", "", markdown_table(cat_rows, cat_headers), ""]
    write_text(out.with_suffix(".md"), "\n".join(md))
    series = {label: e["iou@0.3"] for label, e in results["models"].items()}
    series["category-mean floor"] = {n: f for n in args.views}
    plot_iou_vs_views(series, out.with_suffix(".png"), title=args.title or "IoU@0.3 against views (test split)")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
