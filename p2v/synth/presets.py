"""Data-set presets of ``p2v render``: ``r2n2`` (the 3D-R2N2 layout) and ``things3d``.

``r2n2`` writes exactly what real users have on disk (FACTS §1), so every loader of the
project reads the procedural set and the real one alike::

    OUT/
      ShapeNetRendering/<synset>/<model>/rendering/00.png … 23.png   137² RGBA, transparent bg
                                               /renderings.txt       file names, one a line
                                               /rendering_metadata.txt  "az el 0 ratio 25" × 24
      ShapeNetRenderingHR/<synset>/<model>/rendering/…               the same views at --hr-size
      ShapeNetVox32/<synset>/<model>/model.binvox                    translate -0.5³, scale 1
      ShapeNetVox128/…                                               (per --voxels)
      split.json                                                     official ShapeNet.json format
      dataset.json                                                   parameters, counts, hash

The cameras are R2N2's (docs/conventions.md): ``calib.cameras.r2n2_camera`` of the metadata
*as written* (numbers rounded like the real files), so reading the file back gives the exact
camera the image was drawn with. Each view is cast once (``raycast.render_with_copy``):
where a high-resolution copy is written and ``--hr-size ≥ (supersample − ½) × size`` (the
default 512 ≥ 3.5 × 137), the scene is cast at ``hr_size²`` with ``K = r2n2_intrinsics(hr_size)``,
which is the copy, and the 137² image is its area resampling (512 / 137 ≈ 3.7 samples per
pixel and axis); otherwise it is cast at ``supersample × size`` (548² by default), box-filtered
down to 137² and, for a smaller copy, area-resampled to ``hr_size``. By docs/conventions.md
(pixel origin at the corner) every one of these is the same camera; alpha is the fractional
coverage.

The voxel grids follow docs/conventions.md ("Voxel grid"): the binvox-like "touch" rule at
32³ (as ShapeNetVox32), the "solid" rule above.

``things3d`` follows the paper's Things3D protocol (§3: 24 views, yaw U[0, 360), pitch 30°,
roll 0, focal 96 mm, 256², random light power and specular, views with more than 12.5 % of
the object occluded dropped) in simple procedural rooms: a textured floor and walls and a
few other procedural objects around the target::

    OUT/
      Things3D/<synset>/<model>/rendering/NN.png    256² RGB (NN = the view's index, gaps = dropped)
                               /masks/NN.png        target's visible coverage (8-bit)
                               /renderings.txt      kept images
                               /cameras.json        [{"image", "K", "R", "t", "width", "height"}]
                               /views.json          yaw, pitch, distance, occlusion, light per view
      ShapeNetVox32/<synset>/<model>/model.binvox   the target in its object frame
      split.json, dataset.json

Scaled camera: Blender's 96 mm lens on its default 32 mm sensor gives ``f = 3 W`` pixels
(horizontal FOV 18.9°). The paper puts the camera 10 units from SUNCG objects of about 2 m;
the procedural objects have diagonal 1, so the camera sits :data:`THINGS3D_DISTANCE` = 5
units from the object's centre, which makes the object fill the frame as in the paper's
samples (about 60 % of the width). The cameras are in the target's object frame, so its
voxels project onto its mask.

Determinism: every object's geometry, texture, views and lights come from random streams
keyed by ``(seed, synset, index)``; workers and shards change nothing in the output.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from p2v.data.binvox import write_binvox
from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.io import atomic_path, write_json, write_text
from p2v.synth.categories import CATEGORIES, KNOWN_CATEGORIES, OFFICIAL_NAMES, TAXONOMY_NAMES, make_object
from p2v.synth.families import VALIDATION_FAMILIES
from p2v.synth.profiling import phase
from p2v.synth.raycast import Light, box_downsample, random_light, render_linear, render_with_copy, to_rgba8
from p2v.synth.shapes import Box, ProceduralObject, rotation, voxelize
from p2v.synth.textures import random_texture
from p2v.synth.views import format_metadata_line, parse_metadata_line, sample_r2n2_metadata

PRESETS = ("r2n2", "things3d")
GENERATOR_VERSION = 2  # 2: "solid" voxels above 32³, 137² views from the 512² render, OpenCV PNG encoder
SPLIT_FRACTIONS = (0.7, 0.1, 0.2)  # train, val, test, by object
THINGS3D_DISTANCE = 5.0
THINGS3D_FOCAL_MM = 96.0
THINGS3D_SENSOR_MM = 32.0
THINGS3D_PITCH_DEG = 30.0
THINGS3D_MAX_OCCLUSION = 0.125
PNG_COMPRESSION, PNG_STRATEGY, PNG_FILTER = 1, "RLE", "SUB"  # see png_bytes


@dataclass(frozen=True)
class RenderConfig:
    """What ``p2v render`` produces (everything that changes the output)."""

    preset: str = "r2n2"
    synsets: tuple[str, ...] = tuple(s for s, _ in CATEGORIES)
    objects_per_category: int = 10
    views: int = 24
    size: int = 137
    hr_size: int = 512
    voxels: tuple[int, ...] = (32,)
    seed: int = 0
    supersample: int = 4
    hr_splits: tuple[str, ...] = ("train", "val", "test")  # which objects get the high-resolution copy
    detail: tuple[float, float] | None = None  # (contrast, cycles/unit) of the fine texture layer; None = random per part

    def params_hash(self) -> str:
        """SHA-256 (first 16 hex) of the parameters and the generator version."""
        blob = json.dumps({"version": GENERATOR_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ObjectTask:
    """One object of the data set: its place in the full list and its identity."""

    global_index: int
    synset: str
    index: int
    model_id: str
    seed: int


def _key(*parts) -> bytes:
    return hashlib.sha256(("p2v-synth:" + ":".join(str(p) for p in parts)).encode()).digest()


def model_id(seed: int, synset: str, index: int) -> str:
    """Deterministic 32-hex model id (the shape of ShapeNet's ids)."""
    return _key("model", seed, synset, index)[:16].hex()


def object_seed(seed: int, synset: str, index: int) -> int:
    return int.from_bytes(_key("object", seed, synset, index)[:8], "little") & 0x7FFF_FFFF_FFFF_FFFF


def object_tasks(config: RenderConfig) -> list[ObjectTask]:
    """The full object list (all shards), categories in the official order (the held-out ones after the 13, the shape families last)."""
    tasks = []
    order = [s for s, _ in KNOWN_CATEGORIES if s in config.synsets]
    for synset in order:
        for i in range(config.objects_per_category):
            tasks.append(ObjectTask(len(tasks), synset, i, model_id(config.seed, synset, i), object_seed(config.seed, synset, i)))
    return tasks


def shard_tasks(tasks: list[ObjectTask], shard: tuple[int, int]) -> list[ObjectTask]:
    """Objects of shard ``k/N`` (1-based): global index ``% N == k - 1``."""
    k, n = shard
    return [t for t in tasks if t.global_index % n == k - 1]


def split_json(config: RenderConfig, tasks: list[ObjectTask]) -> list[dict]:
    """The official split format: per category train/val/test model ids (70/10/20 by object;
    a validation-only family, :data:`p2v.synth.families.VALIDATION_FAMILIES`, all in val).

    No ``baseline`` key: the official ShapeNet.json has ``1-view`` … ``5-view`` numbers there,
    and the official test loop prints ``baseline['%d-view' % n]`` whenever the key exists
    (an empty dict would raise KeyError there).
    """
    out = []
    for synset in dict.fromkeys(t.synset for t in tasks):
        ids = [t.model_id for t in tasks if t.synset == synset]
        n = len(ids)
        n_val = n if synset in VALIDATION_SYNSETS else int(round(SPLIT_FRACTIONS[1] * n))
        n_test = n - n_val if synset in VALIDATION_SYNSETS else int(round(SPLIT_FRACTIONS[2] * n))
        n_train = n - n_val - n_test
        perm = np.random.default_rng(np.frombuffer(_key("split", config.seed, synset)[:16], np.uint32).tolist()).permutation(n)
        chosen = [ids[i] for i in perm]
        out.append(
            {
                "taxonomy_id": synset,
                "taxonomy_name": OFFICIAL_NAMES.get(synset, TAXONOMY_NAMES[synset]),
                "train": sorted(chosen[:n_train]),
                "val": sorted(chosen[n_train : n_train + n_val]),
                "test": sorted(chosen[n_train + n_val :]),
            }
        )
    return out


VALIDATION_SYNSETS = frozenset(s for s, _ in VALIDATION_FAMILIES)


@functools.lru_cache(maxsize=8)
def split_of(config: RenderConfig) -> dict[str, str]:
    """model id → "train" | "val" | "test" for the whole data set."""
    return {m: name for entry in split_json(config, object_tasks(config)) for name in ("train", "val", "test") for m in entry[name]}


def dataset_json(config: RenderConfig, tasks: list[ObjectTask]) -> dict:
    counts = {s: sum(t.synset == s for t in tasks) for s in dict.fromkeys(t.synset for t in tasks)}
    return {
        "preset": config.preset,
        "seed": config.seed,
        "generator_version": GENERATOR_VERSION,
        "params_hash": config.params_hash(),
        "parameters": asdict(config),
        "counts": counts,
        "total_objects": len(tasks),
        "views_per_object": config.views,
        "image_size": config.size,
        "hr_size": config.hr_size if config.preset == "r2n2" else 0,
        "voxel_resolutions": list(config.voxels),
        "layout": "R2N2 (see p2v/synth/presets.py)" if config.preset == "r2n2" else "Things3D (see p2v/synth/presets.py)",
    }


def write_index(out: Path, config: RenderConfig, tasks: list[ObjectTask]) -> None:
    """``split.json`` and ``dataset.json``, from the full object list (identical in every shard)."""
    write_json(out / "split.json", split_json(config, tasks))
    write_json(out / "dataset.json", dataset_json(config, tasks))


def png_bytes(img: np.ndarray, bgra: bool = False) -> bytes:
    """PNG of a ``uint8`` image: grey ``(H, W)``, RGB(A) ``(H, W, 3|4)`` (or BGR(A) with ``bgra=True``).

    libpng through OpenCV with one fixed filter (SUB) and run-length deflate: about 2× faster
    than adaptive filtering with zlib level 1 and ~8 % smaller on these renders (mostly
    transparent background). Deterministic for a given library version.
    """
    import cv2

    with phase("png encoding"):
        if img.ndim == 3 and not bgra:
            img = img[..., [2, 1, 0, 3]] if img.shape[2] == 4 else img[..., ::-1]
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION, cv2.IMWRITE_PNG_STRATEGY, getattr(cv2, f"IMWRITE_PNG_STRATEGY_{PNG_STRATEGY}"), cv2.IMWRITE_PNG_FILTER, getattr(cv2, f"IMWRITE_PNG_FILTER_{PNG_FILTER}")]
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), params)
        if not ok:
            raise P2VError("PNG encoding failed")
        return buf.tobytes()


