"""The user's own masks (``--masks DIR``): matching files to images, reading them, what goes wrong.

Covered: the matching rules (same name, same stem with another extension, COLMAP's
``<name>.png``, hidden files skipped, a missing mask named), the reading rules (any non-zero
pixel is object, a cut-out's alpha, a mask of another size with the same aspect resized, of
another aspect refused, an empty one refused, a mask of the stored grid of an EXIF-rotated
photo turned with it), the views the masks make (``mask_mode`` ``file``, the crop around the
mask, the silhouettes returned with the images), COLMAP's feature masks from the files, and
the commands' one-line errors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from p2v.cli import main
from p2v.data.folder import load_views, prepare_views
from p2v.data.images import find_mask_file, read_mask
from p2v.errors import P2VError


def _photo(w: int = 160, h: int = 120, box=(50, 30, 110, 90), bg=(235, 232, 228)) -> np.ndarray:
    """A textured block on a uniform background, ``(h, w, 3)`` uint8."""
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = bg
    x0, y0, x1, y1 = box
    yy, xx = np.mgrid[y0:y1, x0:x1]
    rgb[y0:y1, x0:x1] = np.stack([(xx * 7) % 200, (yy * 5) % 200, np.full_like(xx, 60)], -1)
    return rgb


def _mask(w: int = 160, h: int = 120, box=(50, 30, 110, 90), value: int = 255) -> np.ndarray:
    m = np.zeros((h, w), np.uint8)
    x0, y0, x1, y1 = box
    m[y0:y1, x0:x1] = value
    return m


# ---------------------------------------------------------------- matching


def test_mask_files_are_matched_by_name_then_stem_then_colmap_name(tmp_path):
    masks = tmp_path / "masks"
    masks.mkdir()
    for n in ("a.png", "b.png", "c.jpg.png", ".d.png", "d.jpg"):
        Image.fromarray(_mask()).save(masks / n)
    assert find_mask_file(masks, tmp_path / "a.png").name == "a.png"  # the same name
    assert find_mask_file(masks, tmp_path / "b.jpg").name == "b.png"  # the same stem
    assert find_mask_file(masks, tmp_path / "c.jpg").name == "c.jpg.png"  # COLMAP's convention
    assert find_mask_file(masks, tmp_path / "d.jpg").name == "d.jpg"  # hidden ._d.png skipped, the same name wins
    with pytest.raises(P2VError, match=r"masks: no mask for e\.jpg \(looked for e\.jpg, e\.\* and e\.jpg\.png\)"):
        find_mask_file(masks, tmp_path / "e.jpg")
    with pytest.raises(P2VError, match="mask folder not found"):
        find_mask_file(tmp_path / "nope", tmp_path / "a.png")


# ---------------------------------------------------------------- reading


def test_any_non_zero_pixel_is_object_and_cutouts_use_alpha(tmp_path):
    Image.fromarray(_mask(value=1)).save(tmp_path / "one.png")  # a label image: 1 is object
    m = read_mask(tmp_path / "one.png", (160, 120))
    assert m.dtype == np.uint8 and m.shape == (120, 160)
    assert m[60, 80] == 255 and m[5, 5] == 0 and int((m == 255).sum()) == 60 * 60
    rgba = np.zeros((120, 160, 4), np.uint8)
    rgba[..., :3] = 200  # colour everywhere, but only the block is opaque
    rgba[30:90, 50:110, 3] = 255
    Image.fromarray(rgba).save(tmp_path / "cut.png")
    assert int((read_mask(tmp_path / "cut.png", (160, 120)) == 255).sum()) == 60 * 60


def test_mask_of_another_size_resized_only_with_the_same_aspect(tmp_path):
    Image.fromarray(_mask(320, 240, (100, 60, 220, 180))).save(tmp_path / "big.png")
    m = read_mask(tmp_path / "big.png", (160, 120), image_name="a.jpg")
    assert m.shape == (120, 160) and int((m >= 128).sum()) == 60 * 60
    Image.fromarray(_mask(200, 120)).save(tmp_path / "wide.png")
    with pytest.raises(P2VError, match=r"wide\.png: mask is 200x120 pixels but a\.jpg is 160x120 \(another aspect ratio\)") as e:
        read_mask(tmp_path / "wide.png", (160, 120), image_name="a.jpg")
    assert "\n" not in str(e.value)


def test_empty_mask_refused(tmp_path):
    Image.fromarray(np.zeros((120, 160), np.uint8)).save(tmp_path / "e.png")
    with pytest.raises(P2VError, match=r"e\.png: mask of a\.jpg is empty"):
        read_mask(tmp_path / "e.png", (160, 120), image_name="a.jpg")


def test_mask_of_the_stored_grid_turns_with_the_exif_orientation(tmp_path):
    stored = _photo(160, 120)
    img = Image.fromarray(stored)
    exif = img.getexif()
    exif[0x0112] = 6  # shown turned by 90° clockwise: 120 x 160
    img.save(tmp_path / "r.jpg", exif=exif, quality=95)
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.fromarray(_mask(160, 120, (0, 0, 40, 120))).save(masks / "r.png")  # the left strip of the stored grid
    (view,) = load_views([tmp_path / "r.jpg"], masks=masks)
    assert view.rgba.shape == (160, 120, 4) and view.original_size == (120, 160)
    a = view.rgba[..., 3]
    assert a[:40].min() == 255 and a[41:].max() == 0  # the stored left strip is now the top strip


# ---------------------------------------------------------------- the views they make


def test_file_masks_make_the_views_and_their_silhouettes(tmp_path):
    for n in ("a", "b"):
        Image.fromarray(_photo(bg=(90, 140, 60))).save(tmp_path / f"{n}.jpg", quality=95)  # a background no rule would find
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.fromarray(_mask()).save(masks / "a.png")
    Image.fromarray(_mask(box=(60, 40, 100, 80))).save(masks / "b.png")
    views = load_views(sorted(tmp_path.glob("*.jpg")), masks=masks)
    x, cams, info, sil = prepare_views(views, mask_mode="file", return_masks=True)
    assert x.shape == (2, 3, 224, 224) and cams is None and sil.shape == (2, 1, 224, 224)
    a, b = info["views"]
    assert a["mask_mode"] == b["mask_mode"] == "file" and Path(a["mask_file"]).name == "a.png"
    assert a["bbox"] == [50, 30, 110, 90] and b["bbox"] == [60, 40, 100, 80]
    assert a["object_fraction"] == pytest.approx(0.75, abs=0.02)
    # The silhouette fills the centre 75 % of the crop: 168 of 224 pixels a side.
    assert float(sil[0, 0].sum()) == pytest.approx(168 * 168, rel=0.03)
    assert float(sil[0, 0, 112, 112]) == 1.0 and float(sil[0, 0, 5, 5]) == 0.0
    # Outside the mask the view is the uniform test background (240), whatever the photo has there.
    img = x[0] * 0.5 + 0.5
    assert torch_allclose(img[:, 4, 4], 240 / 255)


def torch_allclose(t, value: float) -> bool:
    return bool(((t - value).abs() < 1e-5).all())


def test_colmap_copies_get_the_file_masks(tmp_path):
    from calib.colmap import ColmapOptions, _prepare_images

    for n in ("a", "b"):
        Image.fromarray(_photo()).save(tmp_path / f"{n}.jpg", quality=95)
    masks = tmp_path / "masks"
    masks.mkdir()
    for n in ("a", "b"):
        Image.fromarray(_mask()).save(masks / f"{n}.png")
    work = tmp_path / "work"
    names, size, original, source = _prepare_images(sorted(tmp_path.glob("*.jpg")), work, ColmapOptions(masks_dir=str(masks)))
    assert names == ["a.png", "b.png"] and size == original == (160, 120) and source == "file"
    m = np.asarray(Image.open(work / "masks" / "a.png.png"))
    assert m[60, 80] == 255 and m[30, 80] == 0 and m[32, 80] == 255  # eroded by 2 pixels
    assert int((m > 0).sum()) == 56 * 56
    with pytest.raises(P2VError, match=r"no mask for c\.jpg"):
        Image.fromarray(_photo()).save(tmp_path / "c.jpg")
        _prepare_images(sorted(tmp_path.glob("*.jpg")), tmp_path / "work2", ColmapOptions(masks_dir=str(masks)))


# ---------------------------------------------------------------- the commands


@pytest.mark.parametrize("command", ["reconstruct", "poses"])
def test_commands_say_which_mask_is_missing_in_one_line(tmp_path, capsys, command, checkpoints):
    for n in ("a", "b"):
        Image.fromarray(_photo()).save(tmp_path / f"{n}.png")
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.fromarray(_mask()).save(masks / "a.png")
    extra = ["--model", str(checkpoints["uncalibrated"])] + (["--method", "shape"] if command == "poses" else [])
    rc = main([command, str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--masks", str(masks), "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "b.png" in err and "no mask" in err and "Traceback" not in err


def test_reconstruct_uses_the_file_masks(tmp_path, checkpoints):
    """What ``p2v reconstruct --masks DIR`` runs (the self-assessment left out: it is not what this tests)."""
    from p2v.api import reconstruct

    Image.fromarray(_photo(bg=(90, 140, 60))).save(tmp_path / "a.jpg", quality=95)
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.fromarray(_mask(box=(60, 40, 100, 80))).save(masks / "a.png")
    rec = reconstruct([tmp_path / "a.jpg"], masks=masks, model=checkpoints["uncalibrated"], assess=False)
    view = rec.report["mask"]["views"][0]
    assert view["bbox"] == [60, 40, 100, 80]  # the mask's box, not the photo's block (50..110)
    assert view["mask_mode"] == "file"
