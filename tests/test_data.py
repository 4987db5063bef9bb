"""The data layer: R2N2 layout, preprocessing and cameras, Pix3D, image folders, voxelization.

Everything runs on tiny fake data sets built here: 137² RGBA renders drawn with numpy
through the R2N2 cameras (a grey disc with an anti-aliased rim and a red marker where a
known 3-D point projects), metadata files, binvox files and the official split format.
"""

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from calib.cameras import Cameras, look_at, r2n2_cameras
from p2v.data.augment import (
    PCA_EIGVALS,
    PCA_EIGVECS,
    AugmentParams,
    CropBox,
    Preprocess,
    color_jitter,
    crop_views,
    flip_cameras,
    lighting_noise,
    preprocess_views,
)
from p2v.data.binvox import read_binvox, write_binvox
from p2v.data.folder import ImageFolderSource, prepare_views, read_cameras_json
from p2v.data.pix3d import Pix3DDataset
from p2v.data.r2n2 import R2N2Dataset, cameras, collate, dataset_hash, read_metadata, read_renderings_list, read_split
from p2v.data.voxelize import voxelize_mesh
from p2v.errors import P2VError
from p2v.grid import GridPlacement

SYNSET = "03001627"
MARKER = torch.tensor([0.15, 0.12, -0.1])  # a world point drawn as a red dot in every view
N_VIEWS = 6
PLACEMENT = GridPlacement(32, (-0.3, -0.25, -0.4), 0.8)


def _render(meta_row: np.ndarray, size: int = 137) -> np.ndarray:
    """RGBA: grey disc (object) with a half-transparent rim, red marker at MARKER's projection."""
    cams = r2n2_cameras(meta_row[None], size)
    uv, _ = cams.project(MARKER[None, None])
    u, v = uv[0, 0].tolist()
    ys, xs = np.mgrid[:size, :size] + 0.5
    img = np.zeros((size, size, 4), np.uint8)
    r = np.hypot(xs - size / 2, ys - size / 2)
    img[r < 40] = [100, 100, 100, 255]
    img[(r >= 40) & (r < 41)] = [100, 100, 100, 128]
    img[np.hypot(xs - u, ys - v) < 4] = [255, 0, 0, 255]
    return img


def _metadata(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(0, 360, n), rng.uniform(25, 30, n), np.zeros(n), rng.uniform(0.65, 0.95, n), np.full(n, 25.0)], 1)


def _write_model(root, model_id, rng, occ=None):
    rdir = root / "ShapeNetRendering" / SYNSET / model_id / "rendering"
    rdir.mkdir(parents=True)
    meta = _metadata(rng, N_VIEWS)
    (rdir / "rendering_metadata.txt").write_text("".join(" ".join(f"{v:.10g}" for v in row) + "\n" for row in meta))
    (rdir / "renderings.txt").write_text("".join(f"{i:02d}.png\n" for i in range(N_VIEWS)))
    for i in range(N_VIEWS):
        Image.fromarray(_render(meta[i]), "RGBA").save(rdir / f"{i:02d}.png")
    occ = rng.random((32, 32, 32)) > 0.8 if occ is None else occ
    write_binvox(root / "ShapeNetVox32" / SYNSET / model_id / "model.binvox", occ, PLACEMENT)
    return meta, occ


@pytest.fixture(scope="module")
def r2n2_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("r2n2")
    rng = np.random.default_rng(0)
    info = {}
    for m in ["m0", "m1", "m2", "t0"]:
        info[m] = _write_model(root, m, rng)
    split = [{"taxonomy_id": SYNSET, "taxonomy_name": "chair", "baseline": {"1-view": 0.5}, "train": ["m0", "m1", "m2"], "val": [], "test": ["t0"]}]
    (root / "split.json").write_text(json.dumps(split))
    return root, info