def write_png(path: Path, img: np.ndarray, bgra: bool = False) -> int:
    """Write a PNG atomically (temporary file + rename; no fsync per image, which costs more
    than rendering it, so a crash can lose the last images but never leaves a partial one)."""
    data = png_bytes(img, bgra)
    with phase("file writes"):
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    return len(data)


def write_voxels(out: Path, task: ObjectTask, obj: ProceduralObject, resolutions: tuple[int, ...]) -> int:
    n = 0
    for r in resolutions:
        placement = GridPlacement(r, (-0.5, -0.5, -0.5), 1.0)
        path = out / f"ShapeNetVox{r}" / task.synset / task.model_id / "model.binvox"
        with phase("voxelization"):
            occ = voxelize(obj, placement)
        with phase("file writes"):
            write_binvox(path, occ, placement)
            n += path.stat().st_size
    return n


# --------------------------------------------------------------------------- r2n2


def render_r2n2_object(out: Path, config: RenderConfig, task: ObjectTask) -> dict:
    """Render, voxelize and write one object in the R2N2 layout; returns counts."""
    from calib.cameras import r2n2_camera

    with phase("mesh generation"):
        obj = make_object(task.synset, task.seed)
    if config.detail is not None:  # stronger fine texture: what few-view COLMAP needs (calib benchmark)
        for tex in obj.textures:
            tex.detail, tex.detail_frequency = config.detail
    rng = np.random.default_rng(np.frombuffer(_key("views", config.seed, task.synset, task.index)[:16], np.uint32).tolist())
    lines = [format_metadata_line(r) for r in sample_r2n2_metadata(rng, config.views)]
    meta = np.stack([parse_metadata_line(l) for l in lines])  # the cameras are those of the file
    names = [f"{v:02d}.png" for v in range(config.views)]
    base = out / "ShapeNetRendering" / task.synset / task.model_id / "rendering"
    hr_base = out / "ShapeNetRenderingHR" / task.synset / task.model_id / "rendering"
    size, hr, s = config.size, config.hr_size, config.supersample
    if split_of(config)[task.model_id] not in config.hr_splits:
        hr = 0
    nbytes = 0
    for v in range(config.views):
        az, el, ip, ratio, _ = meta[v]
        K, R, t = r2n2_camera(az, el, ip, ratio, size)
        light = random_light(rng, R)
        K_hr = r2n2_camera(az, el, ip, ratio, hr)[0] if hr else None
        img, img_hr = render_with_copy(obj, K, R, t, size, light, s, hr, K_hr, order="bgra")
        nbytes += write_png(base / names[v], img, bgra=True)
        if hr:
            nbytes += write_png(hr_base / names[v], img_hr, bgra=True)
    listing = "".join(n + "\n" for n in names)
    metadata = "".join(l + "\n" for l in lines)
    with phase("file writes"):
        for b in [base] + ([hr_base] if hr else []):
            write_text(b / "renderings.txt", listing)
            write_text(b / "rendering_metadata.txt", metadata)
    nbytes += write_voxels(out, task, obj, config.voxels)
    return {"views": config.views, "bytes": nbytes}


