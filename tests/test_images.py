"""p2v.data.images: every kind of file a user may hand us.

CATALOGUE (one test per case; files are generated in tmp_path with Pillow):

  modes       RGBA PNG, RGB PNG, RGB PNG with a tRNS colour key (-> alpha), grayscale L PNG, LA PNG, palette P PNG, palette P PNG with
              transparency (-> alpha), PA, 1-bit, 16-bit grayscale PNG (I;16, scaled to 8 bit),
              32-bit I TIFF, float F TIFF, CMYK JPEG
  orientation EXIF-rotated JPEG (Orientation 6 and 3), and apply_exif=False keeps the stored grid
  sizes      tiny (31 px side) -> P2VError, exactly 32 px ok, huge (9000 x 80) -> downscaled to
             4096 with a warning, over MAX_SIDE (header only) -> P2VError
  broken     zero-byte .png, truncated PNG, truncated JPEG, text file named .png, random bytes
             named .jpg, missing file, a folder passed as an image
  listing    folder expansion (sorted, case-insensitive extensions, hidden and non-image files
             skipped), explicit files kept in order, duplicates dropped, empty list, folder
             without images, missing path, non-image extension
"""

import struct
import warnings
import zlib

import numpy as np
import pytest
from PIL import Image

from p2v.data.images import DOWNSCALE_TO, MAX_SIDE, ImageTooLargeWarning, list_images, load_image
from p2v.errors import P2VError


def _gradient(w=40, h=36):
    x = np.linspace(0, 255, w)[None, :].repeat(h, 0)
    y = np.linspace(0, 255, h)[:, None].repeat(w, 1)
    return np.stack([x, y, 255 - x], -1).astype(np.uint8)


# ---------------------------------------------------------------- modes


def test_rgba_png_is_kept_exactly(tmp_path):
    a = np.zeros((36, 40, 4), np.uint8)
    a[..., :3] = _gradient()
    a[..., 3] = np.arange(40, dtype=np.uint8)[None] * 6
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (36, 40, 4)
    assert np.array_equal(out, a)


def test_rgb_png_gets_opaque_alpha(tmp_path):
    Image.fromarray(_gradient()).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert np.array_equal(out[..., :3], _gradient()) and (out[..., 3] == 255).all()


def test_rgb_png_with_colour_key_transparency(tmp_path):
    a = _gradient()
    a[:5] = 0
    Image.fromarray(a).save(tmp_path / "k.png", transparency=(0, 0, 0))
    out = load_image(tmp_path / "k.png")
    assert (out[:5, :, 3] == 0).all() and (out[10:, 1:, 3] == 255).all()


def test_grayscale_png(tmp_path):
    g = _gradient()[..., 0]
    Image.fromarray(g, "L").save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    assert all(np.array_equal(out[..., c], g) for c in range(3)) and (out[..., 3] == 255).all()


def test_grayscale_alpha_png(tmp_path):
    la = np.stack([_gradient()[..., 0], np.full((36, 40), 7, np.uint8)], -1)
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    out = load_image(tmp_path / "la.png")
    assert np.array_equal(out[..., 0], la[..., 0]) and (out[..., 3] == 7).all()


def test_palette_png(tmp_path):
    img = Image.fromarray(_gradient()).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    img.save(tmp_path / "p.png")
    expected = np.asarray(img.convert("RGB"))
    out = load_image(tmp_path / "p.png")
    assert np.array_equal(out[..., :3], expected) and (out[..., 3] == 255).all()


def test_palette_png_with_transparency_becomes_alpha(tmp_path):
    idx = np.zeros((36, 40), np.uint8)
    idx[10:20, 10:30] = 1
    img = Image.fromarray(idx, "P")
    img.putpalette([0, 0, 0, 200, 30, 40] + [0] * 762)
    img.save(tmp_path / "pt.png", transparency=0)
    out = load_image(tmp_path / "pt.png")
    assert (out[idx == 0, 3] == 0).all() and (out[idx == 1, 3] == 255).all()
    assert (out[idx == 1, :3] == [200, 30, 40]).all()


def test_palette_alpha_mode(tmp_path):
    idx = np.zeros((36, 40), np.uint8)
    idx[5:9] = 1
    img = Image.fromarray(idx, "P")
    img.putpalette([10, 20, 30, 90, 80, 70] + [0] * 762)
    img.info["transparency"] = bytes([0, 255])
    pa = img.convert("PA")
    assert pa.mode == "PA"
    out = _to_rgba_of(pa)
    assert (out[idx == 0, 3] == 0).all() and (out[idx == 1, :3] == [90, 80, 70]).all()


