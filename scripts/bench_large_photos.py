"""Benchmark ``p2v reconstruct`` on phone-size photos: wall time and peak memory, whole and per stage.

The photos are made on the fly: the example car's eight 512² renders enlarged onto a uniform,
slightly noisy background (a product shot) in JPEGs of ``--size`` (default 8000 × 6000, 48
megapixels, what current phones write), with the render's alpha as mask files (``masks/``)
and the same photos downscaled by hand to 1024 px (full decode, Lanczos; ``hand/``).

Two kinds of measurement, each in a fresh process:

* **stages** — the pipeline's steps called one after another in one process (decode, mask,
  crop, model load, network, export, preview, report, and the report's self-assessment where
  the installed version has it), each with its wall time and its own peak resident memory
  (the kernel's high-water mark, reset before every stage through ``/proc/self/clear_refs``);
  plus, for reference, one photo decoded at full size as the command did before.
* **commands** — ``python -m p2v reconstruct`` as a user runs it: ``uncal_8`` (8 photos,
  uncalibrated), ``uncal_1`` (one photo), ``hand_8`` (the hand-downscaled copies, for the IoU
  of the two results), ``shape_8`` (``--poses shape``), ``colmap_8`` (``--poses colmap``) and
  ``colmap_masks_8`` (``--poses colmap --masks``): wall time and peak RSS of the child
  (``os.wait4``), with the stage times the report gives.

    python scripts/bench_large_photos.py --out docs/results/bench_large_photos.json
    python scripts/bench_large_photos.py --photos /tmp/photos --cases stages,uncal_8,uncal_1,hand_8   # keep the photos, some cases
    python scripts/bench_large_photos.py --photos /tmp/photos --cases colmap_8 --merge               # add a case to the JSON

The machine's load average is recorded before and after every case: timings are only
comparable at the same load (the reference machine has 2 cores); CPU seconds (all threads of the
process, user + system) are recorded beside every wall time and move less with the load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from benchlib import load

EXAMPLE = REPO / "p2v" / "examples" / "sample" / "ShapeNetRenderingHR" / "02958343"
COMMAND_CASES = ("uncal_8", "uncal_1", "hand_8", "shape_8", "colmap_8", "colmap_masks_8")
CASES = ("stages",) + COMMAND_CASES
TARGETS = {"uncal_8_seconds": 10.0, "uncal_8_peak_rss_mb": 1536.0, "uncal_1_seconds": 3.0, "iou_vs_hand_downscaled": 0.95, "any_case_peak_rss_mb": 1536.0}


# ----------------------------------------------------------------------------- photos


def make_photos(folder: Path, n: int, size: tuple[int, int], quality: int = 90, object_side: float = 0.6) -> dict:
    """``n`` JPEG photos of ``size`` (the example car's views), their masks and hand-downscaled copies."""
    from PIL import Image

    renders = sorted(EXAMPLE.glob("*/rendering/*.png"))
    if len(renders) < n:
        raise SystemExit(f"the example has {len(renders)} views, asked for {n}")
    w, h = size
    side = int(object_side * h)
    (folder / "masks").mkdir(parents=True, exist_ok=True)
    (folder / "hand").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    made = 0
    for i, r in enumerate(renders[:n]):
        photo = folder / f"photo_{i}.jpg"
        if photo.exists() and (folder / "masks" / f"photo_{i}.png").exists() and (folder / "hand" / f"photo_{i}.png").exists():
            continue
        made += 1
        obj = Image.open(r).convert("RGBA").resize((side, side), Image.Resampling.BICUBIC)
        canvas = Image.new("RGBA", (w, h), (235, 232, 228, 255))
        at = ((w - side) // 2, (h - side) // 2)
        canvas.alpha_composite(obj, at)
        rgb = np.asarray(canvas.convert("RGB"))
        del canvas
        # Sensor noise, a different pattern in every photo (a repeated one would give COLMAP
        # background matches that do not move with the object).
        tile = np.random.default_rng(i).normal(0.0, 3.0, (509, 509, 3)).astype(np.int16)
        out = np.empty_like(rgb)
        for y in range(0, h, 509):  # row bands: bounded temporaries
            band = rgb[y : y + 509].astype(np.int16) + np.tile(tile, (1, w // 509 + 1, 1))[: min(509, h - y), :w]
            out[y : y + 509] = np.clip(band, 0, 255)
        Image.fromarray(out).save(photo, quality=quality)
        mask = Image.new("L", (w, h), 0)
        mask.paste(obj.getchannel("A").point(lambda a: 255 if a >= 128 else 0), at)
        mask.save(folder / "masks" / f"photo_{i}.png")
        Image.open(photo).convert("RGB").resize((1024, round(1024 * h / w)), Image.Resampling.LANCZOS).save(folder / "hand" / f"photo_{i}.png")
    photos = sorted(folder.glob("photo_*.jpg"))[:n]
    return {
        "count": len(photos),
        "size": list(size),
        "megapixels": round(w * h / 1e6, 1),
        "jpeg_quality": quality,
        "mean_file_mb": round(float(np.mean([p.stat().st_size for p in photos])) / 2**20, 2),
        "object_side_fraction_of_height": object_side,
        "generation_seconds": round(time.perf_counter() - t0, 1) if made else None,  # None: made by an earlier run (--photos)
    }


# ----------------------------------------------------------------------------- memory


def _rss_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux ``clear_refs`` 5)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class Stages:
    """Wall time and peak RSS of each stage of one process."""

    def __init__(self):
        self.rows: dict[str, dict] = {}
        self.exact = True

    def run(self, name: str, fn, *args, **kwargs):
        self.exact &= _reset_peak()
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args, **kwargs)
        self.rows[name] = {
            "seconds": round(time.perf_counter() - t0, 3),
            "cpu_seconds": round(time.process_time() - c0, 3),
            "peak_rss_mb": round(_rss_mb("VmHWM"), 1),
            "rss_after_mb": round(_rss_mb("VmRSS"), 1),
        }
        return out


def run_stages(folder: Path, n: int) -> dict:
    """The pipeline of ``p2v reconstruct`` (uncalibrated) stage by stage, in this process."""
    stages = Stages()
    t_import = time.perf_counter()

    def imports():
        import torch  # noqa: F401

        from p2v.data import folder as _folder  # noqa: F401
        from p2v.export import save_mesh  # noqa: F401

    stages.run("import", imports)
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.folder import compute_alpha, load_views, prepare_views
    from p2v.data.images import read_image
    from p2v.export import save_mesh, save_preview, save_voxels, volume_to_surface
    from p2v.io import write_json
    from p2v.reconstruct import reconstruct_uncalibrated
    from p2v.report import write_report_html

    paths = sorted(folder.glob("photo_*.jpg"))[:n]
    views = stages.run("decode", load_views, paths)

    def masks():
        infos = []
        for v in views:
            alpha, info = compute_alpha(v.rgba, "auto", v.path.name)
            v.rgba[..., 3] = alpha
            infos.append(info)
        return infos

    made = stages.run("mask", masks)
    x, _, info, sil = stages.run("crop", prepare_views, views, mask_mode="file", return_masks=True)
    for v, m in zip(info["views"], made):
        v["mask_mode"] = m["mask_mode"]
    net, _ = stages.run("model_load", load_checkpoint, resolve_model(None, "uncalibrated"))
    rec = stages.run("network", reconstruct_uncalibrated, net, x)
    out = Path(tempfile.mkdtemp(prefix="p2v-bench-"))

    def export():
        save_voxels(rec.probabilities, rec.placement, out, "reconstruction", 0.3)
        mesh = volume_to_surface(rec.probabilities, rec.placement, level=0.3)  # as Reconstruction.save
        for fmt in ("obj", "ply", "glb"):
            save_mesh(mesh, out / f"reconstruction.{fmt}")
        return mesh

    mesh = stages.run("export", export)
    rgba = [v.rgba for v in views]
    stages.run("preview", save_preview, out / "preview.png", rgba, rec.probabilities, rec.placement, title="bench")
    report = {"images": [str(p) for p in paths], "route": "uncalibrated", "mask": info}

    def write_report():
        write_report_html(out / "report.html", report, rgba, rec.probabilities, rec.placement, 0.3, mesh=mesh, image_names=[p.name for p in paths])
        write_json(out / "report.json", report)

    stages.run("report", write_report)
    try:
        from p2v.reconstruct import assess_reconstruction
    except ImportError:
        assess_reconstruction = None
    if assess_reconstruction is not None:
        views_facts = [{**v, "mask_area_fraction": float((im.rgba[..., 3] >= 128).mean())} for v, im in zip(info["views"], views)]
        try:
            stages.run("self_assessment", assess_reconstruction, rec.probabilities, rec.placement, sil[:, 0], views_facts)
        except Exception as e:  # noqa: BLE001 - another version's signature: say so, keep the rest
            stages.rows["self_assessment"] = {"error": f"{type(e).__name__}: {e}"}
    stages.run("reference_full_size_decode_one_photo", read_image, paths[0])
    total = sum(r["seconds"] for n, r in stages.rows.items() if "seconds" in r and not n.startswith("reference"))
    total_cpu = sum(r["cpu_seconds"] for n, r in stages.rows.items() if "cpu_seconds" in r and not n.startswith("reference"))
    shutil.rmtree(out, ignore_errors=True)
    return {
        "views": len(paths),
        "stages": stages.rows,
        "pipeline_seconds_without_reference": round(total, 3),
        "pipeline_cpu_seconds_without_reference": round(total_cpu, 3),
        "peak_rss_exact_per_stage": stages.exact,
        "wall_seconds": round(time.perf_counter() - t_import, 3),
        "working_sizes": sorted({tuple(v.size) for v in views}),
        "decoded_sizes": sorted({tuple(v.decoded_size) for v in views}),
        "torch_threads": __import__("torch").get_num_threads(),
    }


# ----------------------------------------------------------------------------- commands


def run_command(argv: list[str], timeout: float) -> dict:
    """``python -m p2v ARGV`` in a child process: wall time, peak RSS (``os.wait4``), exit code, stderr tail."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen([sys.executable, "-m", "p2v", *argv], cwd=REPO, stdout=subprocess.DEVNULL, stderr=err)
        deadline = t0 + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        err.seek(0)
        tail = err.read().decode(errors="replace").strip().splitlines()[-3:]
    return {
        "seconds": round(wall, 2),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
        "exit_code": os.waitstatus_to_exitcode(status),
        "stderr_tail": tail,
    }


def _report_facts(out: Path) -> dict:
    p = out / "report.json"
    if not p.exists():
        return {}
    r = json.loads(p.read_text())
    facts = {"route": r.get("route"), "report_seconds": r.get("seconds"), "report_html_seconds": r.get("report_html_seconds")}
    views = (r.get("mask") or {}).get("views") or []
    if views:
        facts["working_size"] = views[0].get("image_size")
        facts["original_size"] = views[0].get("original_size")
        facts["mask_modes"] = sorted({v.get("mask_mode") for v in views})
    pe = r.get("pose_estimation") or {}
    if pe:
        facts["colmap"] = {k: pe.get(k) for k in ("image_size", "colmap_image_size", "mask_source", "num_registered", "timings", "seconds")}
    for k in ("poses", "pose_reason", "fallback_reason", "views_used"):
        if k in r:
            facts[k] = r[k]
    sa = r.get("self_assessment") or {}
    if "seconds" in sa:
        facts["self_assessment_seconds"] = sa["seconds"]
    if "shape_poses" in r and isinstance(r["shape_poses"], dict):
        facts["shape_poses_seconds"] = r["shape_poses"].get("seconds")
    return facts


def run_case(case: str, folder: Path, n: int, timeout: float) -> dict:
    photos = [str(p) for p in sorted(folder.glob("photo_*.jpg"))[:n]]
    out = Path(tempfile.mkdtemp(prefix=f"p2v-bench-{case}-"))
    args = {
        "uncal_8": photos,
        "uncal_1": photos[:1],
        "hand_8": [str(p) for p in sorted((folder / "hand").glob("photo_*.png"))[:n]],
        "shape_8": [*photos, "--poses", "shape"],
        "colmap_8": [*photos, "--poses", "colmap"],
        "colmap_masks_8": [*photos, "--poses", "colmap", "--masks", str(folder / "masks")],
    }[case]
    before = load()
    row = run_command(["reconstruct", *args, "--out", str(out)], timeout)
    row.update(load_before=before, load_after=load(), **_report_facts(out))
    npz = out / "reconstruction.npz"
    if npz.exists():  # kept beside the photos: the IoU of two cases run in different invocations
        (folder / "results").mkdir(exist_ok=True)
        shutil.copy2(npz, folder / "results" / f"{case}.npz")
    shutil.rmtree(out, ignore_errors=True)
    return row


# ----------------------------------------------------------------------------- main


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


def summarise(result: dict) -> dict:
    """Targets of the issue against what was measured (missing cases: None)."""
    cmd = result.get("commands", {})

    def get(case: str, key: str):
        return (cmd.get(case) or {}).get(key)

    rss = [r.get("peak_rss_mb") for r in cmd.values() if r.get("peak_rss_mb") is not None]
    rss += [r["peak_rss_mb"] for n, r in (result.get("stages", {}).get("stages") or {}).items() if "peak_rss_mb" in r and not n.startswith("reference")]
    measured = {
        "uncal_8_seconds": get("uncal_8", "seconds"),
        "uncal_8_peak_rss_mb": get("uncal_8", "peak_rss_mb"),
        "uncal_1_seconds": get("uncal_1", "seconds"),
        "iou_vs_hand_downscaled": result.get("iou_vs_hand_downscaled"),
        "any_case_peak_rss_mb": max(rss) if rss else None,
    }
    ok = {k: (None if v is None else (v >= TARGETS[k] if k.startswith("iou") else v <= TARGETS[k])) for k, v in measured.items()}
    return {"targets": TARGETS, "measured": measured, "met": ok}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(REPO / "docs" / "results" / "bench_large_photos.json"))
    ap.add_argument("--photos", help="folder for the generated photos (kept and reused; default: a temporary folder)")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, nargs=2, default=(8000, 6000), metavar=("W", "H"))
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    ap.add_argument("--merge", action="store_true", help="update the cases in an existing --out instead of replacing it")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per command case")
    ap.add_argument("--note", default="", help="a note on the machine state, stored in the JSON")
    ap.add_argument("--stages-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.stages_child:
        print(json.dumps(run_stages(Path(args.stages_child), args.views)))
        return
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {bad}; choose from {', '.join(CASES)}")
    tmp = None
    if args.photos:
        folder = Path(args.photos)
        folder.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="p2v-photos-")
        folder = Path(tmp.name)
    out_path = Path(args.out)
    result = json.loads(out_path.read_text()) if args.merge and out_path.exists() else {}
    result.update(machine=machine(), photos=make_photos(folder, args.views, tuple(args.size)))
    if args.note:
        result["note"] = args.note
    result.setdefault("commands", {})
    for case in cases:
        print(f"{case} ...", file=sys.stderr, flush=True)
        if case == "stages":
            before = load()
            child = subprocess.run([sys.executable, __file__, "--stages-child", str(folder), "--views", str(args.views)], capture_output=True, text=True, check=True)
            result["stages"] = {**json.loads(child.stdout.strip().splitlines()[-1]), "load_before": before, "load_after": load()}
            continue
        result["commands"][case] = run_case(case, folder, args.views, args.timeout)
        print(f"  {result['commands'][case]['seconds']} s, {result['commands'][case]['peak_rss_mb']} MB", file=sys.stderr, flush=True)
    a, b = (folder / "results" / f"{c}.npz" for c in ("uncal_8", "hand_8"))
    if a.exists() and b.exists() and {"uncal_8", "hand_8"} <= set(result["commands"]):
        pa, pb = (np.load(p)["probabilities"] >= 0.3 for p in (a, b))
        result["iou_vs_hand_downscaled"] = round(float((pa & pb).sum() / max(1, (pa | pb).sum())), 4)
    result["summary"] = summarise(result)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out_path.with_name(f".{out_path.name}.tmp")
    tmp_out.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp_out, out_path)
    print(json.dumps(result["summary"], indent=2))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
