"""Throughput of the r2n2 preset of ``p2v render`` (views per second, voxelization included).

Renders the same small data set with and without the high-resolution copy, with ``--workers``
processes, and writes JSON: wall-clock views/s, CPU seconds per view (robust when other jobs
share the machine), bytes on disk per object.

    python scripts/bench_render.py --out bench_render.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def bench(config, workers: int) -> dict:
    from p2v.synth.command import render_dataset

    tmp = Path(tempfile.mkdtemp(prefix="p2v-bench-"))
    try:
        c0, t0 = cpu_seconds(), time.perf_counter()
        stats = render_dataset(tmp, config, workers=workers, progress=False)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "hr_size": config.hr_size,
        "voxels": list(config.voxels),
        "objects": stats["objects"],
        "views": stats["views"],
        "wall_s": round(wall, 3),
        "views_per_s": round(stats["views"] / wall, 2),
        "cpu_s_per_view": round(cpu / stats["views"], 4),
        "views_per_s_if_cores_free": round(workers * stats["views"] / cpu, 2),
        "bytes_per_object": int(size / max(stats["objects"], 1)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="-", help="JSON output path (default stdout)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--categories", default="all")
    ap.add_argument("--objects-per-category", type=int, default=1)
    ap.add_argument("--voxels", default="32")
    ap.add_argument("--hr-size", type=int, default=512)
    args = ap.parse_args()

    from p2v.synth.command import build_config

    ns = argparse.Namespace(preset="r2n2", categories=args.categories, objects_per_category=args.objects_per_category, views=24, size=137, hr_size=args.hr_size, voxels=args.voxels, seed=0, supersample=4)
    config = build_config(ns)
    runs = [bench(config, args.workers)]
    if config.hr_size:
        ns.hr_size = 0
        runs.append(bench(build_config(ns), args.workers))
    result = {
        "benchmark": "p2v render --preset r2n2 (137² from 4x super-sampling, 24 views/object)",
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "runs": runs,
    }
    text = json.dumps(result, indent=2)
    if args.out == "-":
        print(text)
    else:
        from p2v.io import write_text

        write_text(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