def _to_rgba_of(img):
    from p2v.data.images import _to_rgba

    return _to_rgba(img)


def test_one_bit_png(tmp_path):
    b = np.zeros((36, 40), bool)
    b[:, 20:] = True
    Image.fromarray(b).save(tmp_path / "b.png")
    out = load_image(tmp_path / "b.png")
    assert (out[:, 20:, :3] == 255).all() and (out[:, :20, :3] == 0).all()


def test_sixteen_bit_png_scaled_to_eight_bit(tmp_path):
    v = np.linspace(0, 65535, 40).round().astype(np.uint16)[None].repeat(36, 0)
    Image.fromarray(v).save(tmp_path / "16.png")
    assert Image.open(tmp_path / "16.png").mode.startswith("I")
    out = load_image(tmp_path / "16.png")
    assert out[0, 0, 0] == 0 and out[0, -1, 0] == 255
    assert np.abs(out[0, :, 0].astype(int) - np.round(v[0] / 257)).max() <= 1


def test_sixteen_bit_png_with_colour_key(tmp_path):
    v = np.full((36, 40), 40000, np.uint16)
    v[:4] = 7
    Image.fromarray(v).save(tmp_path / "k16.png", transparency=7)
    out = load_image(tmp_path / "k16.png")
    assert (out[:4, :, 3] == 0).all() and (out[4:, :, 3] == 255).all() and out[10, 10, 0] == round(40000 / 257)


def test_int32_tiff_read_as_sixteen_bit(tmp_path):
    v = (np.arange(40, dtype=np.int32) * 1000)[None].repeat(36, 0)
    Image.fromarray(v, "I").save(tmp_path / "i.tif")
    out = load_image(tmp_path / "i.tif")
    assert out[0, 1, 0] == round(1000 / 257) and out[0, 39, 0] == round(39000 / 257)


def test_float_tiff(tmp_path):
    f = np.linspace(0, 1, 40, dtype=np.float32)[None].repeat(36, 0)
    Image.fromarray(f, "F").save(tmp_path / "f.tif")
    out = load_image(tmp_path / "f.tif")
    assert out[0, 0, 0] == 0 and out[0, -1, 0] == 255 and out[0, 20, 1] == round(20 / 39 * 255)


def test_cmyk_jpeg_converted_to_rgb(tmp_path):
    rgb = np.zeros((40, 40, 3), np.uint8)
    rgb[:, :20] = [255, 0, 0]
    rgb[:, 20:] = [0, 0, 255]
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
    assert Image.open(tmp_path / "c.jpg").mode == "CMYK"
    out = load_image(tmp_path / "c.jpg").astype(int)
    assert np.abs(out[20, 5, :3] - [255, 0, 0]).max() < 20
    assert np.abs(out[20, 35, :3] - [0, 0, 255]).max() < 20


# ---------------------------------------------------------------- orientation


def _marked(w=60, h=40):
    """RGB image, red block in the top-left corner of the stored pixels."""
    a = np.full((h, w, 3), 255, np.uint8)
    a[:10, :10] = [255, 0, 0]
    return a


@pytest.mark.parametrize("orientation", [6, 3])
def test_exif_orientation_applied(tmp_path, orientation):
    img = Image.fromarray(_marked())
    exif = Image.Exif()
    exif[0x0112] = orientation
    img.save(tmp_path / "e.jpg", exif=exif, quality=95)
    out = load_image(tmp_path / "e.jpg")
    red = (out[..., 0] > 200) & (out[..., 1] < 60)
    if orientation == 6:  # stored image must be rotated 90° clockwise for display
        assert out.shape[:2] == (60, 40)
        assert red[:10, -10:].mean() > 0.9  # top-left corner moved to the top-right
    else:  # 180°
        assert out.shape[:2] == (40, 60)
        assert red[-10:, -10:].mean() > 0.9
    raw = load_image(tmp_path / "e.jpg", apply_exif=False)
    assert raw.shape[:2] == (40, 60) and (raw[:10, :10, 1] < 60).mean() > 0.9


# ---------------------------------------------------------------- sizes


def test_tiny_image_refused(tmp_path):
    Image.fromarray(np.zeros((31, 100, 3), np.uint8)).save(tmp_path / "t.png")
    with pytest.raises(P2VError, match=r"t\.png.*too small \(100x31"):
        load_image(tmp_path / "t.png")
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "ok.png")
    assert load_image(tmp_path / "ok.png").shape == (32, 32, 4)


