"""``p2v render``: write a procedural benchmark (R2N2 layout or Things3D-style) to disk."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from p2v.errors import P2VError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render",
        help="render a procedural ShapeNet-style data set (R2N2 layout or Things3D protocol)",
        description="Render procedural objects of the 13 ShapeNet categories (or of 5 held-out ones: --categories heldout, "
        "or of shape families that teach geometry: --categories geometry, ood, validation) with voxels, cameras and split files. Output is deterministic from --seed, whatever --workers and --shard.",
    )
    p.add_argument("--preset", default="r2n2", help="r2n2 (ShapeNetRendering/ShapeNetVox32 layout) or things3d (default r2n2)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--categories",
        default="all",
        help="comma-separated synset ids, names or keywords: 'all' (the 13 R2N2 categories, the default), "
        "'heldout' (bathtub, bed, bottle, guitar, mug: categories the models never see, for transfer tests), "
        "'geometry' (5 training shape families: geo-compose, geo-thin, geo-concave, geo-holes, geo-blobs), "
        "'ood' (ood-knots: a shape and texture family kept out of training), "
        "'validation' (val-clusters: a shape family for validation alone, every object in the val split); combine them, e.g. all,geometry",
    )
    p.add_argument("--objects-per-category", type=int, default=10, metavar="N", help="objects per category (default 10)")
    p.add_argument("--views", type=int, default=24, metavar="N", help="views per object (default 24)")
    p.add_argument("--size", type=int, default=None, metavar="PX", help="image size (default 137 for r2n2, 256 for things3d)")
    p.add_argument("--hr-size", type=int, default=512, metavar="PX", help="r2n2: size of the high-resolution copy, 0 to skip (default 512)")
    p.add_argument("--hr-splits", default="train,val,test", help="r2n2: splits whose objects get the high-resolution copy (e.g. 'test' for training sets; default all)")
    p.add_argument("--texture-detail", metavar="CONTRAST,FREQ", help="r2n2: fix the fine texture layer, e.g. 0.8,100 (COLMAP registers few-view sets far more reliably; default: random per part)")
    p.add_argument("--voxels", default="32", help="comma-separated voxel resolutions (default 32)")
    p.add_argument("--supersample", type=int, default=4, help="anti-aliasing factor of the renders (default 4)")
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    p.add_argument("--shard", default="1/1", metavar="K/N", help="render only objects whose global index %% N == K-1 (default 1/1)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="worker processes (default: CPU count)")
    p.add_argument("--preview", action="store_true", help="also write OUT/preview.png, a labelled contact sheet")
    p.set_defaults(func=run)


def parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(v) for v in str(text).split("/"))
    except ValueError:
        raise P2VError(f"--shard must look like K/N (e.g. 2/8), got {text!r}") from None
    if n < 1 or not 1 <= k <= n:
        raise P2VError(f"--shard K/N needs 1 <= K <= N, got {text!r}")
    return k, n


def parse_int_list(text: str, what: str, lo: int, hi: int) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in str(text).split(",") if v.strip())
    except ValueError:
        raise P2VError(f"{what} must be comma-separated integers, got {text!r}") from None
    if not vals or any(not lo <= v <= hi for v in vals):
        raise P2VError(f"{what} values must be in [{lo}, {hi}], got {text!r}")
    return tuple(sorted(set(vals)))


def build_config(args: argparse.Namespace):
    """Validate the arguments into a :class:`~p2v.synth.presets.RenderConfig`."""
    from p2v.synth.categories import CATEGORIES, resolve_categories
    from p2v.synth.presets import PRESETS, RenderConfig

    if args.preset not in PRESETS:
        raise P2VError(f"--preset must be one of {', '.join(PRESETS)}, got {args.preset!r}")
    if not str(args.categories).strip():
        synsets = tuple(s for s, _ in CATEGORIES)
    else:  # "all" (the 13), "heldout", "geometry" and "ood" are resolve_categories' keywords
        synsets = resolve_categories(args.categories)
        if not synsets:
            raise P2VError("--categories is empty")
    size = args.size if args.size is not None else (137 if args.preset == "r2n2" else 256)
    for name, val, lo, hi in (("--objects-per-category", args.objects_per_category, 1, 10**6), ("--views", args.views, 1, 100), ("--size", size, 8, 4096), ("--supersample", args.supersample, 1, 8)):
        if not lo <= val <= hi:
            raise P2VError(f"{name} must be in [{lo}, {hi}], got {val}")
    if not (args.hr_size == 0 or 8 <= args.hr_size <= 4096):
        raise P2VError(f"--hr-size must be 0 or in [8, 4096], got {args.hr_size}")
    voxels = parse_int_list(args.voxels, "--voxels", 8, 512)
    return RenderConfig(
        preset=args.preset,
        synsets=synsets,
        objects_per_category=args.objects_per_category,
        views=args.views,
        size=size,
        hr_size=args.hr_size if args.preset == "r2n2" else 0,
        voxels=voxels,
        seed=args.seed,
        supersample=args.supersample,
        hr_splits=tuple(x.strip() for x in getattr(args, "hr_splits", "train,val,test").split(",") if x.strip()),
        detail=_parse_detail(getattr(args, "texture_detail", None)),
    )


def _keep_freed_memory() -> None:
    """Let glibc's malloc keep freed memory instead of returning it to the system.

    Rendering allocates and frees arrays of a few MB per view; by default glibc maps each
    anew (and trims the heap), so every view pays ~1,300 page faults (≈ 2.5 ms, 8 % of its
    time). Raising the mmap and trim thresholds keeps those pages in the process. No-op
    where the C library is not glibc.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters
        libc.mallopt(m_mmap_threshold, 256 << 20)
        libc.mallopt(m_trim_threshold, 512 << 20)
    except (OSError, AttributeError):
        pass


