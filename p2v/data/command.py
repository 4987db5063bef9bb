"""``p2v voxelize``: turn meshes into binvox files (e.g. Pix3D's models, your own objects).

Output names: ``<stem>_<R>.binvox`` for each resolution R, beside each mesh by default, or
under ``--out DIR`` keeping the meshes' paths relative to their common folder (so Pix3D's
many ``model.obj`` files do not overwrite each other). Files are written atomically.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def output_paths(meshes: list[Path], resolutions: list[int], out: Path | None) -> dict[Path, list[Path]]:
    """Where each mesh's binvox files go (see the module docstring)."""
    result: dict[Path, list[Path]] = {}
    base = Path(os.path.commonpath([str(m.resolve().parent) for m in meshes])) if out is not None else None
    for m in meshes:
        folder = m.parent if out is None else out / m.resolve().parent.relative_to(base)
        result[m] = [folder / f"{m.stem}_{r}.binvox" for r in resolutions]
    return result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "voxelize",
        help="voxelize meshes (.obj/.ply/.off) into binvox files",
        description="Voxelize meshes into occupancy grids (surface plus filled interior) and write binvox files.",
    )
    p.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files (.obj, .ply, .off, .stl, .glb)")
    p.add_argument("--resolution", "-r", type=int, nargs="+", default=[32], help="one or more grid resolutions (default 32)")
    p.add_argument("--out", "-o", type=Path, default=None, help="output folder (default: beside each mesh)")
    p.add_argument(
        "--placement",
        choices=["fit", "normalize", "unit"],
        default="fit",
        help="fit: cube tightly around the bounding box, as binvox (default); normalize: centre and scale to a bbox diagonal "
        "of 1 on the [-0.5,0.5]^3 grid (ShapeNet v1 style); unit: the [-0.5,0.5]^3 grid in the mesh's own coordinates",
    )
    p.add_argument("--normalize", action="store_true", help="same as --placement normalize")
    p.add_argument("--fill", choices=["holes", "raycast", "none"], default="holes", help="interior filling (default holes)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from p2v.data.binvox import write_binvox
    from p2v.data.voxelize import load_mesh, voxelize
    from p2v.errors import P2VError

    for r in args.resolution:
        if not 1 <= r <= 1024:
            raise P2VError(f"--resolution must be in 1..1024, got {r}")
    meshes = [Path(m) for m in args.meshes]
    for m in meshes:
        if not m.is_file():
            raise P2VError("mesh file not found", m)
    placement = "normalize" if args.normalize else {"fit": "fit", "normalize": "normalize", "unit": None}[args.placement]
    targets = output_paths(meshes, list(args.resolution), args.out)
    for mesh in tqdm(meshes, desc="voxelizing", unit="mesh", disable=len(meshes) < 2):
        verts, faces = load_mesh(mesh)
        for r, out in zip(args.resolution, targets[mesh]):
            occ, grid = voxelize(verts, faces, r, placement, args.fill)
            write_binvox(out, occ, grid)
            print(f"{out}: {r}^3, {occ.mean() * 100:.1f}% occupied, translate {tuple(round(v, 6) for v in grid.translate)} scale {grid.scale:.6g}")
    return 0
