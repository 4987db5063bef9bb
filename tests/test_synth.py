"""The procedural benchmark: geometry, voxels, renders, layout and determinism (p2v.synth)."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from calib.cameras import r2n2_camera
from p2v.data.binvox import read_binvox
from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.synth import CATEGORIES, make_object, render_object_views, render_view, voxelize
from p2v.synth.command import build_config, parse_shard, render_dataset
from p2v.synth.presets import RenderConfig, object_tasks, things3d_camera

SYNSETS = tuple(s for s, _ in CATEGORIES)
SET_VIEWS = 3


def voxel_silhouette(occ: np.ndarray, placement: GridPlacement, K, R, t, width: int, height: int) -> np.ndarray:
    """Exact silhouette of a voxel grid: pixels whose centre ray hits an occupied voxel cube.

    Every occupied boundary voxel's 8 corners are projected; the pixels inside that bounding
    rectangle are tested against the cube with a ray/box slab test.
    """
    pad = np.pad(occ, 1)
    inner = pad[2:, 1:-1, 1:-1] & pad[:-2, 1:-1, 1:-1] & pad[1:-1, 2:, 1:-1] & pad[1:-1, :-2, 1:-1] & pad[1:-1, 1:-1, 2:] & pad[1:-1, 1:-1, :-2]
    vox = np.argwhere(occ & ~inner)  # only boundary voxels can be the first hit of a ray
    vs = placement.voxel_size
    lo = np.asarray(placement.translate) + vox * vs
    offs = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    cam = (lo[:, None, :] + vs * offs[None]) @ R.T + t
    uv = cam[..., :2] / cam[..., 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    u0, u1 = np.ceil(uv[..., 0].min(1) - 0.5).astype(int), np.floor(uv[..., 0].max(1) - 0.5).astype(int)
    v0, v1 = np.ceil(uv[..., 1].min(1) - 0.5).astype(int), np.floor(uv[..., 1].max(1) - 0.5).astype(int)
    C = -R.T @ t
    mask = np.zeros((height, width), bool)
    span = int(max((u1 - u0).max(), (v1 - v0).max())) + 1
    for du in range(span):
        for dv in range(span):
            i, j = u0 + du, v0 + dv
            ok = (i <= u1) & (j <= v1) & (i >= 0) & (j >= 0) & (i < width) & (j < height)
            if not ok.any():
                continue
            ii, jj, lok = i[ok], j[ok], lo[ok]
            d = np.stack([(ii + 0.5 - K[0, 2]) / K[0, 0], (jj + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(ii))], 1) @ R
            with np.errstate(divide="ignore", invalid="ignore"):
                ta, tb = (lok - C) / d, (lok + vs - C) / d
            tmin = np.nanmax(np.minimum(ta, tb), 1)
            tmax = np.nanmin(np.maximum(ta, tb), 1)
            hit = tmax >= np.maximum(tmin, 0)
            mask[jj[hit], ii[hit]] = True
    return mask


def file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def small_config(**kw) -> RenderConfig:
    base = dict(synsets=("03001627",), objects_per_category=1, views=2, size=32, hr_size=0, voxels=(32,), seed=0, supersample=2)
    base.update(kw)
    return RenderConfig(**base)


@pytest.fixture(scope="module")
def r2n2_set(tmp_path_factory) -> Path:
    """One object of every category, 3 views, the default 512² copy, voxels at 32³ and 128³."""
    out = tmp_path_factory.mktemp("r2n2")
    config = RenderConfig(synsets=SYNSETS, objects_per_category=1, views=SET_VIEWS, size=137, hr_size=512, voxels=(32, 128), seed=3)
    render_dataset(out, config, workers=1, progress=False)
    return out


def silhouette_ious(root: Path, resolution: int) -> tuple[dict[str, list[float]], list[float]]:
    """Per category, the IoU of every view's alpha mask with the voxels' silhouette through the
    camera read back from rendering_metadata.txt (FACTS §1), and the fraction of rendered pixels
    the voxels cover."""
    ious: dict[str, list[float]] = {}
    coverage = []
    for mdir in sorted((root / "ShapeNetRendering").glob("*/*")):
        synset, model = mdir.parts[-2:]
        occ, placement = read_binvox(root / f"ShapeNetVox{resolution}" / synset / model / "model.binvox")
        lines = (mdir / "rendering" / "rendering_metadata.txt").read_text().splitlines()
        for v, line in enumerate(lines):
            az, el, ip, ratio, _fov = (float(x) for x in line.split())
            img = np.asarray(Image.open(mdir / "rendering" / f"{v:02d}.png"))
            K, R, t = r2n2_camera(az, el, ip, ratio, img.shape[1], img.shape[0])
            vox = voxel_silhouette(occ, placement, K, R, t, img.shape[1], img.shape[0])
            alpha = img[..., 3] > 127
            ious.setdefault(synset, []).append(float((vox & alpha).sum() / (vox | alpha).sum()))
            coverage.append(float((vox & alpha).sum() / alpha.sum()))
    return ious, coverage


# --------------------------------------------------------------------------- the key test


def test_voxels_project_onto_rendered_silhouettes(r2n2_set):
    """128³ voxels ("solid" rule) through the cameras read back from rendering_metadata.txt match
    the alpha masks of every category: IoU ≥ 0.95 on average and ≥ 0.9 in every view."""
    ious, _ = silhouette_ious(r2n2_set, 128)
    assert set(ious) == set(SYNSETS) and all(len(v) == SET_VIEWS for v in ious.values())
    every = [iou for v in ious.values() for iou in v]
    assert np.mean(every) >= 0.95 and min(every) >= 0.9, ious


def test_32_voxels_cover_the_rendered_silhouettes(r2n2_set):
    """32³ voxels ("touch" rule, binvox-like) are conservative: they cover the rendered pixels."""
    _, coverage = silhouette_ious(r2n2_set, 32)
    assert min(coverage) >= 0.99, coverage


def test_render_matches_sdf_silhouette():
    """The ray-cast alpha equals the SDF's own silhouette (sphere tracing), a mesh-independent check."""
    from p2v.synth.raycast import camera_rays

    obj = make_object("table", 5)
    K, R, t = r2n2_camera(40.0, 28.0, 0.0, 0.8, 96)
    alpha = render_view(obj, K, R, t, 96, 96, supersample=1)[..., 3] > 127
    rays = camera_rays(K, R, t, 96, 96).reshape(-1, 6).astype(np.float64)
    o, d = rays[:, :3], rays[:, 3:]
    s = np.full(len(o), 0.3)
    hit = np.zeros(len(o), bool)
    for _ in range(150):
        dist = obj.sdf(o + d * s[:, None])
        hit |= dist < 1e-5
        s += np.where(hit, 0.0, np.maximum(dist, 1e-5))
    m = hit.reshape(96, 96)
    assert (m & alpha).sum() / (m | alpha).sum() > 0.97