def _copy_root(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------- R2N2 format readers


def test_read_split_official_format(r2n2_root):
    root, _ = r2n2_root
    s = read_split(root / "split.json")
    assert s[0]["taxonomy_id"] == SYNSET and s[0]["train"] == ["m0", "m1", "m2"] and s[0]["val"] == []


def test_read_metadata_and_renderings(r2n2_root):
    root, info = r2n2_root
    rdir = root / "ShapeNetRendering" / SYNSET / "m0" / "rendering"
    assert np.allclose(read_metadata(rdir / "rendering_metadata.txt"), info["m0"][0])
    assert read_renderings_list(rdir / "renderings.txt") == [f"{i:02d}.png" for i in range(N_VIEWS)]


@pytest.mark.parametrize(
    "text,match",
    [
        ("1 2 0 0.8 25\n1 2 0 0.8\n", r"rendering_metadata\.txt: line 2: expected 5 numbers"),
        ("1 2 0 0.8 25\n1 2 0 0.8 25 7\n", r"line 2: expected 5 numbers.*got 6"),
        ("1 2 0 0.8 25\n1 2 nan 0.8 25\n", r"line 2: non-finite"),
        ("1 inf 0 0.8 25\n", r"line 1: non-finite"),
        ("1 2 0 0.8 25\n1 2 x 0.8 25\n", r"line 2: not a number"),
        ("1 2 0 0.8 25\n\n1 2 0 0.8 25\n", r"line 2: expected 5 numbers.*got 0"),
        ("1 2 0 0 25\n", r"line 1: distance ratio must be > 0"),
        ("\n", r"empty"),
    ],
)
def test_read_metadata_malformed(tmp_path, text, match):
    (tmp_path / "rendering_metadata.txt").write_text(text)
    with pytest.raises(P2VError, match=match):
        read_metadata(tmp_path / "rendering_metadata.txt")


def test_read_split_errors(tmp_path):
    p = tmp_path / "split.json"
    p.write_text("[{\"taxonomy_id\": \"0300\", \"train\": [\"a\"],\n")
    with pytest.raises(P2VError, match=r"split\.json: split file is not valid JSON \(line"):
        read_split(p)
    p.write_text(json.dumps([{"taxonomy_id": SYNSET, "train": "abc"}]))
    with pytest.raises(P2VError, match=r"split\.json.*'train' must be a list"):
        read_split(p)
    with pytest.raises(P2VError, match="split file not found"):
        read_split(tmp_path / "nope.json")


# ---------------------------------------------------------------- R2N2 samples


def test_sample_shapes_and_first_views_in_test(r2n2_root):
    root, info = r2n2_root
    ds = R2N2Dataset(root, "test", n_views=3)
    assert len(ds) == 1
    s = ds[0]
    assert s["images"].shape == (3, 3, 224, 224) and s["images"].dtype == torch.float32
    assert s["voxels"].shape == (32, 32, 32) and s["voxels"].dtype == torch.float32
    assert torch.equal(s["voxels"].bool(), torch.from_numpy(info["t0"][1]))
    assert s["taxonomy_id"] == SYNSET and s["model_id"] == "t0"
    assert s["view_ids"].tolist() == [0, 1, 2] and s["view_ids"].dtype == torch.long
    assert s["K"].shape == (3, 3, 3) and s["R"].shape == (3, 3, 3) and s["t"].shape == (3, 3) and s["image_size"].shape == (3, 2)
    assert torch.allclose(s["grid_translate"], torch.tensor(PLACEMENT.translate)) and float(s["grid_scale"]) == pytest.approx(0.8)
    assert s["image_size"][0].tolist() == [224.0, 224.0]
    # Test mode is deterministic.
    assert torch.equal(ds[0]["images"], s["images"])


def test_random_views_in_training(r2n2_root):
    root, _ = r2n2_root
    ds = R2N2Dataset(root, "train", n_views=3)
    assert len(ds) == 3
    torch.manual_seed(0)
    draws = [tuple(ds[0]["view_ids"].tolist()) for _ in range(8)]
    assert all(len(set(d)) == 3 and all(0 <= v < N_VIEWS for v in d) for d in draws)
    assert len(set(draws)) > 1
    torch.manual_seed(0)
    assert [tuple(ds[0]["view_ids"].tolist()) for _ in range(8)] == draws  # reproducible
    assert R2N2Dataset(root, "train", n_views=3, random_views=False)[0]["view_ids"].tolist() == [0, 1, 2]


def test_cameras_follow_crop_and_resize(r2n2_root):
    root, info = r2n2_root
    ds = R2N2Dataset(root, "test", n_views=N_VIEWS)
    s = ds[0]
    pts = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [-0.3, 0.25, 0.1]])
    orig = r2n2_cameras(info["t0"][0], 137)
    uv0, _ = orig.project(pts.expand(N_VIEWS, 3, 3))
    uv1, _ = cameras(s).project(pts.expand(N_VIEWS, 3, 3))
    # Official centre crop: offset (137 - 128) // 2 = 4, then 128 -> 224.
    assert torch.allclose(uv1, (uv0 - 4) * 224 / 128, atol=1e-3)
    # And the marker lands on the red dot in every processed view.
    _assert_marker_on_red(s)


def _assert_marker_on_red(s, flipped=None):
    uv, z = cameras(s).project(MARKER.expand(len(s["K"]), 1, 3))
    img = s["images"] * 0.5 + 0.5  # undo the normalisation
    for i in range(len(s["K"])):
        u, v = uv[i, 0].tolist()
        c = img[i, :, int(v), int(u)]
        assert c[0] > 0.8 and c[1] < 0.2 and c[2] < 0.2, (i, u, v, c)


