"""Voxelize triangle meshes (.obj, .ply, .off, .stl, .glb) into occupancy grids.

A voxel is occupied when the surface touches it or it lies inside the solid
(docs/conventions.md, "Voxel grid"), like ``binvox`` with interior filling:

* surface: every triangle is sampled on a barycentric lattice finer than a quarter voxel,
  and each sample marks its voxel;
* interior: ``"holes"`` fills the cavities the surface voxels enclose
  (``scipy.ndimage.binary_fill_holes``; leaks nothing on open meshes, fills nothing behind
  a gap either), ``"raycast"`` marks voxel centres that open3d's ``RaycastingScene``
  reports inside (for watertight meshes), ``"none"`` keeps the surface only.

Where the grid sits (the returned :class:`~p2v.grid.GridPlacement` is always in the mesh
file's own coordinates, so it can be written into the binvox header):

* ``"fit"`` (binvox's choice): a cube at the bounding box's minimum corner whose side is
  the box's longest extent;
* ``"normalize"`` (ShapeNet v1 style): the mesh centred at its bounding box centre and scaled
  to a bounding-box diagonal of 1, on the ``[-0.5, 0.5]³`` grid; in the file's coordinates
  that is the cube of side ``diag`` centred on the box centre;
* ``None``: the project grid ``[-0.5, 0.5]³`` in the file's coordinates (ShapeNet models are
  already normalised);
* a ``GridPlacement``: exactly that cube.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np

from p2v.errors import P2VError
from p2v.grid import GridPlacement

MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
Placement = GridPlacement | Literal["fit", "normalize"] | None


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N, 3) float64, faces (F, 3) int64)`` of a mesh file (scenes are merged).

    Raises:
        P2VError: missing, unreadable or corrupt files, files without triangles, or
        non-finite vertices.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise P2VError("mesh file not found", path)
    if path.stat().st_size == 0:
        raise P2VError("mesh file is empty", path)
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise P2VError(f"unsupported mesh format (expected {', '.join(MESH_EXTENSIONS)})", path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for bad files
        raise P2VError(f"cannot read mesh ({type(e).__name__}: {e})", path) from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    verts = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if faces.ndim != 2 or faces.shape[0] == 0 or faces.shape[1] != 3:
        raise P2VError("mesh has no triangles (corrupt or not a mesh file)", path)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.max() >= len(verts) or faces.min() < 0:
        raise P2VError("mesh faces index missing vertices", path)
    if not np.isfinite(verts).all():
        raise P2VError("mesh has NaN or infinite vertex coordinates", path)
    return verts, faces


def resolve_placement(vertices: np.ndarray, resolution: int, placement: Placement) -> GridPlacement:
    """The grid cube, in the mesh's coordinates, for a placement choice (see module docstring)."""
    lo, hi = vertices.min(0), vertices.max(0)
    if isinstance(placement, GridPlacement):
        return placement.with_resolution(resolution)
    if placement is None:
        return GridPlacement(resolution)
    if placement == "fit":
        side = float((hi - lo).max())
        # binvox: translate = bbox min, scale = longest side (a hair more, so the far faces
        # fall inside the last voxel instead of on the cube's outer boundary).
        return GridPlacement(resolution, tuple(float(v) for v in lo), max(side, 1e-9) * (1 + 1e-6))
    if placement == "normalize":
        diag = float(np.linalg.norm(hi - lo))
        centre = (lo + hi) / 2
        return GridPlacement(resolution, tuple(float(v) for v in centre - diag / 2), max(diag, 1e-9))
    raise ValueError(f"placement must be None, 'fit', 'normalize' or a GridPlacement, got {placement!r}")


def surface_voxels(vertices: np.ndarray, faces: np.ndarray, grid: GridPlacement, chunk: int = 2_000_000) -> np.ndarray:
    """Voxels ``[x, y, z]`` touched by the triangles, by dense barycentric sampling."""
    r = grid.resolution
    occ = np.zeros((r, r, r), bool)
    # Work in continuous voxel units: voxel i spans [i, i+1).
    v = (vertices - np.asarray(grid.translate)) * (r / grid.scale)
    tri = v[faces]  # (F, 3, 3)
    edge = np.maximum.reduce([np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1), np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1), np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1)])
    # Lattice steps along each edge finer than 1/4 voxel; triangles far outside the grid skipped.
    n = np.maximum(1, np.ceil(edge * 4)).astype(np.int64)
    inside = (tri.max(1) >= 0).all(1) & (tri.min(1) < r).all(1)
    tri, n = tri[inside], n[inside]
    for steps in np.unique(n):
        sel = tri[n == steps]
        i, j = np.meshgrid(np.arange(steps + 1), np.arange(steps + 1), indexing="ij")
        keep = i + j <= steps
        a = (i[keep] / steps).astype(np.float64)
        b = (j[keep] / steps).astype(np.float64)
        bary = np.stack([1 - a - b, a, b], 1)  # (P, 3)
        per = max(1, chunk // len(bary))
        for k in range(0, len(sel), per):
            pts = np.einsum("pk,fkc->fpc", bary, sel[k : k + per]).reshape(-1, 3)
            idx = np.floor(pts).astype(np.int64)
            ok = ((idx >= 0) & (idx < r)).all(1)
            idx = idx[ok]
            occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return occ


def voxelize(vertices: np.ndarray, faces: np.ndarray, resolution: int, placement: Placement = None, fill: str = "holes") -> tuple[np.ndarray, GridPlacement]:
    """Occupancy ``[x, y, z]`` (bool, ``(R, R, R)``) and its placement for a triangle mesh."""
    if resolution < 1 or resolution > 1024:
        raise P2VError(f"resolution must be in 1..1024, got {resolution}")
    grid = resolve_placement(vertices, resolution, placement)
    occ = surface_voxels(vertices, faces, grid)
    if fill == "holes":
        from scipy.ndimage import binary_fill_holes

        occ = binary_fill_holes(occ)
    elif fill == "raycast":
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        centres = grid.centers().numpy().reshape(-1, 3).astype(np.float32)
        inside = scene.compute_occupancy(o3d.core.Tensor(centres)).numpy().reshape(occ.shape) > 0
        occ = occ | inside
    elif fill != "none":
        raise ValueError(f"fill must be 'holes', 'raycast' or 'none', got {fill!r}")
    return occ, grid


def voxelize_mesh(path: str | os.PathLike, resolution: int, placement: Placement = None, fill: str = "holes") -> tuple[np.ndarray, GridPlacement]:
    """Load a mesh file and voxelize it: ``(occ[x, y, z] bool, GridPlacement)``."""
    verts, faces = load_mesh(path)
    return voxelize(verts, faces, resolution, placement, fill)