def test_antialiasing_gives_fractional_coverage_and_transparent_background():
    images, cams, obj = render_object_views("speaker", 2, n_views=2, size=64, rng=np.random.default_rng(0))
    a = images[0][..., 3]
    assert images[0].shape == (64, 64, 4) and images[0].dtype == np.uint8
    assert a[0, 0] == 0 and (images[0][a == 0][:, :3] == 0).all()
    assert ((a > 0) & (a < 255)).sum() > 20  # edge pixels are partly covered
    assert len(cams) == 2 and tuple(cams.size[0].tolist()) == (64.0, 64.0)


def _premultiplied(img: np.ndarray) -> np.ndarray:
    f = img.astype(np.float32) / 255.0
    f[..., :3] *= f[..., 3:]
    return f


def test_hr_copy_has_the_same_camera(r2n2_set):
    """The 512² copy, area-resampled to 137² (K scales with the image, corner origin), is the 137² image."""
    from p2v.synth.raycast import area_resample

    for mdir in sorted((r2n2_set / "ShapeNetRendering").glob("*/*"))[:4]:
        hr_dir = r2n2_set / "ShapeNetRenderingHR" / Path(*mdir.parts[-2:]) / "rendering"
        assert (hr_dir / "rendering_metadata.txt").read_text() == (mdir / "rendering" / "rendering_metadata.txt").read_text()
        for v in range(SET_VIEWS):
            lo = np.asarray(Image.open(mdir / "rendering" / f"{v:02d}.png"))
            hr = Image.open(hr_dir / f"{v:02d}.png")
            assert hr.size == (512, 512) and hr.mode == "RGBA"
            assert (lo[lo[..., 3] == 0][:, :3] == 0).all()  # transparent pixels are black
            shrunk = area_resample(_premultiplied(np.asarray(hr)), 137, 137)
            # The same samples, up to the 8-bit rounding of both files.
            assert np.abs(shrunk[..., 3] * 255.0 - lo[..., 3]).max() <= 1.0
            assert np.abs(shrunk[..., :3] * 255.0 - _premultiplied(lo)[..., :3] * 255.0).max() <= 2.0


