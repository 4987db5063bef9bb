"""``p2v poses IMAGE_OR_DIR... --out DIR``: camera poses of an object's views by COLMAP, the shape prior, silhouette coherence, or the best of them."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "poses",
        help="estimate camera poses of an object's views with COLMAP (structure from motion)",
        description="Estimate the camera of every view (one shared camera) by SIFT, exhaustive matching and incremental "
        "mapping (pycolmap). Writes DIR/sparse/ (COLMAP text model), DIR/cameras.json (registered views, project "
        "convention) and DIR/report.json (registered and dropped views, reprojection error, points, seconds).",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE_OR_DIR", help="image files or folders of images (RGBA: the alpha channel masks the features)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--method", default="colmap", choices=["colmap", "shape", "coherence", "auto"],
                   help="colmap: structure from motion; shape: align each view's silhouette to the uncalibrated reconstruction (object frame, "
                   "needs masks); coherence: pose the views against each other's silhouettes (+ SIFT pairs and the colours' photo-consistency), no category prior, "
                   "object-centred captures, a frame of their own (+Y up, the object centred, view 0 at azimuth 0); auto: COLMAP "
                   "(if it registers >= 3 views and passes its check, merged with the shape prior for the views it dropped), "
                   "shape or coherence, whichever explains the images best (the check in report.json) (default: %(default)s)")
    p.add_argument("--model", help="uncalibrated checkpoint for --method shape/auto (default: bundled Pix2Vox++/F)")
    p.add_argument("--mask", choices=["auto", "alpha", "uniform", "grabcut"], default="auto", help="masks for --method shape/auto (default: %(default)s)")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=["SIMPLE_PINHOLE", "SIMPLE_RADIAL"], help="model of the shared camera when intrinsics are unknown (default: %(default)s)")
    p.add_argument("--intrinsics", metavar="CAMERAS_JSON", help="known intrinsics: a cameras.json whose first camera's K and size are used (and kept fixed)")
    p.add_argument("--no-masks", action="store_true", help="ignore the alpha channel (extract features everywhere)")
    p.add_argument("--masks", metavar="DIR", help="the objects' own masks: a folder of mask images matched to the images by name (DIR/a.png for "
                   "a.jpg or a.png, or DIR/a.jpg.png; any non-zero pixel is object): COLMAP's feature masks, and the silhouettes of --method shape/auto")
    p.add_argument("--reference", metavar="CAMERAS_JSON", help="reference cameras (matched by image name): print and write rotation and centre errors after a Sim(3) alignment")
    p.add_argument("--max-features", type=int, default=None, help="SIFT features per image (default: ColmapOptions', 8192)")
    p.add_argument("--seed", type=int, default=0, help="COLMAP random seed (default: %(default)s)")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's log (as p2v --verbose does)")
    p.set_defaults(func=run)


def _match_reference(est, names: list[str], ref, ref_names: list[str], path: str):
    """Reference cameras for the estimated names (matched by file stem, as COLMAP names are ``<stem>.png``)."""
    from pathlib import Path

    import torch

    from p2v.errors import P2VError

    index = {Path(n).stem: i for i, n in enumerate(ref_names)}
    missing = [n for n in names if Path(n).stem not in index]
    if missing:
        raise P2VError(f"no reference camera for {', '.join(missing[:3])}{' …' if len(missing) > 3 else ''}", path)
    return ref[torch.tensor([index[Path(n).stem] for n in names], dtype=torch.long)]


def _run_shape(args: argparse.Namespace, images: list) -> int:
    """``--method shape|coherence|auto``: cameras from p2v.pose_prior (the object frame, or a reference-free one), written as cameras.json + report.json."""
    from pathlib import Path

    import torch

    from calib.align import align_cameras
    from calib.conversions import read_cameras_json, write_cameras_json
    from p2v.io import write_json
    from p2v.pose_prior import poses_for_images

    colmap_options = None
    if args.masks:
        from calib.colmap import ColmapOptions

        colmap_options = ColmapOptions(masks_dir=str(args.masks), use_masks=not args.no_masks)
    cams, names, report = poses_for_images(args.method, images, Path(args.out), model=args.model, mask_mode=args.mask, colmap_options=colmap_options, masks=args.masks)
    out = Path(args.out)
    write_cameras_json(out / "cameras.json", cams, names)
    if args.reference:
        ref, ref_names = read_cameras_json(args.reference, dtype=torch.float64)
        ref_sel = _match_reference(cams, names, ref, ref_names, args.reference)
        from calib.align import _rotation_angle_deg
        from calib.coherence_poses import relative_rotation_deg

        # Object frame (shape prior): errors without alignment. Every frame: rotations relative to
        # the first view (the gauge of a reference-free frame); after a Sim(3) where 3 views allow it.
        rot = _rotation_angle_deg(cams.R.double().numpy(), ref_sel.R.numpy())
        rel = relative_rotation_deg(cams.R, ref_sel.R)[1:]
        report["evaluation"] = {
            "frame": report.get("frame", "object"),
            "rotation_deg": rot.tolist(),
            "median_rotation_deg": float(torch.tensor(rot).median()),
            "rotation_relative_to_first_deg": rel.tolist(),
            "median_rotation_relative_to_first_deg": float(rel.median()) if len(rel) else None,
        }
        if len(names) >= 3:
            report["evaluation"]["after_sim3"] = {k: v for k, v in align_cameras(cams.to(torch.float64), ref_sel)[2].items() if k.startswith("median")}
        if report["evaluation"]["frame"] == "object":
            print(f"rotation error against the reference (object frame): median {report['evaluation']['median_rotation_deg']:.2f}°")
        if len(rel):
            print(f"rotation error relative to the first view: median {float(rel.median()):.2f}°")
    write_json(out / "report.json", report)
    amb = (report.get("shape_poses") or {}).get("views_ambiguous", 0) if report["poses"] != "coherence" else 0
    coh_amb = report["poses"] == "coherence" and (report.get("coherence_poses") or {}).get("ambiguous", False)
    print(f"{report['poses']} poses for {len(names)} of {len(images)} views ({report['pose_reason'] or report['poses']})"
          f"{f'; {amb} view(s) ambiguous (see report.json)' if amb else ''}{'; other camera sets explain the silhouettes as well (see report.json)' if coh_amb else ''}")
    print(f"wrote {out}/cameras.json, report.json")
    return 0


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from calib.align import align_cameras
    from calib.colmap import ColmapOptions, collect_images, estimate_poses
    from calib.conversions import read_cameras_json
    from p2v.errors import P2VError
    from p2v.io import write_json

    images = collect_images(args.images)
    if args.method != "colmap":
        return _run_shape(args, images)
    options = ColmapOptions(camera_model=args.camera_model, use_masks=not args.no_masks, masks_dir=str(args.masks) if args.masks else None, seed=args.seed, verbose=args.verbose or None)
    if args.max_features is not None:
        if args.max_features < 1:
            raise P2VError(f"--max-features must be at least 1, got {args.max_features}")
        options.max_num_features = args.max_features
    if args.intrinsics:
        cams, _ = read_cameras_json(args.intrinsics, dtype=torch.float64)
        if len(cams) == 0:
            raise P2VError("contains no cameras", args.intrinsics)
        options.intrinsics = cams.K[0].numpy()
        options.intrinsics_size = (int(cams.size[0, 0]), int(cams.size[0, 1]))
    ref = None
    if args.reference:
        ref, ref_names = read_cameras_json(args.reference, dtype=torch.float64)

    result = estimate_poses(images, Path(args.out), options)
    stale = Path(args.out) / "evaluation.json"
    if ref is None and stale.exists():
        stale.unlink()  # from an earlier run with --reference; it no longer describes these cameras
    rep = result.report
    print(f"registered {len(result.registered)} of {len(images)} views, {rep['num_points']} points, "
          f"mean reprojection error {rep['mean_reprojection_error']:.3f} px, {rep['seconds']:.1f} s")
    if result.dropped:
        print(f"dropped: {', '.join(result.dropped)}")
    check = rep.get("check") or {}
    if check and not check.get("passed", True):
        print(
            f"warning: the model failed the epipolar check (consistency {check.get('consistency', float('nan')):.3f},"
            f" {check.get('points_per_view', 0):.0f} points per view); treat these poses with care",
            file=sys.stderr,
        )
    cam = rep["camera_params"]
    print(f"camera {cam['model']} {cam['width']}×{cam['height']}: {', '.join(f'{x:.4g}' for x in cam['params'])}")

    if ref is not None:
        ref_sel = _match_reference(result.cameras, result.registered, ref, ref_names, args.reference)
        if len(result.registered) < 3:
            print("evaluation needs at least 3 registered views; skipped")
        else:
            _, sim, errors = align_cameras(result.cameras.to(torch.float64), ref_sel)
            errors = {"images": result.registered, "sim3": sim.to_dict(), **errors}
            write_json(Path(args.out) / "evaluation.json", errors)
            print(f"after Sim(3) alignment: rotation error median {errors['median_rotation_deg']:.3f}° (max {errors['max_rotation_deg']:.3f}°), "
                  f"centre error median {errors['median_center_pct']:.3f} % of the camera distance (max {errors['max_center_pct']:.3f} %), "
                  f"focal error median {errors['median_focal_pct']:.2f} %")
    print(f"wrote {args.out}/sparse, cameras.json, report.json{', evaluation.json' if ref is not None and len(result.registered) >= 3 else ''}")
    return 0
