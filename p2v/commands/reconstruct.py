"""``p2v reconstruct IMAGE... --out DIR``: voxels, mesh and a preview of one object.

Without ``--poses`` the uncalibrated route (Pix2Vox++) runs. With ``--poses`` the calibrated
route (LSM-Ctx-Fusion) runs on cameras from a file (``cameras.json`` in the project's
convention or a NeRF ``transforms.json``), from COLMAP run on the images (``colmap``), or from
an existing COLMAP sparse model folder. COLMAP poses are normalised into the grid frame
(reference-free: up from the cameras, centre where the optical axes meet, scale from the
camera distance); the outputs are also written in the COLMAP model's own frame, with the 4×4
similarity used. If COLMAP registers fewer than two views the command says so and falls back
to the uncalibrated route; ``report.json`` records which route produced the result and why.
``report.html`` shows it all in one offline page: inputs, the result to turn around, the route
and why, and the cameras and sparse points when there are poses.
``--poses shape`` poses the views against the uncalibrated reconstruction's silhouettes (no
COLMAP; masks needed); ``--poses auto`` tries COLMAP, then the shape prior, then keeps the
uncalibrated result (``poses`` and ``pose_reason`` in the report).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct one object from one or more images", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", help="image files or folders of images of ONE object (PNG/JPEG, RGB or RGBA)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--model", help="uncalibrated checkpoint (default: bundled Pix2Vox++/F 32³)")
    p.add_argument("--lsm-model", help="calibrated checkpoint (default: bundled LSM-Ctx-Fusion 32³)")
    p.add_argument("--poses", help="cameras.json | transforms.json | 'colmap' | COLMAP model folder | 'shape' (poses from the uncalibrated "
                   "reconstruction's silhouettes) | 'auto' (COLMAP if it registers >= 3 views and passes its check, else 'shape', else uncalibrated): use the calibrated route")
    p.add_argument("--mask", choices=["auto", "alpha", "uniform", "grabcut", "none"], default="auto", help="how to separate object and background")
    p.add_argument("--threshold", type=float, default=0.3, help="occupancy threshold for binvox and mesh")
    p.add_argument("--formats", default="obj,ply,glb", help="mesh formats to write")
    p.add_argument("--chunk", type=int, default=16, help="views per encoder/decoder batch (bounded memory for many views)")
    p.add_argument("--fp32", action="store_true", help="float32 throughout (default: bf16 weights and autocast where the CPU or GPU supports bf16)")
    p.add_argument("--no-preview", action="store_true")
    p.add_argument("--no-report", action="store_true", help="do not write report.html (the interactive, self-contained page)")
    p.set_defaults(func=run)


def _poses_from_source(source: str, image_paths: list[Path], rgba: list, out: Path, report: dict):
    """Cameras (one per image, in the images' pixel frame) and what frame they are in."""
    from calib import conversions
    from p2v.errors import P2VError

    names = [p.name for p in image_paths]
    if source == "colmap":
        from calib.colmap import ColmapOptions, estimate_poses

        t0 = time.perf_counter()
        res = estimate_poses(image_paths, out / "colmap", ColmapOptions())
        report["pose_estimation"] = {**res.report, "seconds": time.perf_counter() - t0}
        check = res.report.get("check") or {}
        if check and not check.get("passed", True):
            print("p2v reconstruct: warning: the COLMAP model failed the epipolar check; the calibrated result may be off", file=sys.stderr)
        return res.cameras, res.registered, res.points, "colmap"
    path = Path(source)
    if path.is_dir():
        model = conversions.read_colmap_model(path)
        keep = [n for n in names if n in model.names]
        if not keep:
            raise P2VError("none of the images is registered in this COLMAP model", path)
        return model.cameras[[model.names.index(n) for n in keep]], keep, model.points, "colmap"
    if path.suffix == ".json":
        try:
            cams, cam_names = conversions.read_cameras_json(path)
        except P2VError:
            cams, cam_names = conversions.read_nerf_transforms(path)  # a NeRF transforms.json
        cam_names = [Path(n).name for n in cam_names]
        missing = [n for n in names if n not in cam_names and Path(n).stem not in [Path(c).stem for c in cam_names]]
        if missing:
            raise P2VError(f"cameras file has no entry for {len(missing)} of {len(names)} image(s), e.g. {missing[0]}", path)
        stems = [Path(c).stem for c in cam_names]
        order = [cam_names.index(n) if n in cam_names else stems.index(Path(n).stem) for n in names]
        return cams[order], names, None, "file"
    raise P2VError("--poses must be a cameras/transforms JSON file, 'colmap', 'shape', 'auto', or a COLMAP model folder", source)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.folder import prepare_views
    from p2v.data.images import list_images, load_image
    from p2v.errors import P2VError
    from p2v.export import save_mesh, save_preview, save_voxels, transform_mesh, volume_to_mesh
    from p2v.io import write_json
    from p2v.reconstruct import reconstruct_calibrated, reconstruct_uncalibrated

    out = Path(args.out)
    paths = list_images(args.images)
    rgba = [load_image(p) for p in paths]
    formats = [f.strip().lower() for f in args.formats.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("obj", "ply", "glb")]
    if bad:
        raise P2VError(f"unknown mesh format(s) {bad}; choose from obj, ply, glb")
    report: dict = {"images": [str(p) for p in paths], "route": "uncalibrated"}
    t0 = time.perf_counter()
    recon = None
    sim = None
    points = None
    shown_cams = None  # cameras drawn in report.html (object frame)
    if args.poses in ("shape", "auto"):
        from p2v.pose_prior import reconstruct_with_pose_prior

        recon, info, sim, points, shown_cams = reconstruct_with_pose_prior(
            args.poses, paths, rgba, out, report, model=args.model, lsm_model=args.lsm_model, mask_mode=args.mask, chunk=args.chunk, bf16=not args.fp32
        )
        if report["route"] != "calibrated":
            print(f"p2v reconstruct: no poses ({report['pose_reason']}); the uncalibrated route's result is kept", file=sys.stderr)
    elif args.poses:
        from calib.align import normalize_frame
        from calib.colmap import PoseEstimationError

        try:
            cams, used, points, frame = _poses_from_source(args.poses, paths, rgba, out, report)
            keep = [i for i, p in enumerate(paths) if p.name in used]
            if frame == "colmap":
                cams, sim = normalize_frame(cams, points)
                report["similarity_colmap_to_grid"] = sim.matrix().tolist()
            views, cams_prep, info = prepare_views([rgba[i] for i in keep], cams, mask_mode=args.mask)
            lsm, meta = load_checkpoint(resolve_model(args.lsm_model, "calibrated"))
            recon = reconstruct_calibrated(lsm, views, cams_prep, bf16=not args.fp32)
            shown_cams = cams
            report.update(route="calibrated", model=meta.get("name", str(args.lsm_model or "bundled")), views_used=[paths[i].name for i in keep], dropped=[p.name for i, p in enumerate(paths) if i not in keep])
        except PoseEstimationError as e:
            print(f"p2v reconstruct: pose estimation failed ({e}); falling back to the uncalibrated route", file=sys.stderr)
            report.update(route="uncalibrated (fallback)", fallback_reason=str(e))
    if recon is None:
        views, _, info = prepare_views(rgba, None, mask_mode=args.mask)
        model, meta = load_checkpoint(resolve_model(args.model, "uncalibrated"))
        recon = reconstruct_uncalibrated(model, views, chunk=args.chunk, bf16=not args.fp32)
    report["seconds"] = time.perf_counter() - t0
    report["mask"] = info if isinstance(info, dict) else {}

    prob, placement = recon.probabilities, recon.placement
    written = save_voxels(prob, placement, out, "reconstruction", args.threshold)
    mesh = volume_to_mesh(prob, placement, level=args.threshold)
    files = [str(p) for p in written.values()]
    for fmt in formats:
        path = out / f"reconstruction.{fmt}"
        save_mesh(mesh, path)
        files.append(str(path))
    if sim is not None:
        inv = np.linalg.inv(sim.matrix())
        path = out / "reconstruction_colmap_frame.ply"
        save_mesh(transform_mesh(mesh, inv), path)
        files.append(str(path))
        report["similarity_grid_to_colmap"] = inv.tolist()
        if points is not None and len(points) and len(mesh.vertices):
            from p2v.metrics import sample_surface

            grid_pts = sim.apply_points(np.asarray(points))
            surf = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 20000)
            from scipy.spatial import cKDTree

            d, _ = cKDTree(surf).query(grid_pts)
            report["sparse_points_within_one_voxel"] = float(np.mean(d <= placement.voxel_size))
    if not args.no_preview:
        path = out / "preview.png"
        save_preview(path, rgba, prob, placement, title=f"{report['route']} route, {len(rgba)} view(s)")
        files.append(str(path))
    if not args.no_report:
        from p2v.report import write_report_html

        t1 = time.perf_counter()
        grid_points = sim.apply_points(np.asarray(points)) if sim is not None and points is not None and len(points) else None
        path = write_report_html(out / "report.html", report, rgba, prob, placement, args.threshold, mesh=mesh, cameras=shown_cams, points=grid_points, image_names=[p.name for p in paths])
        files.append(str(path))
        report["report_html_seconds"] = time.perf_counter() - t1
    report["files"] = files
    write_json(out / "report.json", report)
    occupied = int((prob >= args.threshold).sum())
    print(f"{report['route']} route: {len(rgba)} image(s) -> {prob.shape[0]}³ grid, {occupied} occupied voxels, {report['seconds']:.2f} s")
    for f in files + [str(out / "report.json")]:
        print(f"  {f}")
    return 0