def test_flip_updates_cameras_so_marker_stays_on_content(r2n2_root):
    root, _ = r2n2_root
    cfg = Preprocess(train=True, brightness=0, contrast=0, saturation=0, noise_std=0, permute_rgb=False, flip=True)
    ds = R2N2Dataset(root, "train", n_views=N_VIEWS, preprocess=cfg)
    torch.manual_seed(1)
    seen_flip = False
    for _ in range(3):
        s = ds[1]
        seen_flip |= bool((s["K"][:, 0, 0] < 0).any())
        _assert_marker_on_red(s)
    assert seen_flip
    # Without the camera update the marker misses (the test can fail).
    s = ds[1]
    if (s["K"][:, 0, 0] < 0).any():
        bad = dict(s)
        k = s["K"].clone()
        neg = k[:, 0, 0] < 0
        k[neg] = flip_cameras(Cameras(k, s["R"], s["t"], s["image_size"]))[neg].K
        bad["K"] = k
        with pytest.raises(AssertionError):
            _assert_marker_on_red(bad)


def test_training_background_range_and_shared_colour(r2n2_root):
    root, _ = r2n2_root
    cfg = Preprocess(train=True, brightness=0, contrast=0, saturation=0, noise_std=0, permute_rgb=False, flip=False)
    ds = R2N2Dataset(root, "train", n_views=4, preprocess=cfg)
    torch.manual_seed(2)
    colours = set()
    for _ in range(10):
        img = ds[0]["images"] * 0.5 + 0.5
        corner = (img[:, :, :10, :10] * 255).round()
        assert ((corner >= 225) & (corner <= 255)).all()
        per_view = corner.amax(dim=(2, 3))
        assert (per_view == per_view[0]).all()  # the same colour in all views of a sample
        assert (corner == per_view[:, :, None, None]).all()  # uniform
        colours.add(tuple(per_view[0].tolist()))
    assert len(colours) > 3


def test_test_background_normalisation_and_blended_rim(r2n2_root):
    root, _ = r2n2_root
    img = R2N2Dataset(root, "test", n_views=1)[0]["images"][0]
    assert torch.allclose(img[:, 0, 0], torch.full((3,), (240 / 255 - 0.5) / 0.5), atol=1e-6)
    assert torch.allclose(img[:, 112, 112], torch.full((3,), (100 / 255 - 0.5) / 0.5), atol=1e-6)
    # The half-transparent rim blends grey 100 with the background 240 (not black).
    vals = (img[0] * 0.5 + 0.5) * 255
    assert ((vals > 105) & (vals < 235)).any()
    assert vals.min() >= 99.5


def test_full_training_augmentation_is_finite_and_varied(r2n2_root):
    root, _ = r2n2_root
    ds = R2N2Dataset(root, "train", n_views=2)
    torch.manual_seed(3)
    a, b = ds[0]["images"], ds[0]["images"]
    assert torch.isfinite(a).all() and not torch.equal(a, b)
    assert a.abs().max() < 3.5  # jitter 1.4 and noise keep values near [-1, 1]


def test_collate_and_batched_cameras(r2n2_root):
    root, _ = r2n2_root
    ds = R2N2Dataset(root, "train", n_views=2)
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 2, 3, 224, 224) and batch["voxels"].shape == (2, 32, 32, 32)
    assert batch["model_id"] == ["m0", "m1"] and batch["grid_scale"].shape == (2,)
    assert cameras(batch).K.shape == (2, 2, 3, 3)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
    assert next(iter(loader))["K"].shape == (3, 2, 3, 3)


def test_image_cache(r2n2_root):
    root, _ = r2n2_root
    ds = R2N2Dataset(root, "test", n_views=N_VIEWS, cache_images=True)
    a = ds[0]["images"]
    b = ds[0]["images"]
    assert torch.equal(a, b) and ds.cache.hits == N_VIEWS and ds.cache.misses == N_VIEWS
    tiny = R2N2Dataset(root, "train", n_views=1, random_views=False, cache_images=True, cache_max_bytes=2 * 137 * 137 * 4)
    for i in range(3):
        tiny[i]
    assert len(tiny.cache.items) == 2 and tiny.cache.bytes <= tiny.cache.max_bytes


def test_dataset_hash(r2n2_root, tmp_path):
    root, _ = r2n2_root
    h = dataset_hash(root, "train")
    assert h == R2N2Dataset(root, "train").hash() and h != dataset_hash(root, "test") and len(h) == 64
    copy = _copy_root(root, tmp_path / "copy")
    assert dataset_hash(copy, "train") == h
    with open(copy / "ShapeNetRendering" / SYNSET / "m1" / "rendering" / "03.png", "ab") as f:
        f.write(b"\0")
    assert dataset_hash(copy, "train") != h


# ---------------------------------------------------------------- R2N2 bad input


