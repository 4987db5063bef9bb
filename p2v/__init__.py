"""Pix2Vox++: multi-scale context-aware 3D object reconstruction from single and multiple images.

``p2v`` is the uncalibrated route and the core both routes share (data, fusion, metrics,
trainer). ``lsm_fusion`` is the calibrated route; ``calib`` turns pose sources into cameras.
"""

__version__ = "0.1.0"


def build_model(*args, **kwargs):
    """Build a Pix2Vox++ model; see :func:`p2v.models.build_model`."""
    from p2v.models import build_model as _build

    return _build(*args, **kwargs)
