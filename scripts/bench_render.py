"""Throughput of the r2n2 preset of ``p2v render`` (views per second, voxelization included).

Renders the same small data set with and without the high-resolution copy, with ``--workers``
processes, and writes JSON: wall-clock views/s, CPU seconds per view (robust when other jobs
share the machine), the load average around each run (throughput is only meaningful on an
otherwise idle machine), bytes on disk per object by kind, and a per-phase CPU-time breakdown
(one process, ``p2v.synth.profiling``) in milliseconds per view.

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

from benchlib import load, machine  # noqa: E402


def cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def sizes_by_kind(root: Path) -> dict[str, int]:
    """Bytes under ``root`` by top-level folder (ShapeNetRendering, ShapeNetRenderingHR, ShapeNetVox32, …)."""
    out: dict[str, int] = {}
    for p in root.rglob("*"):
        if p.is_file():
            top = p.relative_to(root).parts[0] if len(p.relative_to(root).parts) > 1 else "index files"
            out[top] = out.get(top, 0) + p.stat().st_size
    return dict(sorted(out.items()))


def bench(config, workers: int) -> dict:
    """Render ``config`` into a temporary folder with ``workers`` processes; timings and sizes."""
    from p2v.synth.command import render_dataset

    tmp = Path(tempfile.mkdtemp(prefix="p2v-bench-"))
    try:
        load_before = load()
        c0, t0 = cpu_seconds(), time.perf_counter()
        stats = render_dataset(tmp, config, workers=workers, progress=False)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        kinds = sizes_by_kind(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = max(stats["objects"], 1)
    return {
        "hr_size": config.hr_size,
        "voxels": list(config.voxels),
        "objects": stats["objects"],
        "views": stats["views"],
        "wall_s": round(wall, 3),
        "views_per_s": round(stats["views"] / wall, 2),
        "cpu_s_per_view": round(cpu / stats["views"], 4),
        "views_per_s_if_cores_free": round(workers * stats["views"] / cpu, 2),
        "bytes_per_object": int(sum(kinds.values()) / n),
        "bytes_per_object_by_kind": {k: int(v / n) for k, v in kinds.items()},
        "load_average_before": load_before,
        "load_average_after": load(),
    }


def phase_breakdown(config, objects: int) -> dict:
    """CPU milliseconds per view in each renderer phase, one process, the first ``objects`` objects."""
    from p2v.synth.presets import object_tasks, render_r2n2_object
    from p2v.synth.profiling import collect

    tasks = object_tasks(config)
    step = max(1, len(tasks) // max(objects, 1))
    chosen = tasks[::step][:objects]  # spread over the categories
    tmp = Path(tempfile.mkdtemp(prefix="p2v-bench-phases-"))
    try:
        import cv2

        cv2.setNumThreads(1)
        render_r2n2_object(tmp, config, chosen[0])  # imports and caches outside the timing
        t0 = time.process_time()
        with collect() as times:
            views = sum(render_r2n2_object(tmp, config, t)["views"] for t in chosen)
        total = time.process_time() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ms = {k: round(v / views * 1e3, 3) for k, v in sorted(times.items(), key=lambda kv: -kv[1])}
    ms["other (python glue)"] = round((total - sum(times.values())) / views * 1e3, 3)
    return {"hr_size": config.hr_size, "objects": len(chosen), "views": views, "cpu_ms_per_view": round(total / views * 1e3, 2), "phases_ms_per_view": ms}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="-", help="JSON output path (default stdout)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--categories", default="all")
    ap.add_argument("--objects-per-category", type=int, default=1)
    ap.add_argument("--voxels", default="32")
    ap.add_argument("--hr-size", type=int, default=512)
    ap.add_argument("--phase-objects", type=int, default=13, help="objects of the single-process phase breakdown (0 to skip)")
    args = ap.parse_args()

    from p2v.synth.command import build_config

    ns = argparse.Namespace(preset="r2n2", categories=args.categories, objects_per_category=args.objects_per_category, views=24, size=137, hr_size=args.hr_size, voxels=args.voxels, seed=0, supersample=4)
    config = build_config(ns)
    configs = [config]
    if config.hr_size:
        ns.hr_size = 0
        configs.append(build_config(ns))
    runs = [bench(c, args.workers) for c in configs]
    phases = [phase_breakdown(c, args.phase_objects) for c in configs] if args.phase_objects > 0 else []
    result = {
        "benchmark": "p2v render --preset r2n2 (137² anti-aliased, 24 views/object, voxelization included)",
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "machine": machine(),
        "load_average_1min": os.getloadavg()[0],
        "runs": runs,
        "phases": phases,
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