def test_missing_models_warn_or_raise(r2n2_root, tmp_path):
    root = _copy_root(r2n2_root[0], tmp_path / "d")
    split = json.loads((root / "split.json").read_text())
    split[0]["train"] += ["gone1", "gone2"]
    (root / "split.json").write_text(json.dumps(split))
    (root / "ShapeNetVox32" / SYNSET / "m2" / "model.binvox").unlink()
    with pytest.warns(UserWarning, match=r"3 of 5 models of split 'train' in split\.json are missing.*gone1"):
        ds = R2N2Dataset(root, "train")
    assert [m.model_id for m in ds.models] == ["m0", "m1"]
    with pytest.raises(P2VError, match="3 of 5 models"):
        R2N2Dataset(root, "train", strict=True)


@pytest.mark.parametrize("bad", ["../m0", "/etc", "a/b", "..", "a\\b", "C:x"])
def test_split_entries_escaping_root(r2n2_root, tmp_path, bad):
    split = [{"taxonomy_id": SYNSET, "taxonomy_name": "chair", "train": ["m0", bad], "val": [], "test": []}]
    p = tmp_path / "evil.json"
    p.write_text(json.dumps(split))
    with pytest.raises(P2VError, match=r"evil\.json.*not a plain folder name"):
        R2N2Dataset(r2n2_root[0], "train", split_file=p)
    split = [{"taxonomy_id": "../x", "train": []}]
    p.write_text(json.dumps(split))
    with pytest.raises(P2VError, match="taxonomy_id"):
        read_split(p)