@pytest.mark.parametrize("hr_size", [96, 400, 512, 600])
def test_render_with_copy_keeps_the_camera(hr_size):
    """Both render paths (cast at hr_size, or at 4 × 137 and resampled) give the same silhouette."""
    from p2v.synth.raycast import area_resample, hr_render_size, random_light, render_with_copy

    obj = make_object("chair", 4)
    K, R, t = r2n2_camera(130.0, 27.0, 0.0, 0.8, 137)
    K_hr = r2n2_camera(130.0, 27.0, 0.0, 0.8, hr_size)[0]
    img, copy = render_with_copy(obj, K, R, t, 137, random_light(np.random.default_rng(0), R), 4, hr_size, K_hr)
    assert img.shape == (137, 137, 4) and copy.shape == (hr_size, hr_size, 4)
    assert hr_render_size(137, hr_size, 4) == (hr_size if hr_size >= 479.5 else 548)
    ref = render_view(obj, K, R, t, 137, 137, supersample=4)
    a, b = img[..., 3] > 127, ref[..., 3] > 127
    assert (a & b).sum() / (a | b).sum() > 0.97
    shrunk = area_resample(_premultiplied(copy), 137, 137)[..., 3] * 255.0
    assert np.abs(shrunk - ref[..., 3]).mean() < 3.0
    with pytest.raises(ValueError, match="same camera"):
        render_with_copy(obj, K, R, t, 137, random_light(np.random.default_rng(0), R), 4, hr_size, K_hr * 1.01)


def test_camera_rays_pass_through_pixel_centres():
    from p2v.synth.raycast import camera_rays, camera_rays_at

    K, R, t = r2n2_camera(40.0, 28.0, 0.0, 0.8, 96)
    K[0, 1] = 2.5  # with skew
    window = (10, 20, 70, 90)
    rays = camera_rays(K, R, t, 96, 96, window).astype(np.float64)
    assert np.allclose(np.linalg.norm(rays[..., 3:], axis=-1), 1.0, atol=1e-6)
    assert np.allclose(rays[..., :3], -R.T @ t, atol=1e-6)
    x = (rays[..., :3] + rays[..., 3:]) @ R.T + t
    uv = x @ K.T
    uv = uv[..., :2] / uv[..., 2:]
    jj, ii = np.mgrid[20:90, 10:70]
    assert np.allclose(uv[..., 0], ii + 0.5, atol=1e-3) and np.allclose(uv[..., 1], jj + 0.5, atol=1e-3)
    pix = np.array([0, 5, 61, 4199])
    assert np.array_equal(camera_rays_at(K, R, t, 96, 96, window, pix), camera_rays(K, R, t, 96, 96, window).reshape(-1, 6)[pix])


def test_culling_and_window_do_not_change_the_render(monkeypatch):
    """Casting only the tiles that can see a part gives exactly the image of casting every pixel."""
    import p2v.synth.raycast as rc

    obj = make_object("lamp", 2)
    K, R, t = r2n2_camera(70.0, 26.0, 0.0, 0.7, 160)
    light = rc.random_light(np.random.default_rng(1), R)
    culled = rc.render_linear(obj, K, R, t, 160, 160, light)
    monkeypatch.setattr(rc, "covered_tiles", lambda *a, **k: None)
    full = rc.render_linear(obj, K, R, t, 160, 160, light, window=(0, 0, 160, 160))
    assert np.array_equal(culled, full) and (full[..., 3] > 0).sum() > 500


