"""Phone-size photos: decoded at the working size, reconstructed as the same photo downscaled by hand.

A synthetic 4000 × 3000 JPEG (an example render enlarged onto a uniform, slightly noisy
background: what a product photo looks like) stands in for a 48-megapixel phone photo, small
enough to keep the tests fast. Covered: JPEG draft decoding (the decoder never produces the
full-size array), EXIF orientation at the working size, cameras for the full-size photo
scaled without a warning, the crop of a small object re-decoded finer, COLMAP's copies and
the reconstruction against a hand-downscaled copy.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from p2v.data.folder import load_views, prepare_views
from p2v.data.images import WORK_SIDE, read_image

EXAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample" / "ShapeNetRenderingHR" / "02958343"


def make_photo(path: Path, size=(4000, 3000), object_side: float = 0.6, seed: int = 0, view: int = 0, exif_orientation: int | None = None) -> Path:
    """A JPEG of ``size`` with view ``view`` of the example car enlarged to ``object_side`` of the height."""
    render = Image.open(sorted(EXAMPLE.glob("*/rendering/*.png"))[view]).convert("RGBA")
    w, h = size
    side = int(object_side * h)
    canvas = Image.new("RGBA", (w, h), (235, 232, 228, 255))
    canvas.alpha_composite(render.resize((side, side), Image.Resampling.BICUBIC), ((w - side) // 2, (h - side) // 2))
    noise = np.random.default_rng(seed).normal(0, 2.0, (256, 256, 3)).astype(np.int16)
    rgb = np.asarray(canvas.convert("RGB")).astype(np.int16) + np.tile(noise, (h // 256 + 1, w // 256 + 1, 1))[:h, :w]
    img = Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8))
    kw = {}
    if exif_orientation is not None:
        exif = img.getexif()
        exif[0x0112] = exif_orientation
        kw["exif"] = exif
    img.save(path, quality=92, **kw)
    return path


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Two 4000 × 3000 photos and the same two downscaled by hand (full decode, Lanczos) to 1024 px."""
    d = tmp_path_factory.mktemp("photos")
    big, hand = [], []
    for v in range(2):
        p = make_photo(d / f"photo_{v}.jpg", seed=v, view=v)
        q = d / "hand" / f"photo_{v}.png"
        q.parent.mkdir(exist_ok=True)
        Image.open(p).convert("RGB").resize((1024, 768), Image.Resampling.LANCZOS).save(q)
        big.append(p)
        hand.append(q)
    return big, hand


def test_jpeg_is_draft_decoded_to_the_working_size(photos):
    big, hand = photos
    im = read_image(big[0], max_side=WORK_SIDE)
    assert im.original_size == (4000, 3000) and im.size == (1024, 768) and im.rgba.shape == (768, 1024, 4)
    # The decoder itself reduced the image (DCT scaling to 1/2): no 4000 x 3000 array existed.
    assert im.decoded_size == (2000, 1500)
    assert im.scale == (pytest.approx(0.256), pytest.approx(0.256))
    ref = np.asarray(Image.open(hand[0]).convert("RGB")).astype(int)
    diff = np.abs(im.rgba[..., :3].astype(int) - ref)
    assert diff.mean() < 1.5 and np.percentile(diff, 99) < 8


def test_exif_rotated_photo_at_the_working_size(tmp_path):
    p = make_photo(tmp_path / "r.jpg", size=(2000, 1500), exif_orientation=6)
    im = read_image(p, max_side=WORK_SIDE)
    assert im.orientation == 6 and im.original_size == (1500, 2000) and im.size == (768, 1024)
    full = np.asarray(Image.open(p).convert("RGB").transpose(Image.Transpose.ROTATE_270).resize((768, 1024), Image.Resampling.BOX)).astype(int)
    assert np.abs(im.rgba[..., :3].astype(int) - full).mean() < 1.5