def test_corrupt_png_and_missing_view(r2n2_root, tmp_path):
    root = _copy_root(r2n2_root[0], tmp_path / "d")
    rdir = root / "ShapeNetRendering" / SYNSET / "t0" / "rendering"
    raw = (rdir / "01.png").read_bytes()
    (rdir / "01.png").write_bytes(raw[: len(raw) // 2])
    ds = R2N2Dataset(root, "test", n_views=3)
    with pytest.raises(P2VError, match=r"t0/rendering/01\.png: not a readable image"):
        ds[0]
    (rdir / "01.png").unlink()
    with pytest.raises(P2VError, match=r"01\.png: rendering not found"):
        ds[0]


def test_malformed_metadata_in_dataset(r2n2_root, tmp_path):
    root = _copy_root(r2n2_root[0], tmp_path / "d")
    meta = root / "ShapeNetRendering" / SYNSET / "t0" / "rendering" / "rendering_metadata.txt"
    lines = meta.read_text().splitlines()
    lines[3] = "12.0 27.0 0"
    meta.write_text("\n".join(lines) + "\n")
    with pytest.raises(P2VError, match=r"t0/rendering/rendering_metadata\.txt: line 4: expected 5 numbers"):
        R2N2Dataset(root, "test", n_views=1)[0]


def test_dataset_construction_errors(r2n2_root, tmp_path):
    root = r2n2_root[0]
    with pytest.raises(P2VError, match="data root not found"):
        R2N2Dataset(tmp_path / "none")
    with pytest.raises(P2VError, match="ShapeNetVox64"):
        R2N2Dataset(root, resolution=64)
    with pytest.raises(P2VError, match="ShapeNetRenderingHR"):
        R2N2Dataset(root, hr=True)
    with pytest.raises(P2VError, match="unknown categories"):
        R2N2Dataset(root, categories=["car"])
    with pytest.raises(P2VError, match="asked for 7 views"):
        R2N2Dataset(root, "test", n_views=7)[0]
    (tmp_path / "e").mkdir()
    for d in ("ShapeNetRendering", "ShapeNetVox32"):
        (tmp_path / "e" / d).mkdir()
    with pytest.raises(P2VError, match="no split file"):
        R2N2Dataset(tmp_path / "e")
    assert len(R2N2Dataset(root, categories=["chair"], max_objects_per_category=2)) == 2


# ---------------------------------------------------------------- augmentation functions


def test_crop_box_and_padding():
    assert CropBox.centre(137, 137, 128, 128) == CropBox(4, 4, 128, 128)
    assert Preprocess().crop_box(137, 137) == CropBox(4, 4, 128, 128)
    v = np.arange(2 * 4 * 5 * 4, dtype=np.uint8).reshape(2, 4, 5, 4) + 1
    out = crop_views(v, CropBox(-1, 2, 3, 4))
    assert out.shape == (2, 4, 3, 4)
    assert (out[:, :, 0] == 0).all() and (out[:, 2:] == 0).all()
    assert np.array_equal(out[:, :2, 1:], v[:, 2:4, 0:2])
    sq = CropBox.square_around(10, 20, 30, 60, fill=0.5)
    assert sq.width == sq.height == 80 and sq.left == -20 and sq.top == 0


def test_color_jitter_and_lighting_formulas():
    x = torch.rand(2, 3, 8, 8)
    assert torch.allclose(color_jitter(x, (1.0, 1.0, 1.0)), x)
    grey = 0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]
    sat0 = color_jitter(x, (1.0, 1.0, 0.0))  # saturation 0: pure grey
    assert torch.allclose(sat0, grey[:, None].expand_as(x), atol=1e-6)
    con0 = color_jitter(x, (1.0, 0.0, 1.0))  # contrast 0: each view's mean grey
    assert torch.allclose(con0, grey.mean(dim=(1, 2))[:, None, None, None].expand_as(x), atol=1e-6)
    assert torch.allclose(color_jitter(x, (0.5, 1.0, 1.0)), x * 0.5)
    a = np.array([0.1, -0.2, 0.05])
    shift = lighting_noise(torch.zeros(1, 3, 1, 1), a)[0, :, 0, 0].double()
    expected = [sum(PCA_EIGVECS[i][j] * a[j] * PCA_EIGVALS[j] for j in range(3)) for i in range(3)]
    assert torch.allclose(shift, torch.tensor(expected), atol=1e-6)


def test_channel_permutation_and_flip_params():
    v = np.zeros((2, 137, 137, 4), np.uint8)
    v[:, :, :60] = [255, 0, 0, 255]  # red on the left
    cfg = Preprocess(train=True, brightness=0, contrast=0, saturation=0, noise_std=0)
    p = AugmentParams(np.zeros(3), flips=np.array([True, False]), channel_perm=(2, 0, 1))
    x, geo = preprocess_views(v, cfg, params=p)
    x = x * 0.5 + 0.5
    assert geo.flipped.tolist() == [True, False]
    # View 1: red on the left, channels permuted so channel 1 (was R) carries it.
    assert x[1, 1, 100, 5] > 0.99 and x[1, 0, 100, 5] < 0.01
    # View 0 is mirrored: red now on the right.
    assert x[0, 1, 100, 218] > 0.99 and x[0, 1, 100, 5] < 0.01


def test_flip_cameras_mirror_u():
    cams = r2n2_cameras(np.array([[30.0, 27.0, 0.0, 0.8, 25.0]]), 224)
    pts = torch.tensor([[[0.1, 0.2, -0.1]]])
    uv, _ = cams.project(pts)
    uv2, _ = flip_cameras(cams).project(pts)
    assert torch.allclose(uv2[..., 0], 224 - uv[..., 0], atol=1e-4) and torch.allclose(uv2[..., 1], uv[..., 1])


# ---------------------------------------------------------------- Pix3D


def _pix3d_root(tmp_path, with_binvox=False):
    import scipy.io

    root = tmp_path / "pix3d"
    for d in ("img/chair", "mask/chair", "model/chair/IKEA_A", "img/sofa", "mask/sofa"):
        (root / d).mkdir(parents=True)
    img = np.full((150, 200, 3), 30, np.uint8)
    img[40:100, 70:110] = [200, 50, 50]  # the chair, bbox x 70..110, y 40..100
    mask = np.zeros((150, 200), np.uint8)
    mask[40:100, 70:110] = 255
    for name in ("0001", "0002", "0003"):
        Image.fromarray(img).save(root / f"img/chair/{name}.png")
        Image.fromarray(mask).save(root / f"mask/chair/{name}.png")
    vox = np.zeros((128, 128, 128), np.uint8)
    vox[:64, 10:20] = 1
    scipy.io.savemat(root / "model/chair/IKEA_A/voxel.mat", {"voxel": vox}, do_compression=True)
    if with_binvox:
        occ = np.zeros((32, 32, 32), bool)
        occ[5, 5, 5] = True
        write_binvox(root / "model/chair/IKEA_A/model_32.binvox", occ)
    base = {"category": "chair", "bbox": [70, 40, 110, 100], "img_size": [200, 150], "model": "model/chair/IKEA_A/model.obj", "voxel": "model/chair/IKEA_A/voxel.mat"}
    ann = [
        dict(base, img="img/chair/0001.png", mask="mask/chair/0001.png", truncated=False, occluded=False),
        dict(base, img="img/chair/0002.png", mask="mask/chair/0002.png", truncated=True, occluded=False),
        dict(base, img="img/chair/0003.png", mask="mask/chair/0003.png", truncated=False, occluded=True),
        dict(base, category="sofa", img="img/sofa/x.png", mask="mask/sofa/x.png", truncated=False, occluded=False),
    ]
    (root / "pix3d.json").write_text(json.dumps(ann))
    return root


def test_pix3d_evaluation_subset_crop_and_voxels(tmp_path):
    root = _pix3d_root(tmp_path)
    ds = Pix3DDataset(root)
    assert len(ds) == 1
    s = ds[0]
    assert s["images"].shape == (1, 3, 224, 224) and s["voxels"].shape == (32, 32, 32)
    assert "K" not in s and s["taxonomy_id"] == "03001627" and s["model_id"] == "IKEA_A"
    # Max-pooled 128 -> 32: x < 64 -> x < 16, y 10..19 -> y 2..4.
    v = s["voxels"].bool()
    assert v[:16, 2:5].all() and not v[16:].any() and not v[:, 5:].any() and not v[:, :2].any()
    img = s["images"][0] * 0.5 + 0.5
    # Square 60 px crop around the bbox: the chair spans the full height, 40/60 of the width;
    # outside the mask is the test grey, not the dark photo background.
    assert img[0, 112, 112] > 0.7 and img[1, 112, 112] < 0.3
    assert torch.allclose(img[:, 112, 5], torch.full((3,), 240 / 255), atol=1e-5)
    assert torch.allclose(img[:, 112, 218], torch.full((3,), 240 / 255), atol=1e-5)
    assert img[0, 2, 112] > 0.7 and img[0, 221, 112] > 0.7


def test_pix3d_prefers_binvox_and_reports_bad_input(tmp_path):
    root = _pix3d_root(tmp_path, with_binvox=True)
    s = Pix3DDataset(root)[0]
    assert s["voxels"].sum() == 1 and s["voxels"][5, 5, 5] == 1
    ann = json.loads((root / "pix3d.json").read_text())
    ann[0]["img"] = "../../etc/passwd"
    (root / "pix3d.json").write_text(json.dumps(ann))
    with pytest.raises(P2VError, match=r"pix3d\.json: annotation 0: 'img'.*escapes the data root"):
        Pix3DDataset(root)
    ann[0]["img"] = "img/chair/missing.png"
    (root / "pix3d.json").write_text(json.dumps(ann))
    with pytest.raises(P2VError, match="no usable images"), pytest.warns(UserWarning, match="missing files"):
        Pix3DDataset(root)
    ann[0]["bbox"] = [10, 10, 5, 20]
    (root / "pix3d.json").write_text(json.dumps(ann))
    with pytest.raises(P2VError, match="annotation 0: 'bbox'"):
        Pix3DDataset(root)


# ---------------------------------------------------------------- image folders


def _photo(w=300, h=200, bg=(250, 250, 250), noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float64)
    img[:] = bg
    img += rng.normal(0, noise, img.shape) if noise else 0
    img[60:140, 100:160] = [40, 90, 200]  # object: bbox x 100..160, y 60..140 (80 px tall)
    return np.clip(img, 0, 255).astype(np.uint8)


def _rgba(rgb, alpha=None):
    a = np.full(rgb.shape[:2], 255, np.uint8) if alpha is None else alpha
    return np.concatenate([rgb, a[..., None]], -1)


def test_prepare_views_uniform_background_fill_and_cameras():
    rgb = _photo(noise=2.0)
    K = np.array([[300.0, 0, 150], [0, 300, 100], [0, 0, 1]])
    R, t = look_at(np.array([0.0, 0.0, -3.0]))
    cams = Cameras(torch.tensor(K)[None].float(), torch.tensor(R)[None].float(), torch.tensor(t)[None].float(), torch.tensor([[300.0, 200.0]]))
    x, out, info = prepare_views([_rgba(rgb)], cams, mask_mode="auto")
    v = info["views"][0]
    assert v["mask_mode"] == "uniform" and v["bbox"] == [100, 60, 160, 140]
    assert v["object_fraction"] == pytest.approx(0.75, abs=0.02)
    assert x.shape == (1, 3, 224, 224)
    img = x[0] * 0.5 + 0.5
    assert torch.allclose(img[:, 3, 3], torch.full((3,), 240 / 255), atol=1e-5)
    # A world point that projects onto the object in the photo projects onto it after prepare.
    pix = torch.tensor([[130.0, 100.0]])  # inside the object
    ray = torch.linalg.solve(torch.tensor(K).float(), torch.tensor([130.0, 100.0, 1.0]))
    X = torch.tensor(R).float().T @ (ray * 2.0 - torch.tensor(t).float())
    uv0, _ = cams.project(X[None, None])
    assert torch.allclose(uv0[0], pix, atol=1e-3)
    uv, _ = out.project(X[None, None])
    u, vv = uv[0, 0].tolist()
    assert img[2, int(vv), int(u)] > 0.7 and img[0, int(vv), int(u)] < 0.25
    box = v["crop"]
    assert torch.allclose(uv[0], (uv0[0] - torch.tensor(box[:2]).float()) * 224 / box[2], atol=1e-3)


def test_prepare_views_alpha_none_and_grabcut():
    rgb = _photo()
    alpha = np.zeros((200, 300), np.uint8)
    alpha[60:140, 100:160] = 255
    _, _, info = prepare_views([_rgba(rgb, alpha)])
    assert info["views"][0]["mask_mode"] == "alpha"
    noisy = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    x, _, info = prepare_views([_rgba(noisy)])
    assert info["views"][0]["mask_mode"] == "none" and "whole image" in info["views"][0]["note"]
    img = x[0] * 0.5 + 0.5  # whole image, padded top and bottom with background
    assert torch.allclose(img[:, 2, 112], torch.full((3,), 240 / 255), atol=1e-5)
    with pytest.raises(P2VError, match="no transparency"):
        prepare_views([_rgba(rgb)], mask_mode="alpha", names=["a.jpg"])
    with pytest.raises(P2VError, match=r"not one colour"):
        prepare_views([_rgba(noisy)], mask_mode="uniform")
    gc_bg = _photo(bg=(120, 160, 90), noise=12.0)
    _, _, info = prepare_views([_rgba(gc_bg)], mask_mode="grabcut")
    x0, y0, x1, y1 = info["views"][0]["bbox"]
    assert abs(x0 - 100) <= 3 and abs(x1 - 160) <= 3 and abs(y0 - 60) <= 3 and abs(y1 - 140) <= 3


def _cam_entry(name, **kw):
    R, t = look_at(np.array([0.0, 0.5, 2.0]))
    e = {"image": name, "K": [[200, 0, 150], [0, 200, 100], [0, 0, 1]], "R": R.tolist(), "t": t.tolist(), "width": 300, "height": 200}
    e.update(kw)
    return e


def test_image_folder_source_with_cameras(tmp_path):
    for n in ("b.png", "a.png"):
        Image.fromarray(_photo()).save(tmp_path / n)
    (tmp_path / "cameras.json").write_text(json.dumps({"cameras": [_cam_entry("a.png"), _cam_entry("images/b.png")]}))
    src = ImageFolderSource(tmp_path)
    assert src.names == ["a.png", "b.png"] and src.cameras_file.name == "cameras.json"
    x, cams, info = src.prepare()
    assert x.shape == (2, 3, 224, 224) and cams.K.shape == (2, 3, 3) and cams.size[0].tolist() == [224, 224]
    assert ImageFolderSource(tmp_path, use_cameras=False).cameras() is None


@pytest.mark.parametrize(
    "entries,match",
    [
        ([_cam_entry("a.png")], r"1 camera entries for 2 images.*no entry for 1 of 2 images \(b\.png\)"),
        ([_cam_entry("a.png"), _cam_entry("b.png"), _cam_entry("c.png")], r"entries name no given image \(c\.png\)"),
        ([_cam_entry("a.png"), _cam_entry("b.png", t=[0, float("nan"), 1])], r"cameras\[1\] \('b\.png'\): t contains NaN"),
        ([_cam_entry("a.png"), _cam_entry("b.png", R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]])], r"cameras\[1\] \('b\.png'\): R is a reflection"),
        ([_cam_entry("a.png", R=[[1.01, 0, 0], [0, 1, 0], [0, 0, 1]]), _cam_entry("b.png")], r"cameras\[0\] \('a\.png'\): R is not a rotation"),
        ([_cam_entry("a.png", K=[[-200, 0, 150], [0, 200, 100], [0, 0, 1]]), _cam_entry("b.png")], r"cameras\[0\] \('a\.png'\): focal lengths must be positive"),
        ([_cam_entry("a.png", K=[[0, 0, 150], [0, 200, 100], [0, 0, 1]]), _cam_entry("b.png")], r"focal lengths must be positive"),
        ([_cam_entry("a.png"), _cam_entry("a.png")], r"cameras\[1\] \('a\.png'\): image name appears twice"),
        ([_cam_entry("a.png", width=0), _cam_entry("b.png")], r"image size must be positive"),
    ],
)
def test_cameras_json_errors(tmp_path, entries, match):
    p = tmp_path / "cameras.json"
    p.write_text(json.dumps({"cameras": entries}))
    with pytest.raises(P2VError, match=r"cameras\.json: .*" + match):
        read_cameras_json(p, ["a.png", "b.png"])


