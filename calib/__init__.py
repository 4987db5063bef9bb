"""Where poses come from: one camera type (:class:`Cameras`) and every source converted into it."""

from calib.cameras import Cameras, look_at, project_points, r2n2_camera, r2n2_intrinsics

__all__ = ["Cameras", "look_at", "project_points", "r2n2_camera", "r2n2_intrinsics"]
