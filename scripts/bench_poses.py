"""Benchmark COLMAP pose estimation (calib.estimate_poses) on procedural objects.

For each object (categories in turn, R2N2 view distribution), renders ``--views`` views at
``--size``², runs structure from motion, aligns the registered cameras to the ground truth
by Sim(3) (Umeyama on the centres) and records: whether every view registered, rotation
errors (degrees), centre errors (% of the camera distance), focal error, wall and CPU
seconds per phase (prepare, extract, match, map), the model check (consistency with the
verified matches, views rejected) and the machine's load average. The summary has the
same numbers per category.

    python scripts/bench_poses.py --objects 20 --views 24 --size 512 --out results.json
    python scripts/bench_poses.py --set guided_matching=true --set domain_size_pooling=true  # an ablation

Rendering time is not counted in the per-object seconds (``--render-cache DIR`` keeps the
renderings for later runs). Timings are only comparable at a low load average (the
machine has 2 cores): the JSON records it before, during and after the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.align import align_cameras
from calib.cameras import Cameras, r2n2_intrinsics
from calib.colmap import ColmapOptions, PoseEstimationError, estimate_poses
from p2v.cpu import describe
from p2v.io import write_json

PHASES = ("prepare", "extract", "match", "map")


def parse_set(items: list[str]) -> dict:
    """``["key=value", …]`` → ColmapOptions overrides (values parsed as JSON, else kept as strings)."""
    fields = {f.name for f in dataclasses.fields(ColmapOptions)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE with KEY one of {sorted(fields)}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def percentiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def summarise(rows: list[dict], views: int) -> dict:
    """Registration, accuracy and time over ``rows`` (one per object)."""
    rot = [x for r in rows for x in r.get("rotation_deg", [])]
    cen = [x for r in rows for x in r.get("center_pct", [])]
    full = [r for r in rows if r["all_registered"]]
    timed = [r for r in rows if "timings" in r]
    return {
        "objects": len(rows),
        "fully_registered": len(full),
        "fraction_fully_registered": len(full) / max(len(rows), 1),
        "fraction_views_registered": sum(r["registered"] for r in rows) / max(len(rows) * views, 1),
        # Views the verified matches connect to the largest group: no model can hold more.
        "fraction_views_connected": sum(r.get("connected_views", 0) for r in rows) / max(len(rows) * views, 1),
        "failed_objects": sum(r["registered"] < 2 for r in rows),
        "check_failed_objects": sum(not r.get("check_passed", False) for r in rows if r["registered"] >= 2),
        "rejected_views": sum(len(r.get("rejected", [])) for r in rows),
        # Over every registered view of every object with >= 3 registered views.
        "median_rotation_deg": percentiles(rot)["median"],
        "p95_rotation_deg": percentiles(rot)["p95"],
        "median_center_pct": percentiles(cen)["median"],
        "p95_center_pct": percentiles(cen)["p95"],
        "fully_registered_median_rotation_deg": float(np.median([r["median_rotation_deg"] for r in full if "median_rotation_deg" in r])) if full else None,
        "seconds_per_object_mean": float(np.mean([r["seconds"] for r in rows])) if rows else None,
        "seconds_per_object_median": float(np.median([r["seconds"] for r in rows])) if rows else None,
        "cpu_seconds_per_object_mean": float(np.mean([r["cpu_seconds"] for r in rows])) if rows else None,
        "phase_seconds_mean": {p: float(np.mean([r["timings"].get(p, 0.0) for r in timed])) for p in PHASES} if timed else {},
        "phase_cpu_seconds_mean": {p: float(np.mean([r["cpu_timings"].get(p, 0.0) for r in timed])) for p in PHASES} if timed else {},
    }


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
    ap.add_argument("--threads", type=int, default=-1, help="COLMAP threads (-1: all cores; 1 is repeatable)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a calib.colmap.ColmapOptions field (repeatable)")
    ap.add_argument("--render-cache", default=None, help="folder keeping the renderings (reused when present)")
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

    def rendered(cat: str, seed: int, folder: Path) -> tuple[list[Path], Cameras]:
        """PNG files of the views in ``folder`` (rendered unless already there) and the GT cameras."""
        done = folder / "cameras.npz"
        if not done.exists():
            folder.mkdir(parents=True, exist_ok=True)
            images, cams = render(cat, seed)
            for i, im in enumerate(images):
                Image.fromarray(im).save(folder / f"{i:02d}.png")
            np.savez(done, K=cams.K.numpy(), R=cams.R.numpy(), t=cams.t.numpy(), size=cams.size.numpy())
        z = np.load(done)
        return [folder / f"{i:02d}.png" for i in range(args.views)], Cameras(*(torch.from_numpy(z[k]) for k in ("K", "R", "t", "size")))

    options = ColmapOptions(num_threads=args.threads, **parse_set(args.set))
    if args.known_intrinsics:
        options.intrinsics, options.intrinsics_size = r2n2_intrinsics(args.size), (args.size, args.size)
    texture = f"c{args.detail_contrast}-f{args.detail_frequency}"
    cache = Path(args.render_cache) / f"{args.views}v-{args.size}px-ss{args.supersample}-{texture}" if args.render_cache else None
    cats = [name for _, name in CATEGORIES]
    rows = []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for k in tqdm(range(args.objects), desc="objects"):
            cat, seed = cats[k % len(cats)], args.seed + k
            paths, cams = rendered(cat, seed, (cache or Path(tmp)) / f"{cat}-{seed}")
            row: dict = {"category": cat, "seed": seed, "load_average": os.getloadavg()[0]}
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                res = estimate_poses(paths, None, options)
            except PoseEstimationError as e:
                row.update(registered=0, all_registered=False, seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0, error=str(e))
                row.update({key: e.report[key] for key in ("timings", "cpu_timings") if key in e.report})
                rows.append(row)
                tqdm.write(f"{cat:10s} seed {seed}: failed ({e})")
                continue
            row.update(seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)
            report = res.report
            check = report["check"]
            idx = torch.tensor([int(Path(n).stem) for n in res.registered])
            row.update(registered=len(idx), all_registered=len(idx) == args.views, dropped=report["dropped"],
                       connected_views=check["connected_views"], check_passed=check["passed"], consistency=check["consistency"], rejected=check["rejected"],
                       timings=report["timings"], cpu_timings=report["cpu_timings"], mapper_runs=len({(t["seed"], t.get("relaxed", False)) for t in report["mapper_trials"]}),
                       median_features=float(np.median(list(report["features"].values()))), verified_pairs=report["verified_pairs"],
                       mean_reprojection_error=report["mean_reprojection_error"], num_points=report["num_points"],
                       focal_px=report["camera_params"]["params"][0])
            if len(idx) >= 3:
                _, _, err = align_cameras(res.cameras.to(torch.float64), cams[idx].to(torch.float64))
                row.update({key: err[key] for key in ("median_rotation_deg", "max_rotation_deg", "median_center_pct", "max_center_pct", "median_focal_pct", "rotation_deg", "center_pct")})
            rows.append(row)
            tqdm.write(f"{cat:10s} seed {seed}: {row['registered']}/{args.views} registered ({row['connected_views']} connected), {row['seconds']:.1f} s"
                       + (f", rotation median {row['median_rotation_deg']:.3f}°, centre median {row['median_center_pct']:.3f} %" if "median_rotation_deg" in row else "")
                       + ("" if row["check_passed"] else ", CHECK FAILED"))

    summary = {
        "views": args.views,
        "size": args.size,
        "known_intrinsics": args.known_intrinsics,
        "detail_contrast": args.detail_contrast,
        "detail_frequency": args.detail_frequency,
        **summarise(rows, args.views),
        "machine": describe(),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "load_average_max_during": max(r["load_average"] for r in rows) if rows else None,
        "cpu_count": os.cpu_count(),
        "per_category": {cat: summarise([r for r in rows if r["category"] == cat], args.views) for cat in dict.fromkeys(r["category"] for r in rows)},
        "options": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(options).items()},
        "command": "python scripts/bench_poses.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    write_json(args.out, {"summary": summary, "objects": rows})
    print({k: v for k, v in summary.items() if k not in ("options", "per_category")})
    return 0


if __name__ == "__main__":
    sys.exit(main())
