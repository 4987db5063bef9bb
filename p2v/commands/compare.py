"""``p2v compare``: every route on exactly the same objects and views → table (MD/CSV/JSON), plot and page.

A route is a pose source × a method (``p2v.compare.ENTRIES``): ``uncalibrated``,
``calibrated-{gt,colmap,colmap-free,shape,auto}`` (LSM-Ctx-Fusion with the data set's, COLMAP's
or the shape prior's cameras) and ``visual-hull-{gt,shape,colmap}`` (silhouette carving from the
same masks and cameras). Each row reports the time to get its cameras and the time to
reconstruct from them.
"""

from __future__ import annotations

import argparse
from pathlib import Path


# The names of p2v.compare.ROUTES and CompareConfig.routes (tests/test_cli.py checks they
# agree): building the parser of every command must not import torch.
ROUTE_NAMES = (
    "uncalibrated", "calibrated-gt", "calibrated-colmap", "calibrated-colmap-free", "calibrated-shape",
    "calibrated-coherence", "calibrated-auto", "visual-hull-gt", "visual-hull-shape", "visual-hull-colmap",
)  # fmt: skip
DEFAULT_ROUTES = ("uncalibrated", "calibrated-gt", "calibrated-colmap", "visual-hull-gt")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="compare the routes (uncalibrated, calibrated with each pose source, visual hull) on the same data", description=__doc__)
    p.add_argument("--data", required=True, help="data root in the ShapeNet/R2N2 layout (with ShapeNetRenderingHR for COLMAP)")
    p.add_argument("--split", dest="split_file")
    p.add_argument("--subset", default="test", choices=["train", "val", "test"])
    p.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--routes", nargs="+", default=list(DEFAULT_ROUTES), choices=list(ROUTE_NAMES), help="rows of the table (default: %(default)s)")
    p.add_argument("--model", help="uncalibrated checkpoint (default: bundled)")
    p.add_argument("--lsm-model", help="calibrated checkpoint (default: bundled)")
    p.add_argument("--categories")
    p.add_argument("--max-objects-per-category", type=int)
    p.add_argument("--no-fscore", action="store_true")
    p.add_argument("--fp32", action="store_true", help="float32 throughout (default: bf16 weights and autocast where the CPU or GPU supports bf16)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=run)


def write_outputs(result: dict, out: Path) -> str:
    """compare.json, compare.md, compare.csv and compare.png under ``out``; returns the Markdown table."""
    from p2v.io import atomic_open, write_json, write_text
    from p2v.plots import markdown_table, plot_iou_vs_views

    write_json(out / "compare.json", result)
    headers = ["route", "views", "IoU", "F-Score@1%", "objects", "failed poses", "views registered", "s/object (poses)", "s/object (reconstruction)"]
    rows = []
    for route, per in result["routes"].items():
        for n, e in per.items():
            rows.append([
                route,
                n,
                f"{e['iou']:.4f}",
                "–" if e["fscore"] is None else f"{e['fscore']:.4f}",
                str(e["objects"]),
                str(e["failed_poses"]),
                f"{e['views_registered_mean']:.1f}" if "views_registered_mean" in e else "–",
                f"{e['pose_seconds_per_object']:.2f}" if "pose_seconds_per_object" in e else "–",
                f"{e['seconds_per_object']:.3f}",
            ])
    table = markdown_table(rows, headers)
    cats = sorted({t for per in result["routes"].values() for e in per.values() for t in e["per_category"]})
    cat_rows = []
    for route, per in result["routes"].items():
        for n, e in per.items():
            cat_rows.append([route, n] + [f"{e['per_category'][t]['iou']:.3f}" if t in e["per_category"] else "–" for t in cats])
    names = {t: e["per_category"][t]["name"] for per in result["routes"].values() for e in per.values() for t in e["per_category"]}
    cat_table = markdown_table(cat_rows, ["route", "views"] + [names[t] for t in cats])
    write_text(out / "compare.md", f"# Routes compared on {result['data']} [{result['subset']}], {result['objects']} objects, IoU@{result['threshold']:g}\n\n{table}\n\n## IoU per category\n\n{cat_table}\n")
    with atomic_open(out / "compare.csv", "w") as f:
        f.write(",".join(headers) + "\n")
        for r in rows:
            f.write(",".join(r) + "\n")
    lines = {route: {int(n): e["iou"] for n, e in per.items()} for route, per in result["routes"].items()}
    hulls = [r for r in lines if r.startswith("visual-hull")]  # the classical anchor, dashed
    plot_iou_vs_views(lines, out / "compare.png", title=f"IoU@{result['threshold']:g} against views ({result['objects']} objects)", dashed=hulls)
    return table


def run(args: argparse.Namespace) -> int:
    import time

    from p2v.compare import CompareConfig, compare
    from p2v.report import PredictionStore, write_compare_html

    cfg = CompareConfig(
        data=args.data,
        out=args.out,
        views=tuple(args.views),
        routes=tuple(args.routes),
        bf16=not args.fp32,
        split_file=args.split_file,
        subset=args.subset,
        categories=args.categories.split(",") if args.categories else None,
        max_objects_per_category=args.max_objects_per_category,
        fscore=not args.no_fscore,
        uncalibrated_model=args.model,
        calibrated_model=args.lsm_model,
    )
    store = PredictionStore(views=max(cfg.views), threshold=cfg.threshold)
    result = compare(cfg, predictions=store)
    out = Path(args.out)
    table = write_outputs(result, out)
    t0 = time.perf_counter()
    write_compare_html(out / "compare.html", result, store, out / "compare.png")
    seconds = time.perf_counter() - t0
    print(table)
    print(f"wrote {out / 'compare.json'}, compare.md, compare.csv, compare.png, compare.html ({seconds:.2f} s)")
    return 0
