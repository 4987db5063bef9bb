"""Benchmark COLMAP pose estimation (calib.estimate_poses) on procedural objects.

For each object (categories in turn, R2N2 view distribution), renders ``--views`` views at
``--size``², runs structure from motion, aligns the registered cameras to the ground truth
by Sim(3) (Umeyama on the centres) and records: whether every view registered, rotation
errors (degrees), centre errors (% of the camera distance), focal error and seconds.

    python scripts/bench_poses.py --objects 20 --views 24 --size 512 --out results.json

Rendering time is not counted in the per-object seconds.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.align import align_cameras
from calib.cameras import r2n2_intrinsics
from calib.colmap import ColmapOptions, PoseEstimationError, estimate_poses
from p2v.io import write_json


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=20)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0, help="first object seed")
    ap.add_argument("--known-intrinsics", action="store_true", help="give COLMAP the renderer's K (fixed) instead of estimating one shared camera")
    ap.add_argument("--supersample", type=int, default=2, help="renderer anti-aliasing samples per pixel side")
    ap.add_argument("--detail-contrast", type=float, default=None, help="override the textures' fine-detail contrast (stock: U[0.25, 0.45])")
    ap.add_argument("--detail-frequency", type=float, default=None, help="override the fine-detail frequency, cycles per unit (stock: U[40, 80])")
    ap.add_argument("--out", default="results.json")
    args = ap.parse_args(argv)

    from PIL import Image

    from calib.cameras import r2n2_cameras
    from p2v.synth import CATEGORIES, make_object, random_light, render_object_views, render_view, sample_r2n2_metadata

    def render(cat: str, seed: int):
        rng = np.random.default_rng(10_000 + seed)
        if args.detail_contrast is None and args.detail_frequency is None:
            return render_object_views(cat, seed, args.views, args.size, rng, supersample=args.supersample)[:2]
        obj = make_object(cat, seed)
        for tex in obj.textures:
            tex.detail = tex.detail if args.detail_contrast is None else args.detail_contrast
            tex.detail_frequency = tex.detail_frequency if args.detail_frequency is None else args.detail_frequency
        cams = r2n2_cameras(sample_r2n2_metadata(rng, args.views), args.size)
        imgs = []
        for v in range(args.views):
            K, R, t = (x[v].double().numpy() for x in (cams.K, cams.R, cams.t))
            imgs.append(render_view(obj, K, R, t, args.size, args.size, random_light(rng, R), supersample=args.supersample))
        return imgs, cams

    options = ColmapOptions()
    if args.known_intrinsics:
        options.intrinsics, options.intrinsics_size = r2n2_intrinsics(args.size), (args.size, args.size)
    cats = [name for _, name in CATEGORIES]
    rows = []
    rot_all, cen_all = [], []
    for k in tqdm(range(args.objects), desc="objects"):
        cat, seed = cats[k % len(cats)], args.seed + k
        images, cams = render(cat, seed)
        row = {"category": cat, "seed": seed}
        with tempfile.TemporaryDirectory() as tmp:
            paths = []
            for i, im in enumerate(images):
                paths.append(Path(tmp) / f"{i:02d}.png")
                Image.fromarray(im).save(paths[-1])
            t0 = time.perf_counter()
            try:
                res = estimate_poses(paths, None, options)
            except PoseEstimationError as e:
                row.update(registered=0, all_registered=False, seconds=time.perf_counter() - t0, error=str(e))
                rows.append(row)
                continue
            row["seconds"] = time.perf_counter() - t0
        idx = torch.tensor([int(Path(n).stem) for n in res.registered])
        row.update(registered=len(idx), all_registered=len(idx) == args.views, timings=res.report["timings"],
                   median_features=float(np.median(list(res.report["features"].values()))),
                   mean_reprojection_error=res.report["mean_reprojection_error"], num_points=res.report["num_points"])
        if len(idx) >= 3:
            _, _, err = align_cameras(res.cameras.to(torch.float64), cams[idx].to(torch.float64))
            row.update({key: err[key] for key in ("median_rotation_deg", "max_rotation_deg", "median_center_pct", "max_center_pct", "median_focal_pct")})
            rot_all += err["rotation_deg"]
            cen_all += err["center_pct"]
        rows.append(row)
        tqdm.write(f"{cat:10s} seed {seed}: {row['registered']}/{args.views} registered, {row['seconds']:.1f} s"
                   + (f", rotation median {row['median_rotation_deg']:.3f}°, centre median {row['median_center_pct']:.3f} %" if "median_rotation_deg" in row else ""))

    full = [r for r in rows if r["all_registered"]]
    full_rot = [r["median_rotation_deg"] for r in full if "median_rotation_deg" in r]
    summary = {
        "objects": len(rows),
        "views": args.views,
        "size": args.size,
        "known_intrinsics": args.known_intrinsics,
        "detail_contrast": args.detail_contrast,
        "detail_frequency": args.detail_frequency,
        "fraction_fully_registered": len(full) / max(len(rows), 1),
        "fraction_views_registered": sum(r["registered"] for r in rows) / max(len(rows) * args.views, 1),
        "failed_objects": sum(r["registered"] < 2 for r in rows),
        # Over every registered view of every object with >= 3 registered views.
        "median_rotation_deg": float(np.median(rot_all)) if rot_all else None,
        "p95_rotation_deg": float(np.percentile(rot_all, 95)) if rot_all else None,
        "median_center_pct": float(np.median(cen_all)) if cen_all else None,
        "p95_center_pct": float(np.percentile(cen_all, 95)) if cen_all else None,
        # Objects with all views registered only.
        "fully_registered_median_rotation_deg": float(np.median(full_rot)) if full_rot else None,
        "seconds_per_object_mean": float(np.mean([r["seconds"] for r in rows])),
        "seconds_per_object_median": float(np.median([r["seconds"] for r in rows])),
        "options": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in vars(options).items()},
    }
    write_json(args.out, {"summary": summary, "objects": rows})
    print({k: v for k, v in summary.items() if k != "options"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
