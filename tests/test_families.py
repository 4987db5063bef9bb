"""The shape families of p2v.synth.families: ids and keywords, valid connected objects, the
geometry each family promises (concavity, through holes), the kept-out texture kinds, a tiny
render, and a default data set left untouched.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from scipy.spatial import ConvexHull

from p2v.data.binvox import read_binvox
from p2v.grid import GridPlacement
from p2v.synth import make_object, resolve_categories, resolve_category, voxelize
from p2v.synth.categories import ALL_CATEGORIES, CATEGORIES, KNOWN_CATEGORIES, SYNSET_NAMES, TAXONOMY_NAMES
from p2v.synth.command import build_config
from p2v.synth.families import FAMILIES, FAMILY_GENERATORS, GEOMETRY_FAMILIES, OOD_FAMILIES, VALIDATION_FAMILIES
from p2v.synth.presets import RenderConfig, object_tasks, split_json
from p2v.synth.textures import KINDS, OOD_KINDS, random_texture

GEOMETRY = {"90000001": "geo-compose", "90000002": "geo-thin", "90000003": "geo-concave", "90000004": "geo-holes", "90000005": "geo-blobs"}
OOD = {"90000101": "ood-knots"}
VALIDATION = {"90000201": "val-clusters"}
SEEDS = (0, 1, 2, 3, 4, 5)
GRID = GridPlacement(32, (-0.5, -0.5, -0.5), 1.0)


def _args(**kw) -> argparse.Namespace:
    base = {"preset": "r2n2", "categories": "all", "objects_per_category": 1, "views": 24, "size": None, "hr_size": 512, "voxels": "32"}
    return argparse.Namespace(**{**base, "seed": 0, "supersample": 4, **kw})


def euler_characteristic(occ: np.ndarray) -> int:
    """χ = V − E + F − C of the union of the occupied closed unit cubes (1 − holes + cavities for one piece)."""
    o = np.pad(np.asarray(occ, bool), 1)
    n_cubes = int(o.sum())

    def shifted(offsets) -> np.ndarray:  # OR over the voxels around each lattice cell of the kind
        out = np.zeros([s - 1 if d is not None else s for s, d in zip(o.shape, offsets[0], strict=True)], bool)
        for off in offsets:
            out |= o[tuple(slice(None) if d is None else slice(d, o.shape[a] - 1 + d) for a, d in enumerate(off))]
        return out

    corners = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    n_vertices = int(shifted(corners).sum())
    n_edges = n_faces = 0
    for ax in range(3):
        edge = [tuple(None if a == ax else c[a] for a in range(3)) for c in corners if c[ax] == 0]
        face = [tuple(None if a != ax else c[a] for a in range(3)) for c in corners if c[(ax + 1) % 3] == 0 and c[(ax + 2) % 3] == 0]
        n_edges += int(shifted(edge).sum())
        n_faces += int(shifted(face).sum())
    return n_vertices - n_edges + n_faces - n_cubes


def hull_fill(occ: np.ndarray) -> float:
    """Occupied voxels over the volume of the convex hull of their cubes (1 for a box, about 0.9 for a ball)."""
    idx = np.argwhere(occ)
    corners = (idx[:, None, :] + np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])[None]).reshape(-1, 3)
    return float(occ.sum() / ConvexHull(corners).volume)


def test_euler_characteristic_and_hull_fill_of_known_shapes():
    cube = np.zeros((10, 10, 10), bool)
    cube[2:7, 2:7, 2:7] = True
    ring = cube.copy()
    ring[3:6, 2:7, 3:6] = False  # a square tunnel through the cube
    shell = cube.copy()
    shell[3:6, 3:6, 3:6] = False  # a closed cavity
    two_holes = np.zeros((12, 12, 4), bool)
    two_holes[1:10, 1:6, 1:3] = True
    two_holes[3:4, 3:4, :] = two_holes[6:7, 3:4, :] = False
    assert [euler_characteristic(x) for x in (cube, ring, shell, two_holes)] == [1, 0, 2, -1]
    assert hull_fill(cube) == pytest.approx(1.0)
    assert hull_fill(ring) == pytest.approx(1 - 45 / 125)  # the tunnel is 3 × 5 × 3
    ell = np.zeros((9, 9, 9), bool)
    ell[1:8, 1:3, 1:8] = ell[1:3, 1:8, 1:8] = True  # an L extruded along z
    assert hull_fill(ell) < 0.8


# --------------------------------------------------------------------------- ids, names, keywords


def test_family_ids_names_and_keywords():
    assert dict(GEOMETRY_FAMILIES) == GEOMETRY and dict(OOD_FAMILIES) == OOD and dict(VALIDATION_FAMILIES) == VALIDATION
    assert FAMILIES == GEOMETRY_FAMILIES + OOD_FAMILIES + VALIDATION_FAMILIES
    assert set(FAMILY_GENERATORS) == set(GEOMETRY) | set(OOD) | set(VALIDATION)
    for sid, _ in FAMILIES:
        assert len(sid) == 8 and sid.isdigit() and not sid.startswith("0")  # ShapeNet's synsets all start with 0
    # The ShapeNet lists are untouched; the families live beside them.
    assert not {s for s, _ in FAMILIES} & set(SYNSET_NAMES)
    assert KNOWN_CATEGORIES == ALL_CATEGORIES + FAMILIES and TAXONOMY_NAMES == dict(KNOWN_CATEGORIES)
    assert resolve_categories("geometry") == tuple(GEOMETRY)
    assert resolve_categories(" OOD ") == tuple(OOD)
    assert resolve_categories("validation") == tuple(VALIDATION)
    assert resolve_categories("all,geometry") == tuple(s for s, _ in CATEGORIES) + tuple(GEOMETRY)
    assert resolve_category("geo-holes") == resolve_category("90000004") == "90000004"
    assert build_config(_args(categories="all,geometry")).synsets == tuple(s for s, _ in CATEGORIES) + tuple(GEOMETRY)
    # Data sets order the families after the categories, whatever the order given.
    tasks = object_tasks(RenderConfig(synsets=("90000101", "90000002", "03797390", "03001627"), objects_per_category=1))
    assert [t.synset for t in tasks] == ["03001627", "03797390", "90000002", "90000101"]
    config = RenderConfig(synsets=tuple(GEOMETRY), objects_per_category=10)
    entries = split_json(config, object_tasks(config))
    assert [(e["taxonomy_id"], e["taxonomy_name"]) for e in entries] == list(GEOMETRY.items())
    assert all((len(e["train"]), len(e["val"]), len(e["test"])) == (7, 1, 2) for e in entries)


# --------------------------------------------------------------------------- the objects


@pytest.fixture(scope="module")
def family_objects() -> dict[str, list]:
    """Objects of every family for :data:`SEEDS`."""
    return {sid: [make_object(sid, seed) for seed in SEEDS] for sid in list(GEOMETRY) + list(OOD) + list(VALIDATION)}


@pytest.fixture(scope="module")
def family_voxels(family_objects) -> dict[str, list[np.ndarray]]:
    """Their occupancy at 32³ (the data sets' rule)."""
    return {sid: [voxelize(obj, GRID) for obj in objs] for sid, objs in family_objects.items()}


@pytest.mark.parametrize("synset", list(GEOMETRY) + list(OOD) + list(VALIDATION))
def test_family_objects_are_normalised_connected_and_vary(synset, family_objects, family_voxels):
    extents = []
    for seed, obj, occ in zip(SEEDS, family_objects[synset], family_voxels[synset], strict=True):
        assert obj.category == synset
        assert np.isfinite(obj.vertices).all() and len(obj.triangles) > 0
        lo, hi = obj.bounds
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-6)
        assert all(p.thickness > 0 for p in obj.parts)
        assert occ.sum() >= 40, (seed, int(occ.sum()))  # not a speck
        _, n = ndimage.label(occ, structure=np.ones((3, 3, 3)))
        assert n == 1, f"seed {seed}: {n} pieces at 32³"
        extents.append(hi - lo)
    assert np.ptp(np.array(extents), axis=0).max() > 0.05  # seeds give different shapes
    a, b = make_object(synset, 7), make_object(synset, 7)
    assert np.array_equal(a.vertices, b.vertices)  # deterministic


