"""Voxel grid placement (docs/conventions.md, "Voxel grid").

A grid of ``resolution`` voxels per side, stored as ``occupancy[x, y, z]``, covers the
axis-aligned cube ``[translate, translate + scale]`` of the object frame. This is exactly
the binvox header's meaning, so a grid read from a ``.binvox`` file keeps its placement.
Voxel ``(i, j, k)`` has its centre at ``translate + (index + 0.5) * scale / resolution``.
The project's own data uses ``translate = (-0.5, -0.5, -0.5)``, ``scale = 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass(frozen=True)
class GridPlacement:
    """Where a voxel grid sits in the object frame."""

    resolution: int = 32
    translate: tuple[float, float, float] = (-0.5, -0.5, -0.5)
    scale: float = 1.0

    @property
    def voxel_size(self) -> float:
        return self.scale / self.resolution

    def with_resolution(self, resolution: int) -> "GridPlacement":
        """The same cube sampled at another resolution."""
        return GridPlacement(resolution, self.translate, self.scale)

    def centers(self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
        """Voxel centres in the object frame, shape ``(R, R, R, 3)`` indexed ``[x, y, z]``."""
        r = self.resolution
        idx = torch.arange(r, dtype=dtype, device=device)
        coord = (idx + 0.5) * (self.scale / r)
        t = torch.tensor(self.translate, dtype=dtype, device=device)
        gx, gy, gz = torch.meshgrid(coord, coord, coord, indexing="ij")
        return torch.stack([gx, gy, gz], dim=-1) + t

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel index (voxel centres at integers) of object-frame points ``(..., 3)``."""
        return (np.asarray(points) - np.asarray(self.translate)) * (self.resolution / self.scale) - 0.5

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        """Object-frame position of continuous voxel indices ``(..., 3)``."""
        return (np.asarray(index) + 0.5) * (self.scale / self.resolution) + np.asarray(self.translate)

    def to_dict(self) -> dict:
        return {"resolution": self.resolution, "translate": list(self.translate), "scale": self.scale}

    @staticmethod
    def from_dict(d: dict) -> "GridPlacement":
        return GridPlacement(int(d["resolution"]), tuple(float(v) for v in d["translate"]), float(d["scale"]))


DEFAULT_GRID = GridPlacement()
