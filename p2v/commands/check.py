"""``p2v check DATA``: read every file of a data root in the ShapeNet/R2N2 layout, report what is broken.

For each model the split lists: the rendering metadata parses and has a line for every view
of ``renderings.txt``; every view decodes, all at one size; each view's camera (from its
metadata line, :func:`calib.cameras.r2n2_cameras`) is finite and sees the object's origin in
front of it and inside the image; every ``ShapeNetVox{R}/…/model.binvox`` present in the root
parses as an R³ grid; ``ShapeNetRenderingHR`` too when the root has it. Models run in
parallel processes with a progress bar. Writes a JSON report, prints one line, and exits
non-zero when anything is broken or missing.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="check that every file of a data root reads (images, voxels, metadata, cameras)", description=__doc__)
    p.add_argument("data", help="data root (ShapeNetRendering/, ShapeNetVox32/, split.json)")
    p.add_argument("--split", dest="split_file", help="split JSON (default DATA/split.json, then DATA/ShapeNet.json)")
    p.add_argument("--subsets", default="train,val,test", help="comma-separated splits to check (default all)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: one per core; 0 or 1: this process)")
    p.add_argument("--report", default="check.json", help="JSON report (default ./check.json)")
    p.set_defaults(func=run)


def _voxel_folders(root: Path) -> list[tuple[int, Path]]:
    out = []
    for d in sorted(root.glob("ShapeNetVox*")):
        suffix = d.name[len("ShapeNetVox") :]
        if d.is_dir() and suffix.isdigit():
            out.append((int(suffix), d))
    return out


def check_model(root: str, taxonomy_id: str, model_id: str, voxel_folders: list[tuple[int, str]], rendering_folders: list[str]) -> dict[str, Any]:
    """Every problem of one model: ``{"sample", "files", "problems": [{"file", "error", "kind"}]}``.

    ``kind`` is ``"missing"`` for an absent file or folder, else ``"corrupt"``.
    """
    import numpy as np

    from calib.cameras import r2n2_camera
    from p2v.data.binvox import read_binvox
    from p2v.data.r2n2 import read_metadata, read_r2n2_png, read_renderings_list
    from p2v.errors import P2VError

    root_path = Path(root)
    problems: list[dict[str, Any]] = []
    files = 0

    def problem(path: Path, error: str, kind: str = "corrupt") -> None:
        problems.append({"file": str(path), "error": error, "kind": kind})

    def attempt(path: Path, read):
        nonlocal files
        files += 1
        if not path.is_file():
            problem(path, f"{path}: file not found", "missing")
            return None
        try:
            return read(path)
        except P2VError as e:
            problem(path, str(e))
        except (OSError, ValueError) as e:  # a reader that let a library error through: still this file's fault
            problem(path, f"{path}: {e}")
        return None

    for folder in rendering_folders:
        rdir = Path(folder) / taxonomy_id / model_id / "rendering"
        if not rdir.is_dir():
            problem(rdir, f"{rdir}: rendering folder not found", "missing")
            continue
        meta = attempt(rdir / "rendering_metadata.txt", read_metadata)
        listing = rdir / "renderings.txt"
        names = attempt(listing, read_renderings_list) if listing.is_file() else None
        if names is None and meta is not None:
            names = [f"{i:02d}.png" for i in range(len(meta))]
        if meta is not None and names is not None and len(meta) < len(names):
            problem(rdir / "rendering_metadata.txt", f"{rdir / 'rendering_metadata.txt'}: has {len(meta)} lines but renderings.txt lists {len(names)} views")
        size = None
        for i, name in enumerate(names or []):
            img = attempt(rdir / name, read_r2n2_png)
            if img is None:
                continue
            h, w = img.shape[:2]
            if size is None:
                size = (w, h)
            elif size != (w, h):
                problem(rdir / name, f"{rdir / name}: view is {w}x{h} pixels, the first view is {size[0]}x{size[1]}")
            if meta is not None and i < len(meta):
                K, R, t = r2n2_camera(*meta[i][:4], w, h)
                # The object's origin: in front of the camera and inside the image, or the metadata line does not describe this view.
                z = float(t[2])
                u, v = (K @ t)[:2] / z if z > 0 else (np.nan, np.nan)
                if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(t))) or not (z > 0 and 0 <= u <= w and 0 <= v <= h):
                    problem(rdir / "rendering_metadata.txt", f"{rdir / 'rendering_metadata.txt'}: line {i + 1}: the camera of view {name} does not see the object's origin")
    for resolution, folder in voxel_folders:
        grid = attempt(Path(folder) / taxonomy_id / model_id / "model.binvox", lambda p: read_binvox(p)[0])
        if grid is not None and grid.shape != (resolution,) * 3:
            problem(Path(folder) / taxonomy_id / model_id / "model.binvox", f"voxel grid is {grid.shape[0]}^3 in ShapeNetVox{resolution}")
    return {"sample": f"{taxonomy_id}/{model_id}", "files": files, "problems": problems, "root": str(root_path)}


def run(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from p2v.data.r2n2 import SPLITS, _load_split_entries
    from p2v.errors import P2VError
    from p2v.io import write_json

    root = Path(args.data)
    if not root.is_dir():
        raise P2VError("data root not found", root)
    subsets = [s.strip() for s in args.subsets.split(",") if s.strip()]
    unknown = [s for s in subsets if s not in SPLITS]
    if unknown:
        raise P2VError(f"unknown splits {unknown} (expected {', '.join(SPLITS)})")
    entries, split_path = _load_split_entries(root, args.split_file)
    voxel_folders = [(r, str(d)) for r, d in _voxel_folders(root)]
    rendering_folders = [str(root / name) for name in ("ShapeNetRendering", "ShapeNetRenderingHR") if (root / name).is_dir()]
    if not (root / "ShapeNetRendering").is_dir() or not voxel_folders:
        raise P2VError("not a data root in the ShapeNet/R2N2 layout (it needs ShapeNetRendering/ and a ShapeNetVox{R}/ folder)", root)
    models = list(dict.fromkeys((e["taxonomy_id"], m) for e in entries for s in subsets for m in e[s]))
    if not models:
        raise P2VError(f"the split lists no models in {', '.join(subsets)}", split_path)

    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(models), desc="checking", unit="model")
    if args.workers <= 1:
        for tax, model in models:
            results.append(check_model(str(root), tax, model, voxel_folders, rendering_folders))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=min(args.workers, len(models))) as pool:
            chunk = max(1, min(64, len(models) // (8 * args.workers)))
            n = len(models)
            for res in pool.map(check_model, [str(root)] * n, [t for t, _ in models], [m for _, m in models], [voxel_folders] * n, [rendering_folders] * n, chunksize=chunk):
                results.append(res)
                bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0

    problems = [{"sample": r["sample"], **p} for r in results for p in r["problems"]]
    broken_models = sorted({p["sample"] for p in problems})
    listed = {m for _, m in models}
    on_disk = {d.name for d in (root / "ShapeNetRendering").glob("*/*") if d.is_dir()}
    report = {
        "data": str(root),
        "split_file": str(split_path),
        "subsets": subsets,
        "models": len(models),
        "files": sum(r["files"] for r in results),
        "seconds": seconds,
        "ok": not problems,
        "broken_models": len(broken_models),
        "missing_files": sum(p["kind"] == "missing" for p in problems),
        "corrupt_files": sum(p["kind"] == "corrupt" for p in problems),
        "problems": problems,
        "not_in_split": len(on_disk - listed) if subsets == list(SPLITS) else None,
    }
    write_json(args.report, report)
    if problems:
        first = problems[0]["error"]
        print(
            f"checked {len(models)} models ({report['files']} files) in {seconds:.1f} s: {len(broken_models)} broken,"
            f" {report['missing_files']} missing and {report['corrupt_files']} corrupt files, e.g. {first}; report: {args.report}"
        )
        return 1
    print(f"checked {len(models)} models ({report['files']} files) in {seconds:.1f} s: all files read; report: {args.report}")
    return 0