def test_validation_family_has_gaps_its_silhouettes_hide(family_voxels):
    """Spikes and overhangs: the shapes fill little of their convex hull."""
    fills = [hull_fill(occ) for occ in family_voxels["90000201"]]
    assert np.median(fills) < 0.6, fills


def test_concave_family_is_concave(family_voxels):
    fills = [hull_fill(occ) for occ in family_voxels["90000003"]]
    assert max(fills) < 0.7, fills  # a box, a cylinder or a ball would be ≥ 0.85
    blobs = [hull_fill(occ) for occ in family_voxels["90000005"]]
    assert np.mean(blobs) > np.mean(fills) + 0.2


def test_holes_family_has_through_holes(family_voxels):
    for seed, occ in zip(SEEDS, family_voxels["90000004"], strict=True):
        filled = ndimage.binary_fill_holes(occ)
        assert euler_characteristic(filled) <= 0, seed  # one piece, no cavities: χ = 1 − holes
    # Solid blobs have none.
    assert all(euler_characteristic(ndimage.binary_fill_holes(occ)) == 1 for occ in family_voxels["90000005"][:3])


def test_cached_meshes_equal_the_primitives_own():
    from p2v.synth.families import _FastCapsule, _FastEllipsoid
    from p2v.synth.shapes import Capsule, Ellipsoid

    rng = np.random.default_rng(0)
    for _ in range(20):
        h, r, radii = rng.uniform(1e-3, 1.0), rng.uniform(1e-3, 0.3), rng.uniform(0.01, 0.5, 3)
        for slow, fast in ((Capsule(np.zeros(3), np.eye(3), h, r), _FastCapsule(np.zeros(3), np.eye(3), h, r)), (Ellipsoid(np.zeros(3), np.eye(3), radii), _FastEllipsoid(np.zeros(3), np.eye(3), radii))):
            (v0, f0), (v1, f1) = slow.local_mesh(), fast.local_mesh()
            assert np.array_equal(v0, v1) and np.array_equal(f0, f1)


