"""Pix3D (Sun et al. 2018) as the official Pix2Vox code evaluates on it.

Layout: ``ROOT/pix3d.json`` (a list of annotations with ``img``, ``mask``, ``bbox``
``[x0, y0, x1, y1]`` in stored pixels, ``model``, ``voxel``, ``category``, ``truncated``,
``occluded``, ``img_size``) and the files it names, relative to ROOT.

The evaluation subset is the untruncated, unoccluded images (2,894 chairs, FACTS §1). Each
image is cropped to the square around its bbox (the official ``CenterCrop`` with a box),
with the mask as alpha so the background becomes the uniform test grey, and resized to 224.
Voxels come from, in this order: ``<voxel dir>/<model|voxel stem>_<R>.binvox`` (what
``p2v voxelize`` writes beside a mesh), a ``.binvox`` named by ``voxel``, or the listed
``voxel.mat`` (key ``voxel``, 128³), max-pooled down to R when R divides its size.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import replace
from pathlib import Path, PurePosixPath
from typing import Any, Iterable

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from p2v.data.augment import CropBox, Preprocess, preprocess_views
from p2v.data.binvox import read_binvox
from p2v.data.images import load_image
from p2v.errors import P2VError
from p2v.grid import GridPlacement

# The Pix3D categories that are also R2N2 categories get the ShapeNet synset as taxonomy_id.
PIX3D_TO_SHAPENET = {"chair": "03001627", "sofa": "04256520", "table": "04379243"}


def _rel(root: Path, value: Any, what: str, index: int, ann: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise P2VError(f"annotation {index}: '{what}' must be a relative file path", ann)
    p = PurePosixPath(value.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and ":" in p.parts[0]):
        raise P2VError(f"annotation {index}: '{what}' {value!r} escapes the data root", ann)
    return root.joinpath(*p.parts)


def read_pix3d_voxels(paths: Iterable[Path], resolution: int) -> tuple[np.ndarray, GridPlacement]:
    """The first readable voxel file of ``paths`` at ``resolution``: ``(occ[x, y, z] bool, placement)``."""
    paths = list(paths)
    for p in paths:
        if not p.is_file():
            continue
        if p.suffix.lower() == ".binvox":
            occ, placement = read_binvox(p)
        elif p.suffix.lower() == ".mat":
            import scipy.io

            try:
                mat = scipy.io.loadmat(p)
            except (ValueError, OSError, NotImplementedError) as e:
                raise P2VError(f"cannot read voxel .mat file ({e})", p) from None
            if "voxel" not in mat:
                raise P2VError(f"voxel .mat file has no 'voxel' array (keys: {sorted(k for k in mat if not k.startswith('__'))})", p)
            occ = np.asarray(mat["voxel"]) > 0
            if occ.ndim != 3 or len(set(occ.shape)) != 1:
                raise P2VError(f"voxel array must be cubic, got shape {occ.shape}", p)
            placement = GridPlacement(occ.shape[0])
        else:
            continue
        r = occ.shape[0]
        if r == resolution:
            return occ, placement
        if r > resolution and r % resolution == 0:
            f = r // resolution
            # A coarse voxel is occupied when the solid touches it (docs/conventions.md).
            occ = occ.reshape(resolution, f, resolution, f, resolution, f).any(axis=(1, 3, 5))
            return occ, placement.with_resolution(resolution)
        raise P2VError(f"voxel grid is {r}^3 and cannot be pooled to {resolution}^3 (voxelize the model: p2v voxelize)", p)
    raise P2VError(f"no voxel file found (looked for {', '.join(q.name for q in paths)}; run p2v voxelize on the model)", paths[0].parent if paths else None)


class Pix3DDataset(Dataset):
    """Pix3D images with their voxelized models; one sample per image (V = 1).

    Args:
        root: the Pix3D folder holding ``pix3d.json``.
        categories: Pix3D category names to keep.
        resolution: voxel resolution.
        preprocess: image preprocessing (default: the official test one; its crop is replaced
            by the square around the bbox).
        fill: bbox side over crop side (1.0 as the official code).
        evaluation_subset: keep only untruncated, unoccluded images (the official protocol).
        annotations: the annotation file name inside ``root``.
        strict: raise on annotations whose image, mask or model folder is missing (default:
            skip them with one warning).

    A sample has the keys of :class:`~p2v.data.r2n2.R2N2Dataset` except the cameras (K, R,
    t), plus ``image_id`` (the annotation's ``img``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        categories: Iterable[str] = ("chair",),
        resolution: int = 32,
        preprocess: Preprocess | None = None,
        fill: float = 1.0,
        evaluation_subset: bool = True,
        annotations: str = "pix3d.json",
        strict: bool = False,
    ):
        import json

        self.root = Path(root)
        ann = self.root / annotations
        try:
            data = json.loads(ann.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise P2VError("Pix3D annotations not found", ann) from None
        except json.JSONDecodeError as e:
            raise P2VError(f"not valid JSON (line {e.lineno}: {e.msg})", ann) from None
        if not isinstance(data, list):
            raise P2VError("Pix3D annotations must be a JSON list", ann)
        self.resolution = int(resolution)
        self.preprocess = replace(preprocess or Preprocess(train=False), crop_fraction=None)
        self.fill = float(fill)
        wanted = {c.lower() for c in categories}
        self.items: list[dict[str, Any]] = []
        missing = []
        for i, a in enumerate(data):
            if not isinstance(a, dict):
                raise P2VError(f"annotation {i} is not an object", ann)
            if str(a.get("category", "")).lower() not in wanted:
                continue
            if evaluation_subset and (a.get("truncated", False) or a.get("occluded", False)):
                continue
            bbox = a.get("bbox")
            if (
                not isinstance(bbox, list)
                or len(bbox) != 4
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in bbox)
                or bbox[2] <= bbox[0]
                or bbox[3] <= bbox[1]
            ):
                raise P2VError(f"annotation {i}: 'bbox' must be 4 finite numbers x0 < x1, y0 < y1, got {bbox!r}", ann)
            item = {
                "index": i,
                "img": _rel(self.root, a.get("img"), "img", i, ann),
                "mask": _rel(self.root, a.get("mask"), "mask", i, ann),
                "voxel": _rel(self.root, a.get("voxel"), "voxel", i, ann),
                "bbox": [float(v) for v in bbox],
                "img_size": a.get("img_size"),
                "category": str(a["category"]),
                "image_id": str(a["img"]),
            }
            model = a.get("model")
            item["model_id"] = PurePosixPath(str(model)).parent.name if model else item["voxel"].parent.name
            gone = [k for k in ("img", "mask") if not item[k].is_file()]
            if not item["voxel"].parent.is_dir():
                gone.append("voxel folder")
            if gone:
                missing.append((i, gone))
                continue
            self.items.append(item)
        if missing:
            msg = f"{len(missing)} annotations name missing files, e.g. annotation {missing[0][0]} ({', '.join(missing[0][1])})"
            if strict:
                raise P2VError(msg, ann)
            warnings.warn(f"{ann}: {msg}; skipped", stacklevel=2)
        if not self.items:
            raise P2VError(f"no usable images of categories {sorted(wanted)}", ann)

    def __len__(self) -> int:
        return len(self.items)

    def voxel_candidates(self, index: int) -> list[Path]:
        it = self.items[index]
        v: Path = it["voxel"]
        names = [f"model_{self.resolution}.binvox", f"{v.stem}_{self.resolution}.binvox"]
        out = [v.parent / n for n in dict.fromkeys(names)]
        if v.suffix.lower() == ".binvox":
            out.append(v)
        else:
            out += [v.with_suffix(".binvox"), v]
        return out

    def load_view(self, index: int) -> tuple[np.ndarray, CropBox]:
        """The RGBA view (mask as alpha) ``(H, W, 4)`` and its square crop box."""
        it = self.items[index]
        # Pix3D's boxes refer to the stored pixel grid (its toolkit ignores EXIF orientation).
        rgba = load_image(it["img"], apply_exif=False)
        mask = load_image(it["mask"], apply_exif=False)[..., 0]
        h, w = rgba.shape[:2]
        if mask.shape != (h, w):
            mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
        rgba[..., 3] = np.minimum(rgba[..., 3], mask)
        x0, y0, x1, y1 = it["bbox"]
        size = it["img_size"]
        if isinstance(size, list) and len(size) == 2 and size[0] and (size[0], size[1]) != (w, h):
            sx, sy = w / float(size[0]), h / float(size[1])  # image downscaled on load
            x0, x1, y0, y1 = x0 * sx, x1 * sx, y0 * sy, y1 * sy
        return rgba, CropBox.square_around(x0, y0, x1, y1, self.fill)

    def __getitem__(self, index: int) -> dict[str, Any]:
        it = self.items[index]
        rgba, box = self.load_view(index)
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        images, geometry = preprocess_views(rgba[None], self.preprocess, box=box, rng=rng)
        occ, placement = read_pix3d_voxels(self.voxel_candidates(index), self.resolution)
        cat = it["category"].lower()
        return {
            "images": images,
            "voxels": torch.from_numpy(occ.astype(np.float32)),
            "taxonomy_id": PIX3D_TO_SHAPENET.get(cat, cat),
            "model_id": it["model_id"],
            "image_id": it["image_id"],
            "view_ids": torch.zeros(1, dtype=torch.long),
            "image_size": torch.tensor([geometry.size], dtype=torch.float32),
            "grid_translate": torch.tensor(placement.translate, dtype=torch.float32),
            "grid_scale": torch.tensor(placement.scale, dtype=torch.float32),
        }