def test_cameras_rescaled_to_downscaled_image(tmp_path):
    Image.fromarray(_photo(150, 100)).save(tmp_path / "a.png")
    (tmp_path / "cameras.json").write_text(json.dumps({"cameras": [_cam_entry("a.png")]}))
    with pytest.warns(UserWarning, match="rescaled from 300x200"):
        cams = ImageFolderSource(tmp_path).cameras()
    assert cams.K[0, 0, 0] == pytest.approx(100) and cams.K[0, 0, 2] == pytest.approx(75)
    (tmp_path / "cameras.json").write_text(json.dumps({"cameras": [_cam_entry("a.png", width=100, height=100)]}))
    with pytest.raises(P2VError, match="is for a 100x100 image, but the image is 150x100"):
        ImageFolderSource(tmp_path).cameras()


# ---------------------------------------------------------------- voxelization


def test_voxelize_cube_and_sphere(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(0.49, 0.49, 0.49)).export(tmp_path / "cube.obj")
    occ, grid = voxelize_mesh(tmp_path / "cube.obj", 32)
    assert grid == GridPlacement(32) and occ.mean() == pytest.approx(16**3 / 32**3)
    assert occ[8:24, 8:24, 8:24].all() and occ.sum() == 16**3
    surf, _ = voxelize_mesh(tmp_path / "cube.obj", 32, fill="none")
    assert surf.sum() == 16**3 - 14**3
    ray, _ = voxelize_mesh(tmp_path / "cube.obj", 32, fill="raycast")
    assert np.array_equal(ray, occ)
    trimesh.creation.icosphere(subdivisions=4, radius=0.4).export(tmp_path / "sphere.ply")
    occ, _ = voxelize_mesh(tmp_path / "sphere.ply", 64)
    sphere = 4 / 3 * math.pi * 0.4**3
    assert sphere < occ.mean() < sphere * 1.12
    c = GridPlacement(64).centers().numpy()
    assert occ[np.linalg.norm(c, axis=-1) < 0.38].all() and not occ[np.linalg.norm(c, axis=-1) > 0.43].any()