def test_windowed_area_resampling_equals_the_whole_image():
    from p2v.synth.raycast import area_resample, area_resample_window

    rng = np.random.default_rng(0)
    for src, dst, (x0, y0, x1, y1) in [((512, 512), (137, 137), (101, 57, 433, 390)), ((548, 548), (512, 512), (3, 0, 548, 211)), ((300, 200), (77, 64), (13, 17, 251, 199))]:
        full = np.zeros((src[1], src[0], 4), np.float32)
        full[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0, 4), dtype=np.float32)
        part, (a0, b0, a1, b1) = area_resample_window(full[y0:y1, x0:x1], (x0, y0, x1, y1), src, dst)
        mine = np.zeros((dst[1], dst[0], 4), np.float32)
        mine[b0:b1, a0:a1] = part
        assert np.allclose(mine, area_resample(full, *dst), atol=1e-6)
    # An area filter of a constant image is that constant (weights sum to one).
    ones, _ = area_resample_window(np.ones((512, 512), np.float32), (0, 0, 512, 512), (512, 512), (137, 137))
    assert np.allclose(ones, 1.0, atol=1e-6)


def test_value_noise_follows_its_definition():
    """The optimised (float32, row layout) value noise equals the plain trilinear lattice formula."""
    from p2v.synth.textures import _M1, _M2, _M3, value_noise

    def lattice(ix, iy, iz, salt):
        h = (ix.astype(np.uint32) * _M1) ^ np.uint32(salt) ^ (iy.astype(np.uint32) * _M2) ^ (iz.astype(np.uint32) * _M3)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
        return (h >> np.uint32(8)).astype(np.float64) / 16777216.0

    p = np.random.default_rng(0).uniform(-40, 40, (5000, 3))
    i = np.floor(p).astype(np.int64)
    f = p - i
    f = f * f * (3 - 2 * f)
    ref = np.zeros(len(p))
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                w = (f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1]) * (f[:, 2] if c else 1 - f[:, 2])
                ref += w * lattice(i[:, 0] + a, i[:, 1] + b, i[:, 2] + c, 77)
    out = value_noise(p, 77)
    assert out.dtype == np.float32 and np.abs(out - ref).max() < 1e-4
    assert 0 <= out.min() and out.max() < 1


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("synset", [s for s, _ in CATEGORIES])
def test_every_category_is_normalised_and_varies(synset):
    objs = [make_object(synset, seed) for seed in range(3)]
    for obj in objs:
        lo, hi = obj.bounds
        assert np.all(lo >= -0.5 - 1e-6) and np.all(hi <= 0.5 + 1e-6)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-6)
        assert obj.vertices.dtype == np.float32 and obj.triangles.dtype == np.int32
        assert voxelize(obj, GridPlacement(32)).any()
        c = obj.color(obj.vertices[:50])
        assert c.shape == (50, 3) and c.min() >= 0 and c.max() <= 1
    extents = np.array([o.bounds[1] - o.bounds[0] for o in objs])
    assert np.ptp(extents, axis=0).max() > 0.01  # different seeds give different shapes
    assert make_object(synset, 1).vertices.tobytes() == objs[1].vertices.tobytes()


@pytest.mark.parametrize("category", ["chair", "airplane", "lamp"])
def test_sdf_and_mesh_describe_the_same_solid(category):
    import open3d as o3d
    import trimesh

    obj = make_object(category, 7)
    mesh = trimesh.Trimesh(obj.vertices, obj.triangles, process=False)
    surf, _ = trimesh.sample.sample_surface(mesh, 4000, seed=0)
    d = obj.sdf(surf)
    # Points on the mesh lie on the union's boundary or inside (overlapping parts).
    assert np.quantile(np.abs(np.minimum(d, 0.0) + np.maximum(d, 0.0)), 0.5) < 2e-4
    assert d.max() < 2e-3
    # Inside/outside of random points: ray-cast parity per part mesh, union, vs the SDF sign.
    rng = np.random.default_rng(1)
    near = surf + rng.normal(0.0, 0.01, surf.shape)  # thin parts: most points near the surface
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (10000, 3)), near]).astype(np.float32)
    inside = np.zeros(len(pts), bool)
    for v, f in obj.part_meshes:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
        inside |= scene.compute_occupancy(o3d.core.Tensor(pts)).numpy() > 0.5
    sd = obj.sdf(pts)
    clear = np.abs(sd) > 2e-3  # away from the tessellation's chordal error
    assert (inside[clear] == (sd[clear] < 0)).mean() > 0.999
    assert inside.sum() > 100