# --------------------------------------------------------------------------- things3d


def things3d_intrinsics(size: int) -> np.ndarray:
    f = THINGS3D_FOCAL_MM / THINGS3D_SENSOR_MM * size
    return np.array([[f, 0.0, size / 2.0], [0.0, f, size / 2.0], [0.0, 0.0, 1.0]])


def things3d_camera(yaw_deg: float, size: int, pitch_deg: float = THINGS3D_PITCH_DEG, distance: float = THINGS3D_DISTANCE):
    """``(K, R, t)``: camera on a sphere around the object's centre, looking at it, no roll."""
    from calib.cameras import look_at

    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    C = distance * np.array([math.cos(pitch) * math.cos(yaw), math.sin(pitch), math.cos(pitch) * math.sin(yaw)])
    R, t = look_at(C)
    return things3d_intrinsics(size), R, t


def build_room(target: ProceduralObject, rng: np.random.Generator) -> ProceduralObject:
    """Target + clutter + floor and walls as one object (target's parts first, unnormalised)."""
    floor_y = float(target.bounds[0, 1])
    parts = list(target.parts)
    textures = list(target.textures)
    # Clutter: 2–4 other procedural objects on the floor around the target, clear of it
    # (of the 13 categories only: the held-out ones stay out of every default data set).
    for _ in range(int(rng.integers(2, 5))):
        synset = CATEGORIES[int(rng.integers(len(CATEGORIES)))][0]
        other = make_object(synset, int(rng.integers(2**31)))
        scale = float(rng.uniform(0.6, 1.0))
        yaw = float(rng.uniform(0, 2 * math.pi))
        radius = float(rng.uniform(0.5 + 0.5 * scale + 0.15, 2.6))
        ang = float(rng.uniform(0, 2 * math.pi))
        Ry = rotation("y", yaw)
        lift = floor_y - other.bounds[0, 1] * scale
        pos = np.array([radius * math.cos(ang), lift, radius * math.sin(ang)])
        for p, tex in zip(other.parts, other.textures):
            q = p.transformed(np.zeros(3), scale)
            q.center = Ry @ q.center + pos
            q.R = Ry @ q.R
            parts.append(q)
            textures.append(tex)
    # Room: floor slab and four walls 7 units from the centre (the camera is 4.3 away).
    half, height = 7.0, 4.0
    floor_tex, wall_tex = random_texture(rng), random_texture(rng)
    for tex in (floor_tex, wall_tex):  # room-sized surfaces: a coarser pattern than on objects
        tex.frequency *= 0.35
        tex.detail_frequency *= 0.5
    parts.append(Box([0.0, floor_y - 0.05, 0.0], np.eye(3), [half, 0.05, half]))
    textures.append(floor_tex)
    for ax, sgn in ((0, 1), (0, -1), (2, 1), (2, -1)):
        c = np.array([0.0, floor_y + height / 2, 0.0])
        c[ax] = sgn * (half + 0.05)
        h = np.array([half, height / 2, half])
        h[ax] = 0.05
        parts.append(Box(c, np.eye(3), h))
        textures.append(wall_tex)
    return ProceduralObject(target.category, target.seed, parts, textures, normalize=False)


