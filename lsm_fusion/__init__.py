"""The calibrated route: LSM-style unprojection of image features into a voxel grid and
fusion of the views (LSM's GRU, average, or Pix2Vox++'s multi-scale context-aware fusion)."""

from lsm_fusion.model import LSMConfig, LSMFusionNet, LSMOutput, build_lsm, count_parameters
from lsm_fusion.unproject import grid_centers, unproject_features

__all__ = ["LSMConfig", "LSMFusionNet", "LSMOutput", "build_lsm", "count_parameters", "grid_centers", "unproject_features"]