def test_hierarchical_voxelization_equals_dense():
    import torch

    from p2v.synth.shapes import part_offsets, voxel_rule

    for category, resolutions in (("chair", (32, 128)), ("watercraft", (64,))):
        obj = make_object(category, 11)
        for res in resolutions:
            placement = GridPlacement(res)
            centres = placement.centers(dtype=torch.float64).numpy().reshape(-1, 3)
            rule = voxel_rule(res)
            assert rule == ("touch" if res <= 32 else "solid")
            if rule == "touch":
                dense = obj.sdf(centres) < 0.5 * placement.voxel_size
            else:
                dense = obj.offset_sdf(centres, part_offsets(obj, placement.voxel_size, rule)) < 0
            assert np.array_equal(voxelize(obj, placement), dense.reshape(res, res, res))


def test_solid_rule_keeps_sub_voxel_parts_one_voxel_thick():
    """A plate thinner than a voxel, centred between two layers of voxel centres, keeps a layer."""
    from p2v.synth.shapes import Box, ProceduralObject
    from p2v.synth.textures import random_texture

    tex = random_texture(np.random.default_rng(0))
    plate = Box(np.zeros(3), np.eye(3), np.array([0.3 / 128, 0.3, 0.3]))  # 0.6 voxels thick at 128³, x ∈ ±0.3 voxel
    obj = ProceduralObject("04530566", 0, [plate], [tex], normalize=False)
    placement = GridPlacement(128)
    solid = voxelize(obj, placement, rule="solid")
    layers = solid.any(axis=(1, 2))
    assert 1 <= layers.sum() <= 2 and solid[:, 64, 64].sum() == layers.sum()
    inside_only = obj.sdf(placement.centers(dtype=__import__("torch").float64).numpy().reshape(-1, 3)) < 0
    assert not inside_only.any()  # the plain centre test loses the plate
    assert voxelize(obj, placement, rule="touch").sum() >= solid.sum()


# --------------------------------------------------------------------------- layout


def test_r2n2_layout_and_split_follow_the_official_format(r2n2_set):
    split = json.loads((r2n2_set / "split.json").read_text())
    assert [e["taxonomy_id"] for e in split] == list(SYNSETS)
    for e in split:
        assert set(e) == {"taxonomy_id", "taxonomy_name", "train", "val", "test"}  # no "baseline": the official test loop would index it
        ids = e["train"] + e["val"] + e["test"]
        assert len(ids) == 1 and all(len(i) == 32 and int(i, 16) >= 0 for i in ids)
        for model in ids:
            rdir = r2n2_set / "ShapeNetRendering" / e["taxonomy_id"] / model / "rendering"
            assert (rdir / "renderings.txt").read_text().split() == [f"{v:02d}.png" for v in range(SET_VIEWS)]
            lines = (rdir / "rendering_metadata.txt").read_text().splitlines()
            assert len(lines) == SET_VIEWS
            for line in lines:
                az, el, ip, ratio, fov = (float(x) for x in line.split())
                assert 0 <= az < 360 and 25 <= el < 30 and ip == 0 and 0.65 <= ratio < 0.95 and fov == 25
                assert line.split()[2] == "0" and line.split()[4] == "25"
            img = Image.open(rdir / "00.png")
            assert img.size == (137, 137) and img.mode == "RGBA"
            for res in (32, 128):
                occ, placement = read_binvox(r2n2_set / f"ShapeNetVox{res}" / e["taxonomy_id"] / model / "model.binvox")
                assert occ.shape == (res,) * 3 and placement.translate == (-0.5, -0.5, -0.5) and placement.scale == 1.0
    meta = json.loads((r2n2_set / "dataset.json").read_text())
    assert meta["preset"] == "r2n2" and meta["total_objects"] == len(SYNSETS) and meta["seed"] == 3
    names = {d["taxonomy_name"] for d in json.loads(json.dumps(split))}
    assert "cabinet" in names