def _init_worker(own_process: bool = True) -> None:
    # Each worker is one process on one core: keep libraries from spawning their own threads.
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    if own_process:  # not in a caller's process (render_dataset with one worker runs in-process)
        _keep_freed_memory()


def _parse_detail(text: str | None) -> tuple[float, float] | None:
    if not text:
        return None
    try:
        c, f = (float(x) for x in text.split(","))
    except ValueError:
        raise P2VError(f"--texture-detail must be CONTRAST,FREQ (e.g. 0.8,100), got {text!r}") from None
    if not (0 <= c <= 1 and 1 <= f <= 1000):
        raise P2VError(f"--texture-detail contrast must be in [0, 1] and frequency in [1, 1000], got {text!r}")
    return (c, f)


def _work(job):
    from p2v.synth.presets import RENDERERS

    out, config, task = job
    return RENDERERS[config.preset](Path(out), config, task)


def render_dataset(out: Path, config, shard: tuple[int, int] = (1, 1), workers: int = 1, progress: bool = True) -> dict:
    """Write the data set (this shard's objects) plus split.json and dataset.json; returns stats."""
    import multiprocessing as mp

    from tqdm import tqdm

    from p2v.synth.presets import object_tasks, shard_tasks, write_index

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise P2VError(f"cannot create output folder ({e.strerror})", out) from None
    import cv2  # noqa: F401  (imported once here, shared by the forked workers)
    import open3d  # noqa: F401

    tasks = object_tasks(config)
    write_index(out, config, tasks)
    mine = shard_tasks(tasks, shard)
    jobs = [(str(out), config, t) for t in mine]
    t0 = time.perf_counter()
    stats = {"objects": 0, "views": 0, "bytes": 0, "dropped": 0}
    bar = tqdm(total=len(jobs), desc=f"render {config.preset}", unit="obj", disable=not progress)
    if workers <= 1 or len(jobs) <= 1:
        _init_worker(own_process=False)
        results = map(_work, jobs)
        pool = None
    else:
        pool = mp.get_context("fork").Pool(min(workers, len(jobs)), initializer=_init_worker)
        results = pool.imap_unordered(_work, jobs, chunksize=1)
    try:
        for r in results:
            stats["objects"] += 1
            stats["views"] += r["views"]
            stats["bytes"] += r["bytes"]
            stats["dropped"] += r.get("dropped", 0)
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    stats["seconds"] = time.perf_counter() - t0
    stats["views_per_second"] = stats["views"] / max(stats["seconds"], 1e-9)
    return stats


def run(args: argparse.Namespace) -> int:
    _keep_freed_memory()  # the p2v render process itself (renders in-process with --workers 1)
    config = build_config(args)
    shard = parse_shard(args.shard)
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise P2VError(f"--workers must be >= 1, got {workers}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise P2VError("--out exists and is not a folder", out)
    stats = render_dataset(out, config, shard, workers)
    print(
        f"p2v render: {stats['objects']} objects, {stats['views']} views"
        + (f" ({stats['dropped']} occluded views dropped)" if stats["dropped"] else "")
        + f", {stats['bytes'] / 1e6:.1f} MB in {stats['seconds']:.1f} s ({stats['views_per_second']:.1f} views/s) -> {out}"
    )
    if args.preview:
        from p2v.synth.presets import object_tasks
        from p2v.synth.preview import render_preview

        tasks = object_tasks(config)
        seeds = {s: [t.seed for t in tasks if t.synset == s][:3] for s in config.synsets}
        render_preview(out / "preview.png", list(config.synsets), seeds, views=3, size=137, seed=config.seed)
        print(f"p2v render: preview -> {out / 'preview.png'}")
    return 0
