"""``p2v demo --out DIR``: the main job on the bundled example.

On the few objects shipped in ``p2v/examples/sample`` (views rendered by ``p2v render``,
with their cameras and voxels): estimate poses with COLMAP, reconstruct one object without
poses (1 and 3 views), with poses from the shape prior (3 views, no COLMAP) and with COLMAP
poses, then compare the routes on every example object, beside the visual hull of the same
silhouettes and cameras, and print the table. Meshes, previews, the table and the plot land in DIR, with an
interactive page beside each (report.html, compare.html: one offline file each).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "sample"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the bundled example (poses, both routes, comparison)", description=__doc__)
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--data", default=str(EXAMPLE), help=argparse.SUPPRESS)
    p.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from p2v.cli import main as cli
    from p2v.data.r2n2 import read_split
    from p2v.errors import P2VError

    data, out = Path(args.data), Path(args.out)
    split = read_split(data / "split.json")
    objects = [(c["taxonomy_id"], m) for c in split for m in c["test"]]
    if not objects:
        raise P2VError("the bundled example has no test objects", data / "split.json")
    tax, mid = objects[0]
    lr = sorted((data / "ShapeNetRendering" / tax / mid / "rendering").glob("*.png"))
    hr = sorted((data / "ShapeNetRenderingHR" / tax / mid / "rendering").glob("*.png"))
    n = max(args.views)
    steps = [
        ("1/6 COLMAP pose estimation", ["poses", *map(str, hr[:n]), "--out", str(out / "poses")]),
        ("2/6 uncalibrated, 1 view", ["reconstruct", str(lr[0]), "--out", str(out / "uncalibrated-1view")]),
        ("3/6 uncalibrated, 3 views", ["reconstruct", *map(str, lr[:3]), "--out", str(out / "uncalibrated-3views")]),
        (
            "4/6 calibrated, poses from the shape prior, 3 views",
            ["reconstruct", *map(str, lr[:3]), "--poses", "shape", "--out", str(out / "calibrated-shape-3views")],
        ),
        ("5/6 calibrated, COLMAP poses", ["reconstruct", *map(str, hr[:n]), "--poses", "colmap", "--out", str(out / "calibrated-colmap")]),
        (
            "6/6 compare the routes",
            [
                "compare",
                "--data",
                str(data),
                "--views",
                *map(str, args.views),
                "--routes",
                "uncalibrated",
                "calibrated-gt",
                "calibrated-shape",
                "calibrated-colmap",
                "calibrated-colmap-free",
                "visual-hull-gt",
                "--out",
                str(out / "compare"),
            ],
        ),
    ]
    for title, argv in steps:
        print(f"\n== {title}: p2v {' '.join(argv[:1])} …", flush=True)
        rc = cli(argv)
        if rc:
            raise P2VError(f"demo step '{title}' failed (exit {rc})")
    report = json.loads((out / "calibrated-colmap" / "report.json").read_text())
    print(f"\nDone. Route used with COLMAP poses: {report['route']}. Look at:")
    for step_dir in ("uncalibrated-1view", "uncalibrated-3views", "calibrated-shape-3views", "calibrated-colmap"):
        print(f"  {out / step_dir / 'preview.png'}    {out / step_dir / 'report.html'} (interactive)")
    print(f"  {out / 'compare' / 'compare.png'}    {out / 'compare' / 'compare.md'}    {out / 'compare' / 'compare.html'} (interactive)")
    print("The .html pages are single offline files: open them in any browser, or mail them.")
    return 0