def test_voxelize_fit_and_normalize_placements(tmp_path):
    import trimesh

    m = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    m.apply_translation([3.0, 0.0, 0.0])
    m.export(tmp_path / "box.off")
    occ, grid = voxelize_mesh(tmp_path / "box.off", 32, "fit")
    assert np.allclose(grid.translate, (2.0, -0.5, -0.25)) and grid.scale == pytest.approx(2.0, rel=1e-5)
    assert occ.any(axis=(1, 2)).all() and occ.any(axis=(0, 2)).sum() == 16 and occ.any(axis=(0, 1)).sum() == 8
    occ, grid = voxelize_mesh(tmp_path / "box.off", 32, "normalize")
    diag = math.sqrt(2**2 + 1 + 0.25)
    assert grid.scale == pytest.approx(diag) and np.allclose(np.asarray(grid.translate) + diag / 2, (3, 0, 0))
    assert occ.any(axis=(1, 2)).sum() == pytest.approx(32 * 2 / diag, abs=1.01)


def test_voxelize_command_writes_binvox(tmp_path, capsys):
    import trimesh

    from p2v.cli import main

    for d in ("a", "b"):
        (tmp_path / "in" / d).mkdir(parents=True)
        trimesh.creation.box(extents=(0.49, 0.49, 0.49)).export(tmp_path / "in" / d / "model.obj")
    rc = main(["voxelize", str(tmp_path / "in/a/model.obj"), str(tmp_path / "in/b/model.obj"), "-r", "32", "16", "--out", str(tmp_path / "out"), "--placement", "unit"])
    assert rc == 0
    occ, grid = read_binvox(tmp_path / "out/a/model_32.binvox")
    assert occ.sum() == 16**3 and grid == GridPlacement(32)
    assert read_binvox(tmp_path / "out/b/model_16.binvox")[0].sum() == 8**3
    assert not list((tmp_path / "out").rglob("*.tmp*"))
    rc = main(["voxelize", str(tmp_path / "in/a/model.obj"), "--normalize"])
    assert rc == 0 and (tmp_path / "in/a/model_32.binvox").is_file()


