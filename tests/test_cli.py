"""The commands a user runs: reconstruct (both routes), compare, bad input as one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from p2v.cli import main

EXAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _views(category: str) -> list[Path]:
    return sorted((EXAMPLE / "ShapeNetRendering" / category).glob("*/rendering/*.png"))


def test_reconstruct_uncalibrated_writes_everything(checkpoints, tmp_path, capsys):
    out = tmp_path / "r"
    rc = main(["reconstruct", *map(str, _views("02958343")[:3]), "--model", str(checkpoints["uncalibrated"]), "--out", str(out)])
    assert rc == 0
    for name in ("reconstruction.binvox", "reconstruction.npz", "reconstruction.obj", "reconstruction.ply", "reconstruction.glb", "preview.png", "report.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["route"] == "uncalibrated" and len(report["images"]) == 3
    assert not list(out.glob(".*tmp*")), "no temporary files left behind"


def test_fp32_and_threads_options(checkpoints, tmp_path, capsys):
    """``--fp32`` turns bf16 off (same result up to bf16 rounding); ``--threads`` sets torch's threads."""
    import numpy as np
    import torch

    views = list(map(str, _views("02958343")[:2]))
    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "reconstruct", *views, "--model", str(checkpoints["uncalibrated"]), "--out", str(tmp_path / "a"), "--fp32", "--no-preview", "--formats", "ply"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert main(["reconstruct", *views, "--model", str(checkpoints["uncalibrated"]), "--out", str(tmp_path / "b"), "--no-preview", "--formats", "ply"]) == 0
    a, b = (np.load(tmp_path / d / "reconstruction.npz")["probabilities"].astype(np.float32) for d in "ab")
    assert np.abs(a - b).max() < 0.05
    from p2v.models.inference import bf16_supported

    if bf16_supported(torch.device("cpu")):
        assert not np.array_equal(a, b)  # bf16 did run by default
    capsys.readouterr()
    assert main(["--threads", "0", "reconstruct", *views, "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--threads" in err


def test_reconstruct_with_known_cameras_uses_calibrated_route(checkpoints, tmp_path):
    """cameras.json in the project's convention, written from the example's R2N2 metadata."""
    from calib.cameras import r2n2_cameras
    from calib.conversions import write_cameras_json
    from p2v.data.r2n2 import read_metadata

    views = _views("03001627")[:4]
    meta = read_metadata(views[0].parent / "rendering_metadata.txt")[:4]
    write_cameras_json(tmp_path / "cameras.json", r2n2_cameras(meta, 137), [p.name for p in views])
    out = tmp_path / "r"
    rc = main(["reconstruct", *map(str, views), "--poses", str(tmp_path / "cameras.json"), "--lsm-model", str(checkpoints["calibrated"]), "--out", str(out), "--formats", "ply", "--no-preview"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["route"] == "calibrated" and report["views_used"] == [p.name for p in views]


def test_reconstruct_falls_back_when_colmap_fails(checkpoints, tmp_path):
    """A textureless object gives COLMAP nothing to match: the uncalibrated route steps in."""
    imgs = []
    for i, p in enumerate(_views("02958343")[:3]):
        a = np.asarray(Image.open(p).convert("RGBA")).copy()
        a[..., :3][a[..., 3] > 0] = 200
        q = tmp_path / "in" / f"{i}.png"
        q.parent.mkdir(exist_ok=True)
        Image.fromarray(a).save(q)
        imgs.append(q)
    out = tmp_path / "r"
    rc = main(["reconstruct", *map(str, imgs), "--poses", "colmap", "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(checkpoints["calibrated"]), "--out", str(out), "--no-preview", "--formats", "obj"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["route"] == "uncalibrated (fallback)" and report["fallback_reason"]


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: d, "no images"),  # an empty folder
        (lambda d: _write(d / "x.png", b""), "x.png"),  # zero bytes
        (lambda d: _write(d / "y.jpg", b"not an image"), "y.jpg"),
        (lambda d: _write(d / "z.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40), "z.png"),  # truncated
        (lambda d: d / "missing.png", "missing.png"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(checkpoints, tmp_path, capsys, make, message):
    target = make(tmp_path)
    rc = main(["reconstruct", str(target), "--model", str(checkpoints["uncalibrated"]), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "\n" not in err and message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_compare_writes_table_json_and_plot(checkpoints, tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(["compare", "--data", str(EXAMPLE), "--views", "1", "4", "--routes", "uncalibrated", "calibrated-gt", "calibrated-colmap", "--categories", "02958343", "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(checkpoints["calibrated"]), "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "compare.json").read_text())
    for route in ("uncalibrated", "calibrated-gt", "calibrated-colmap"):
        for n in ("1", "4"):
            e = result["routes"][route][n]
            assert e["objects"] == 1 and 0.0 <= e["iou"] <= 1.0 and "failed_poses" in e and "seconds_per_object" in e
    assert result["routes"]["calibrated-colmap"]["1"]["failed_poses"] == 1  # one view: no poses, fallback scored
    assert (out / "compare.png").stat().st_size > 1000 and (out / "compare.md").read_text().count("|") > 10
    assert "uncalibrated" in capsys.readouterr().out


def test_many_views_are_chunked_and_fused_exactly():
    """200 views go through encoder/decoder at most `chunk` at a time (bounded memory) and the
    fusion over all coarse volumes equals the one-batch forward."""
    import torch

    from p2v.models import build_model
    from p2v.reconstruct import reconstruct_uncalibrated

    torch.manual_seed(0)
    model = build_model("F", 32).eval()
    seen: list[int] = []
    model.encoder.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    views = torch.randn(200, 3, 224, 224)
    rec = reconstruct_uncalibrated(model, views, chunk=16, bf16=False)
    assert max(seen) <= 16 and sum(seen) == 200
    small = views[:24]
    chunked = reconstruct_uncalibrated(model, small, chunk=5, bf16=False).probabilities
    with torch.inference_mode():
        whole = model(small[None]).volume[0].numpy()
    assert rec.probabilities.shape == (32, 32, 32)
    assert np.abs(chunked - whole).max() <= 1e-5