# --------------------------------------------------------------------------- textures


def test_kept_out_texture_kinds_only_on_the_ood_family(family_objects):
    assert not set(OOD_KINDS) & set(KINDS)
    rng = np.random.default_rng(0)
    assert {random_texture(rng).kind for _ in range(300)} == set(KINDS)  # what the categories draw
    seen_train = {t.kind for sid in list(GEOMETRY) + list(VALIDATION) for obj in family_objects[sid] for t in obj.texture_list}
    seen_train |= {t.kind for sid in ("03001627", "02808440") for t in make_object(sid, 0).texture_list}
    assert seen_train <= set(KINDS) and len(seen_train) >= 5
    seen_ood = {t.kind for obj in family_objects["90000101"] for t in obj.texture_list}
    assert seen_ood == set(OOD_KINDS)


def test_ood_texture_kinds_evaluate():
    from p2v.synth.textures import random_ood_texture

    rng = np.random.default_rng(3)
    pts = np.random.default_rng(4).uniform(-0.5, 0.5, (2000, 3))
    for _ in range(4):
        tex = random_ood_texture(rng)
        col = tex(pts)
        assert col.shape == (2000, 3) and col.min() >= 0 and col.max() <= 1
        assert col.std(axis=0).max() > 0.05  # a pattern, not a flat colour