def render_things3d_object(out: Path, config: RenderConfig, task: ObjectTask) -> dict:
    """Render one target in a procedural room (Things3D protocol); returns counts."""
    target = make_object(task.synset, task.seed)
    rng = np.random.default_rng(np.frombuffer(_key("things3d", config.seed, task.synset, task.index)[:16], np.uint32).tolist())
    room = build_room(target, rng)
    n_target = len(target.parts)
    size, s = config.size, max(1, config.supersample // 2)  # 2× is plenty for a full-frame scene
    base = out / "Things3D" / task.synset / task.model_id
    cams, views, kept = [], [], []
    nbytes = 0
    for v in range(config.views):
        yaw = float(rng.uniform(0.0, 360.0))
        K, R, t = things3d_camera(yaw, size)
        power = float(rng.uniform(500.0, 2000.0))
        spec = float(rng.uniform(0.75, 3.0))
        # The light tracks the object from a random direction on the camera's side.
        light = random_light(rng, R)
        light = Light(light.direction, intensity=0.6 + 0.6 * (power - 500.0) / 1500.0, ambient=light.ambient, specular=0.1 * spec, shininess=light.shininess)
        Ks = K.copy()
        Ks[:2] *= s
        full, _, ids = render_linear(room, Ks, R, t, size * s, size * s, light, window=(0, 0, size * s, size * s), buffers=True)
        alone = _target_coverage(target, Ks, R, t, size * s)
        visible = (ids >= 0) & (ids < n_target)
        occlusion = 1.0 - visible.sum() / max(int(alone.sum()), 1)
        if alone.sum() == 0 or occlusion > THINGS3D_MAX_OCCLUSION:
            continue
        rgb = to_rgba8(box_downsample(full, s) if s > 1 else full)[..., :3]
        mask = box_downsample(visible.astype(np.float32), s) if s > 1 else visible.astype(np.float32)
        name = f"{v:02d}.png"
        nbytes += write_png(base / "rendering" / name, np.ascontiguousarray(rgb))
        nbytes += write_png(base / "masks" / name, np.clip(np.rint(mask * 255), 0, 255).astype(np.uint8))
        kept.append(name)
        cams.append({"image": f"rendering/{name}", "K": K.tolist(), "R": R.tolist(), "t": t.tolist(), "width": size, "height": size})
        views.append({"image": f"rendering/{name}", "mask": f"masks/{name}", "yaw": yaw, "pitch": THINGS3D_PITCH_DEG, "roll": 0.0, "distance": THINGS3D_DISTANCE, "occlusion": float(occlusion), "light_power": power, "light_specular": spec})
    write_json(base / "cameras.json", cams)
    write_json(base / "views.json", views)
    write_text(base / "renderings.txt", "".join(n + "\n" for n in kept))
    nbytes += write_voxels(out, task, target, config.voxels)
    return {"views": len(kept), "bytes": nbytes, "dropped": config.views - len(kept)}


def _target_coverage(target: ProceduralObject, K, R, t, size: int) -> np.ndarray:
    """Pixels (at the render's resolution) the target covers with nothing in front of it."""
    from p2v.synth.raycast import camera_rays, cast

    rays = camera_rays(K, R, t, size, size).reshape(-1, 6)
    return np.isfinite(cast(target.raycasting_scene(), rays)["t_hit"]).reshape(size, size)


RENDERERS = {"r2n2": render_r2n2_object, "things3d": render_things3d_object}
