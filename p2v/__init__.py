"""Pix2Vox++: multi-scale context-aware 3D object reconstruction from single and multiple images.

``p2v`` is the uncalibrated route and the core both routes share (data, fusion, metrics,
trainer). ``lsm_fusion`` is the calibrated route; ``calib`` turns pose sources into cameras.
"""

__version__ = "0.1.0"

__all__ = ["Model", "Reconstruction", "build_model", "load_model", "reconstruct"]


def __getattr__(name: str):
    """The API (:mod:`p2v.api`), imported when first used so that ``import p2v`` (and ``p2v --help``) stays light.

    ``p2v.reconstruct`` is the module :mod:`p2v.reconstruct`, which is callable:
    ``p2v.reconstruct(images, poses=…)`` runs :func:`p2v.api.reconstruct`.
    """
    if name == "reconstruct":
        import importlib

        return importlib.import_module("p2v.reconstruct")
    if name in ("load_model", "Model", "Reconstruction"):
        from p2v import api

        return getattr(api, name)
    raise AttributeError(f"module 'p2v' has no attribute {name!r}")


def build_model(*args, **kwargs):
    """Build a Pix2Vox++ model; see :func:`p2v.models.build_model`."""
    from p2v.models import build_model as _build

    return _build(*args, **kwargs)