def test_training_families_have_plain_and_textured_parts(family_objects):
    kinds = [(t.kind, len(t.palette), t.detail) for sid in GEOMETRY for obj in family_objects[sid] for t in obj.texture_list]
    plain = sum(1 for k, n, d in kinds if n == 1 and d < 0.1)
    assert 0.05 * len(kinds) < plain < 0.4 * len(kinds)


# --------------------------------------------------------------------------- the default set is unchanged


def test_default_objects_and_textures_unchanged():
    """Values of the code before the families existed: categories draw exactly as before."""
    expected = {
        ("chair", 0): (17, [("dots", 22.154609), ("dots", 12.783456), ("dots", 16.431495), ("noise", 7.995466), ("marble", 6.080395)], 1827.477),
        ("airplane", 3): (14, [("noise", 10.230167), ("checker", 19.201561), ("noise", 13.651822), ("stripes", 9.580453)], 2234.104),
        ("mug", 1): (5, [("noise", 8.57817), ("marble", 6.394964), ("cells", 18.155265)], 789.599),
    }
    for (cat, seed), (n_parts, textures, vsum) in expected.items():
        obj = make_object(cat, seed)
        assert len(obj.parts) == n_parts
        assert [(t.kind, round(t.frequency, 6)) for t in obj.texture_list] == textures
        assert float(np.abs(obj.vertices).astype(np.float64).sum()) == pytest.approx(vsum, abs=2e-3)
    rng = np.random.default_rng(5)
    assert [(t.kind, round(t.frequency, 6)) for t in (random_texture(rng) for _ in range(4))] == [
        ("dots", 15.493665),
        ("checker", 11.899312),
        ("marble", 4.200677),
        ("checker", 19.900121),
    ]
    assert RenderConfig().synsets == tuple(s for s, _ in CATEGORIES) == build_config(_args()).synsets


# --------------------------------------------------------------------------- rendering


def test_tiny_geometry_render_writes_the_r2n2_layout(tmp_path):
    from p2v.cli import main

    out = tmp_path / "geo"
    assert main(["render", "--categories", "geometry", "--objects-per-category", "2", "--views", "2", "--hr-size", "0", "--workers", "1", "--supersample", "1", "--out", str(out)]) == 0
    entries = {e["taxonomy_id"]: e for e in json.loads((out / "split.json").read_text())}
    assert set(entries) == set(GEOMETRY)
    for sid, name in GEOMETRY.items():
        assert entries[sid]["taxonomy_name"] == name
        models = entries[sid]["train"] + entries[sid]["val"] + entries[sid]["test"]
        assert len(models) == 2
        for m in models:
            rend = out / "ShapeNetRendering" / sid / m / "rendering"
            assert (rend / "renderings.txt").read_text().split() == ["00.png", "01.png"]
            assert len((rend / "rendering_metadata.txt").read_text().strip().splitlines()) == 2
            img = np.asarray(Image.open(rend / "00.png"))
            assert img.shape == (137, 137, 4) and 50 < (img[..., 3] > 0).sum() < 137 * 137
            occ, _ = read_binvox(out / "ShapeNetVox32" / sid / m / "model.binvox")
            assert occ.shape == (32, 32, 32) and occ.sum() > 0
    assert not (out / "ShapeNetRenderingHR").exists()


def test_validation_family_goes_to_the_val_split_only():
    cfg = RenderConfig(synsets=("02933112", "90000201"), objects_per_category=10, views=2, hr_size=0)
    split = {e["taxonomy_id"]: e for e in split_json(cfg, object_tasks(cfg))}
    assert (len(split["90000201"]["train"]), len(split["90000201"]["val"]), len(split["90000201"]["test"])) == (0, 10, 0)
    assert (len(split["02933112"]["train"]), len(split["02933112"]["val"]), len(split["02933112"]["test"])) == (7, 1, 2)
