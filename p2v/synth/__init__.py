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

# Loaded on first use (PEP 562): ``p2v.synth.command`` registers ``p2v render`` for every
# ``p2v`` command, which must not pay for numpy geometry and torch (through p2v.grid).
_EXPORTS = {
    "CATEGORIES": "categories",
    "HELDOUT_CATEGORIES": "categories",
    "OFFICIAL_NAMES": "categories",
    "make_object": "categories",
    "resolve_categories": "categories",
    "resolve_category": "categories",
    "Light": "raycast",
    "random_light": "raycast",
    "render_view": "raycast",
    "ProceduralObject": "shapes",
    "voxelize": "shapes",
    "render_object_views": "views",
    "sample_r2n2_metadata": "views",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'p2v.synth' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"p2v.synth.{module}"), name)
    globals()[name] = value
    return value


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