def test_cameras_of_the_full_size_photo_scaled_without_a_warning(photos):
    from calib.cameras import Cameras

    big, _ = photos
    K = torch.tensor([[[3200.0, 0, 2000], [0, 3200, 1500], [0, 0, 1]]])
    cams = Cameras(K, torch.eye(3)[None], torch.tensor([[0.0, 0, 2.5]]), torch.tensor([[4000.0, 3000.0]]))
    views = load_views(big[:1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, out, info = prepare_views(views, cams)
        _, out_arr, _ = prepare_views([views[0].rgba], cams)  # the bare array: the working size is recognised
    left, _, side, _ = info["views"][0]["crop"]
    s = 1024 / 4000 * 224 / side
    assert out.K[0, 0, 0].item() == pytest.approx(3200 * s, rel=1e-5)
    assert out.K[0, 0, 2].item() == pytest.approx((2000 * 1024 / 4000 - left) * 224 / side, rel=1e-5)
    assert torch.allclose(out.K, out_arr.K)


def test_small_object_crop_is_decoded_finer(tmp_path):
    p = make_photo(tmp_path / "small.jpg", object_side=0.08)  # 240 px in the photo, 61 in the working image
    (view,) = load_views([p])
    x, _, info = prepare_views([view])
    v = info["views"][0]
    # 67 working pixels a side; the file has 3.9 times as many: decoded at the integer 3x (201 px).
    assert v["crop"][2] == 67 and v["crop_decoded_at"] == [201, 201]
    # The same crop from the full-size photo, straight to 224: the finer crop is close to it,
    # the working image's crop (upsampled) is not as close.
    left, top, side, _ = v["crop"]
    full = Image.open(p).convert("RGB")
    k = 4000 / 1024
    ref = np.asarray(full.resize((224, 224), Image.Resampling.BOX, box=(left * k, top * k, (left + side) * k, (top + side) * k))).astype(np.float32) / 255
    fine = (x[0] * 0.5 + 0.5).permute(1, 2, 0).numpy()
    coarse_x, _, _ = prepare_views([view.rgba])
    coarse = (coarse_x[0] * 0.5 + 0.5).permute(1, 2, 0).numpy()
    inside = np.zeros((224, 224), bool)
    inside[60:164, 60:164] = True  # the object's middle, away from the masked edge
    err_fine = np.abs(fine - ref)[inside].mean()
    err_coarse = np.abs(coarse - ref)[inside].mean()
    assert err_fine < 0.7 * err_coarse, (err_fine, err_coarse)


def test_colmap_works_on_bounded_copies(photos):
    import tempfile

    from calib.colmap import ColmapOptions, _prepare_images

    big, _ = photos
    with tempfile.TemporaryDirectory() as d:
        names, size, original, source = _prepare_images(big, Path(d) / "w", ColmapOptions())
        assert names == ["photo_0.png", "photo_1.png"] and size == (1600, 1200) and original == (4000, 3000) and source is None
        assert Image.open(Path(d) / "w" / "images" / "photo_0.png").size == (1600, 1200)


def test_reconstruction_matches_the_hand_downscaled_photos(photos):
    """The bundled Pix2Vox++/F on the big photos and on the 1024-px copies: the same object (IoU >= 0.95)."""
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.metrics import iou
    from p2v.reconstruct import reconstruct_uncalibrated

    big, hand = photos
    xb, _, ib = prepare_views(load_views(big))
    xh, _, ih = prepare_views(load_views(hand))
    assert [v["crop"] for v in ib["views"]] == [v["crop"] for v in ih["views"]]
    assert (xb - xh).abs().mean() < 0.02  # the network inputs differ by well under a grey level on average
    net, _ = load_checkpoint(resolve_model(None, "uncalibrated"))
    pb = reconstruct_uncalibrated(net, xb).probabilities
    ph = reconstruct_uncalibrated(net, xh).probabilities
    assert (pb >= 0.3).sum() > 500  # a car, not an empty grid
    assert float(iou(torch.from_numpy(pb), torch.from_numpy(ph >= 0.3), [0.3])) >= 0.95


def test_colmap_on_jpeg_photos_with_mask_files(tmp_path):
    """12 views of a procedural car as 1536² JPEGs on a uniform background, with mask files:
    COLMAP on 768² copies, features inside the masks, cameras scaled back to 1536² (0.05° measured)."""
    pytest.importorskip("pycolmap")
    from test_calib import render_views

    from calib.align import align_cameras
    from calib.colmap import ColmapOptions, estimate_poses

    _, images, gt = render_views(tmp_path, "car", 4)
    (tmp_path / "jpg").mkdir()
    (tmp_path / "masks").mkdir()
    for v, im in enumerate(images):
        bg = Image.new("RGBA", (512, 512), (235, 232, 228, 255))
        bg.alpha_composite(Image.fromarray(im))
        bg.convert("RGB").resize((1536, 1536), Image.Resampling.BICUBIC).save(tmp_path / "jpg" / f"{v:02d}.jpg", quality=92)
        Image.fromarray(((im[..., 3] >= 128) * 255).astype(np.uint8)).save(tmp_path / "masks" / f"{v:02d}.png")  # 512²: resized
    res = estimate_poses(sorted((tmp_path / "jpg").glob("*.jpg")), tmp_path / "out", ColmapOptions(num_threads=1, max_image_size=768, masks_dir=str(tmp_path / "masks")))
    assert res.registered == [f"{v:02d}.jpg" for v in range(12)]  # the photos' own names, not COLMAP's 00.png
    rep = res.report
    assert rep["image_size"] == [1536, 1536] and rep["colmap_image_size"] == [768, 768] and rep["mask_source"] == "file"
    assert res.cameras.size[0].tolist() == [1536, 1536]
    _, _, err = align_cameras(res.cameras.to(torch.float64), gt.resized(1536, 1536).to(torch.float64))
    assert err["median_rotation_deg"] < 0.5 and err["median_focal_pct"] < 2.0, err
    from calib.conversions import read_cameras_json

    written, names = read_cameras_json(tmp_path / "out" / "cameras.json")
    assert names == res.registered and written.size[0].tolist() == [1536, 1536]


def test_sift_threads_bounded_by_memory_for_large_copies():
    """One 1600 × 1200 copy upsampled once needs ~590 MB in SIFT: one at a time within 1 GB; small images keep every thread."""
    from calib.colmap import ColmapOptions, _extraction_threads

    assert _extraction_threads((1600, 1200), ColmapOptions(num_threads=16)) == 1
    assert _extraction_threads((1024, 768), ColmapOptions(num_threads=16)) == 4
    assert _extraction_threads((137, 137), ColmapOptions(num_threads=16)) == 16
    assert _extraction_threads((1600, 1200), ColmapOptions(num_threads=16, extraction_memory_mb=0)) == 16
    assert _extraction_threads((1600, 1200), ColmapOptions(num_threads=16, first_octave=0)) == 6