def test_huge_image_downscaled_with_warning(tmp_path):
    a = np.zeros((80, 9000, 3), np.uint8)
    a[:, 4500:] = 200
    Image.fromarray(a).save(tmp_path / "h.png")
    with pytest.warns(ImageTooLargeWarning, match="9000x80"):
        out = load_image(tmp_path / "h.png")
    assert out.shape == (36, DOWNSCALE_TO, 4)
    assert out[18, 100, 0] == 0 and out[18, -100, 0] == 200


def test_beyond_max_side_refused_before_decoding(tmp_path):
    # A valid PNG header claiming 20000 x 40 pixels (no need to write the pixels).
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", MAX_SIDE + 1, 40, 8, 2, 0, 0, 0)
    (tmp_path / "big.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))
    with pytest.raises(P2VError, match="too large"):
        load_image(tmp_path / "big.png")


# ---------------------------------------------------------------- broken files


def test_zero_byte_file(tmp_path):
    (tmp_path / "z.png").write_bytes(b"")
    with pytest.raises(P2VError, match=r"z\.png.*not a readable image"):
        load_image(tmp_path / "z.png")


def test_truncated_png(tmp_path):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "full.png")
    raw = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(P2VError, match=r"cut\.png.*not a readable image"):
        load_image(tmp_path / "cut.png")


def test_truncated_jpeg(tmp_path):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "full.jpg")
    raw = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(P2VError, match=r"cut\.jpg.*not a readable image"):
        load_image(tmp_path / "cut.jpg")


def test_text_file_named_png(tmp_path):
    (tmp_path / "notes.png").write_text("this is not an image\n")
    with pytest.raises(P2VError, match=r"notes\.png.*not a readable image"):
        load_image(tmp_path / "notes.png")


def test_random_bytes_named_jpg(tmp_path):
    (tmp_path / "r.jpg").write_bytes(np.random.default_rng(1).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(P2VError, match=r"r\.jpg.*not a readable image"):
        load_image(tmp_path / "r.jpg")


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(P2VError, match=r"nope\.png.*not found"):
        load_image(tmp_path / "nope.png")
    with pytest.raises(P2VError, match="folder"):
        load_image(tmp_path)


def test_no_warning_for_normal_images(tmp_path):
    Image.fromarray(_gradient()).save(tmp_path / "a.png")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_image(tmp_path / "a.png")


# ---------------------------------------------------------------- listing


def test_list_images_folder_expansion(tmp_path):
    for name in ["b.PNG", "a.jpg", "c.jpeg", "d.webp", "e.bmp", ".hidden.png", "cameras.json", "x.txt"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()
    got = [p.name for p in list_images(tmp_path)]
    assert got == ["a.jpg", "b.PNG", "c.jpeg", "d.webp", "e.bmp"]


def test_list_images_files_in_order_and_dedup(tmp_path):
    for name in ["b.png", "a.png"]:
        (tmp_path / name).write_bytes(b"x")
    got = list_images([tmp_path / "b.png", tmp_path / "a.png", tmp_path / "b.png"])
    assert [p.name for p in got] == ["b.png", "a.png"]


def test_list_images_errors(tmp_path):
    with pytest.raises(P2VError, match="no images given"):
        list_images([])
    (tmp_path / "empty").mkdir()
    with pytest.raises(P2VError, match="empty.*folder has no images"):
        list_images(tmp_path / "empty")
    with pytest.raises(P2VError, match="missing.*no such file"):
        list_images([tmp_path / "missing"])
    (tmp_path / "c.json").write_text("{}")
    with pytest.raises(P2VError, match=r"c\.json.*not an image file name"):
        list_images([tmp_path / "c.json"])


def test_fill_holes_matches_scipy():
    """p2v.data.folder.fill_holes (OpenCV, for the masks: SciPy's ndimage is slow to import) is binary_fill_holes."""
    from scipy.ndimage import binary_fill_holes

    from p2v.data.folder import fill_holes

    rng = np.random.default_rng(0)
    for _ in range(50):
        m = rng.random((30, 41)) > rng.uniform(0.3, 0.8)
        np.testing.assert_array_equal(fill_holes(m), binary_fill_holes(m))
    ring = np.zeros((9, 9), bool)
    ring[2:7, 2:7] = True
    ring[4, 4] = False
    assert fill_holes(ring)[4, 4] and not fill_holes(np.zeros((5, 5), bool)).any()
