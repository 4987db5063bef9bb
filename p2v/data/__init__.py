"""Data formats and data sets: binvox, the ShapeNet/R2N2 layout, Pix3D, image folders."""

# Exports resolve lazily (PEP 562): `p2v.data.command` is imported by `p2v --help`, and
# importing this package must not pull in torch, OpenCV or trimesh.
import importlib

_EXPORTS = {
    "AugmentParams": "augment",
    "CropBox": "augment",
    "Preprocess": "augment",
    "ViewGeometry": "augment",
    "flip_cameras": "augment",
    "preprocess_views": "augment",
    "read_binvox": "binvox",
    "write_binvox": "binvox",
    "ImageFolderSource": "folder",
    "prepare_views": "folder",
    "read_cameras_json": "folder",
    "list_images": "images",
    "load_image": "images",
    "Pix3DDataset": "pix3d",
    "R2N2Dataset": "r2n2",
    "cameras": "r2n2",
    "collate": "r2n2",
    "dataset_hash": "r2n2",
    "read_metadata": "r2n2",
    "read_renderings_list": "r2n2",
    "read_split": "r2n2",
    "voxelize_mesh": "voxelize",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"p2v.data.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'p2v.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
