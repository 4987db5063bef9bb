"""Procedural ShapeNet-style benchmark: 13 parametric categories (and 5 held out), textured, ray-cast renders.

Public API:

* :data:`CATEGORIES` — ``(synset_id, name)`` of the 13 R2N2 categories, official order.
* :data:`HELDOUT_CATEGORIES` — 5 other ShapeNetCore categories (bathtub, bed, bottle, guitar,
  mug), in no default data set: for measuring transfer to categories a model never saw.
* :func:`make_object(category, seed)` → :class:`ProceduralObject` (mesh + SDF + solid texture).
* :func:`voxelize(obj, placement)` → occupancy ``[x, y, z]`` bool.
* :func:`render_view(obj, K, R, t, width, height, light)` → ``(H, W, 4) uint8`` RGBA.
* :func:`render_object_views(category, seed, n_views, size, rng)` → images, cameras, object.

The data-set presets (``r2n2``, ``things3d``) live in :mod:`p2v.synth.presets`, the
``p2v render`` command in :mod:`p2v.synth.command`.
"""

from p2v.synth.categories import CATEGORIES, HELDOUT_CATEGORIES, OFFICIAL_NAMES, make_object, resolve_categories, resolve_category
from p2v.synth.raycast import Light, random_light, render_view
from p2v.synth.shapes import ProceduralObject, voxelize
from p2v.synth.views import render_object_views, sample_r2n2_metadata

__all__ = [
    "CATEGORIES",
    "HELDOUT_CATEGORIES",
    "OFFICIAL_NAMES",
    "Light",
    "ProceduralObject",
    "make_object",
    "random_light",
    "render_object_views",
    "render_view",
    "resolve_categories",
    "resolve_category",
    "sample_r2n2_metadata",
    "voxelize",
]