def test_split_fractions_by_object():
    from p2v.synth.presets import split_json

    config = RenderConfig(synsets=("02691156",), objects_per_category=20)
    (entry,) = split_json(config, object_tasks(config))
    assert entry["taxonomy_name"] == "aeroplane"
    assert (len(entry["train"]), len(entry["val"]), len(entry["test"])) == (14, 2, 4)
    assert len(set(entry["train"]) | set(entry["val"]) | set(entry["test"])) == 20


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_whatever_workers_and_shards(tmp_path):
    config = small_config(synsets=("03001627", "04379243"), objects_per_category=2)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    render_dataset(a, config, workers=1, progress=False)
    render_dataset(b, config, workers=2, progress=False)
    render_dataset(c, config, shard=(1, 3), progress=False)
    render_dataset(c, config, shard=(2, 3), progress=False)
    render_dataset(c, config, shard=(3, 3), progress=False)
    ha = file_hashes(a)
    assert len(ha) == 2 + 4 * (2 + 3)  # index files + per object: binvox, 2 PNGs, 2 text files
    assert ha == file_hashes(b) == file_hashes(c)
    d = tmp_path / "d"
    render_dataset(d, small_config(synsets=("03001627", "04379243"), objects_per_category=2, seed=1), progress=False)
    hd = file_hashes(d)
    assert set(ha.values()).isdisjoint(v for k, v in hd.items() if k.endswith((".png", ".binvox")))


def test_shard_writes_only_its_objects_but_the_full_index(tmp_path):
    config = small_config(synsets=("03001627",), objects_per_category=3)
    render_dataset(tmp_path / "s", config, shard=(2, 2), progress=False)
    models = sorted(p.name for p in (tmp_path / "s" / "ShapeNetVox32" / "03001627").iterdir())
    tasks = object_tasks(config)
    assert models == [tasks[1].model_id]
    split = json.loads((tmp_path / "s" / "split.json").read_text())
    assert sum(len(split[0][k]) for k in ("train", "val", "test")) == 3


# --------------------------------------------------------------------------- things3d


def test_things3d_views_masks_and_cameras(tmp_path):
    config = RenderConfig(preset="things3d", synsets=("03691459",), objects_per_category=1, views=3, size=64, hr_size=0, voxels=(32,), supersample=2)
    stats = render_dataset(tmp_path, config, progress=False)
    (mdir,) = list((tmp_path / "Things3D" / "03691459").iterdir())
    cams = json.loads((mdir / "cameras.json").read_text())
    assert stats["views"] == len(cams) >= 1
    occ, placement = read_binvox(tmp_path / "ShapeNetVox32" / "03691459" / mdir.name / "model.binvox")
    views = json.loads((mdir / "views.json").read_text())
    for cam, view in zip(cams, views):
        assert set(cam) == {"image", "K", "R", "t", "width", "height"}
        assert view["pitch"] == 30 and view["occlusion"] <= 0.125
        K, R, t = (np.array(cam[k]) for k in ("K", "R", "t"))
        K2, R2, t2 = things3d_camera(view["yaw"], 64)
        assert np.allclose(K, K2) and np.allclose(R, R2) and K[0, 0] == pytest.approx(3 * 64)
        img = Image.open(mdir / cam["image"])
        assert img.size == (64, 64) and img.mode == "RGB"
        mask = np.asarray(Image.open(mdir / view["mask"])) > 127
        vox = voxel_silhouette(occ, placement, K, R, t, 64, 64)
        assert mask.sum() > 20 and (mask & vox).sum() / mask.sum() > 0.97


# --------------------------------------------------------------------------- bad input


def _args(**kw) -> argparse.Namespace:
    base = dict(preset="r2n2", categories="all", objects_per_category=1, views=24, size=None, hr_size=512, voxels="32", seed=0, supersample=4)
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.mark.parametrize(
    "kw",
    [dict(categories="chair,unicorn"), dict(preset="shapenet"), dict(voxels="32,abc"), dict(voxels="0"), dict(views=0), dict(hr_size=3), dict(size=2), dict(objects_per_category=0)],
)
def test_bad_arguments_raise_p2verror(kw):
    with pytest.raises(P2VError):
        build_config(_args(**kw))


@pytest.mark.parametrize("text", ["3/2", "0/4", "a/b", "1", "1/0"])
def test_bad_shard(text):
    with pytest.raises(P2VError, match="--shard"):
        parse_shard(text)


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    from p2v.cli import main

    assert main(["render", "--out", str(tmp_path), "--categories", "unicorn"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("p2v render: error: unknown category 'unicorn'") and "\n" not in err
    with pytest.raises(P2VError):
        make_object("not-a-category", 0)
    assert build_config(_args(categories="Chair,04379243,03001627")).synsets == ("03001627", "04379243")
