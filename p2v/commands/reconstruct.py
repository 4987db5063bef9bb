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
COLMAP; masks needed); ``--poses coherence`` poses them against each other's silhouettes (and
SIFT matches where the texture allows; no category prior; cameras around the object, looking
at it); ``--poses auto`` runs COLMAP, the shape prior and coherence and keeps the cameras that
explain the images best (silhouette coherence and feature agreement, ``pose_check`` in the
report), else the uncalibrated result (``poses`` and ``pose_reason`` in the report).
``--masks DIR`` takes the objects' masks from files (``DIR/<image name>``, else any image
of the same stem, else ``<image name>.png``; any non-zero pixel is object); COLMAP then
extracts features inside them only. Photos are decoded at 1024 pixels on the longer side
(JPEG draft decoding: 48-megapixel photos take a fraction of a second each); COLMAP works on
copies of at most 1600 pixels and its cameras are scaled back to the photos' own size.
"""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct one object from one or more images", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", help="image files or folders of images of ONE object (PNG/JPEG, RGB or RGBA)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--model", help="uncalibrated checkpoint (default: bundled Pix2Vox++/F 32³)")
    p.add_argument("--lsm-model", help="calibrated checkpoint (default: bundled LSM-Ctx-Fusion 32³)")
    p.add_argument("--poses", help="cameras.json | transforms.json | 'colmap' | COLMAP model folder | 'shape' (poses from the uncalibrated "
                   "reconstruction's silhouettes) | 'coherence' (the views' silhouettes against each other, no category prior) | 'auto' "
                   "(COLMAP, shape or coherence, whichever explains the images best; else uncalibrated): use the calibrated route")
    p.add_argument("--mask", choices=["auto", "alpha", "uniform", "grabcut", "none"], default="auto", help="how to separate object and background")
    p.add_argument("--masks", metavar="DIR", help="the objects' own masks: a folder of mask images matched to the images by name "
                   "(DIR/a.png for a.jpg or a.png; any non-zero pixel is object); COLMAP extracts features inside them only")
    p.add_argument("--threshold", type=float, default=0.3, help="occupancy threshold for binvox and mesh")
    p.add_argument("--formats", default="obj,ply,glb", help="mesh formats to write")
    p.add_argument("--chunk", type=int, default=16, help="views per encoder/decoder batch (bounded memory for many views)")
    p.add_argument("--fp32", action="store_true", help="float32 throughout (default: bf16 weights and autocast where the CPU or GPU supports bf16)")
    p.add_argument("--no-preview", action="store_true")
    p.add_argument("--no-report", action="store_true", help="do not write report.html (the interactive, self-contained page)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The command is :func:`p2v.api.reconstruct` and :meth:`~p2v.reconstruct.Reconstruction.save`."""
    from p2v.api import reconstruct
    from p2v.reconstruct import check_formats

    formats = check_formats(args.formats.split(","))
    rec = reconstruct(
        args.images,
        poses=args.poses,
        masks=getattr(args, "masks", None),
        model=args.model,
        lsm_model=args.lsm_model,
        mask_mode=args.mask,
        threshold=args.threshold,
        chunk=args.chunk,
        bf16=not args.fp32,
        workdir=args.out,
    )
    files = rec.save(args.out, formats, preview=not args.no_preview, html=not args.no_report)
    for line in rec.warnings:
        print(f"p2v reconstruct: warning: {line}", file=sys.stderr)
    occupied = int(rec.occupancy().sum())
    print(f"{rec.report['route']} route: {len(rec.images)} image(s) -> {rec.probabilities.shape[0]}³ grid, {occupied} occupied voxels, {rec.report['seconds']:.2f} s")
    sa = rec.report.get("self_assessment") or {}
    if sa.get("mean_agreement") is not None:
        explained = sum(bool(v["explained"]) for v in sa["views"])
        print(f"  self-assessment: silhouette agreement {sa['mean_agreement']:.2f} on average, {explained} of {len(sa['views'])} view(s) explained (threshold {sa['agreement_threshold']:.2f})")
    for f in files:
        print(f"  {f}")
    return 0