def test_voxelize_corrupt_mesh(tmp_path, capsys):
    from p2v.cli import main

    (tmp_path / "bad.obj").write_text("this is not\na mesh at all\n")
    with pytest.raises(P2VError, match=r"bad\.obj: .*no triangles"):
        voxelize_mesh(tmp_path / "bad.obj", 32)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n" + b"\x00" * 7)
    with pytest.raises(P2VError, match=r"bad\.ply"):
        voxelize_mesh(tmp_path / "bad.ply", 32)
    (tmp_path / "empty.off").write_bytes(b"")
    with pytest.raises(P2VError, match="empty"):
        voxelize_mesh(tmp_path / "empty.off", 32)
    assert main(["voxelize", str(tmp_path / "bad.obj")]) == 2
    assert "bad.obj" in capsys.readouterr().err


@pytest.mark.parametrize("train,clamp", [(False, False), (True, False), (True, True)])
def test_fast_pipeline_equals_step_by_step_reference(train, clamp):
    from p2v.data.augment import preprocess_views_reference, sample_params

    rng = np.random.default_rng(4)
    v = rng.integers(0, 256, (3, 137, 137, 4), dtype=np.uint8)
    v[..., 3] = np.where(rng.random((3, 137, 137)) < 0.3, 0, v[..., 3])
    cfg = Preprocess(train=train, clamp=clamp)
    for _ in range(3):
        p = sample_params(cfg, 3, rng)
        fast, geo = preprocess_views(v, cfg, params=p)
        ref = preprocess_views_reference(v, cfg, p)
        assert fast.shape == ref.shape == (3, 3, 224, 224)
        assert (fast - ref).abs().max() < 1e-4
        assert geo.flipped.tolist() == list(p.flips)
