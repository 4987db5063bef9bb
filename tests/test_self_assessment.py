"""Self-assessment of a reconstruction: each view's silhouette against the result's projection,
the masks' quality signals, and the warnings in report.json, report.html and the terminal."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from p2v.grid import DEFAULT_GRID

SAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"
CAR = SAMPLE / "ShapeNetRendering" / "02958343" / "15413a5ada5b142af7f6678cb0cf2a35" / "rendering"
CAR_VOXELS = SAMPLE / "ShapeNetVox32" / "02958343" / "15413a5ada5b142af7f6678cb0cf2a35" / "model.binvox"


@pytest.fixture(scope="module")
def car():
    """8 views of the sample car: alpha masks (8, 137, 137) in [0, 1], true cameras, ground-truth 32³ voxels."""
    from calib.cameras import r2n2_cameras
    from p2v.data.binvox import read_binvox
    from p2v.data.r2n2 import read_metadata

    views = sorted(CAR.glob("*.png"))[:8]
    masks = torch.tensor(np.stack([np.asarray(Image.open(p).convert("RGBA"))[..., 3] for p in views]), dtype=torch.float32) / 255
    cams = r2n2_cameras(read_metadata(CAR / "rendering_metadata.txt")[:8], 137)
    return views, masks, cams, read_binvox(CAR_VOXELS)[0]


def _turned(cams, index: int, deg: float = 90.0):
    """The cameras with view ``index`` moved ``deg`` of azimuth around the object (+Y)."""
    from calib.cameras import Cameras

    th = np.deg2rad(deg)
    Ry = torch.tensor([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]], dtype=cams.R.dtype)
    R = cams.R.clone()
    R[index] = cams.R[index] @ Ry
    return Cameras(cams.K, R, cams.t, cams.size)


def test_true_voxels_explain_their_views_and_wrong_inputs_do_not(car):
    from p2v.reconstruct import AGREEMENT_THRESHOLD, silhouette_agreement

    _, masks, cams, gt = car
    good = silhouette_agreement(gt, DEFAULT_GRID, masks, cams)
    assert good.shape == (8,) and float(good.min()) > 0.88  # measured 0.91-0.96
    turned = silhouette_agreement(gt, DEFAULT_GRID, masks, _turned(cams, 2))
    assert float(turned[2]) < AGREEMENT_THRESHOLD and torch.equal(turned[[0, 1, 3]], good[[0, 1, 3]])
    shifted = silhouette_agreement(gt, DEFAULT_GRID, torch.roll(masks, 25, dims=2), cams)
    assert float(shifted.max()) < AGREEMENT_THRESHOLD
    assert float(silhouette_agreement(np.zeros((32, 32, 32), bool), DEFAULT_GRID, masks[:1], cams[:1])[0]) == 0.0


def test_projection_is_fast(car):
    from p2v.reconstruct import silhouette_agreement

    _, masks, cams, gt = car
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the cost of the work itself, not of waiting for a second busy core
    try:
        best = min(_time(lambda: silhouette_agreement(gt, DEFAULT_GRID, masks, cams)) for _ in range(3))
    finally:
        torch.set_num_threads(threads)
    assert best / 8 < 0.05, f"{1000 * best / 8:.1f} ms per view"


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def test_projection_lands_where_the_camera_looks():
    """A single voxel at the origin projects to the image centre of a camera looking at it."""
    from calib.cameras import Cameras, r2n2_camera
    from p2v.reconstruct import projected_silhouettes

    occ = np.zeros((32, 32, 32), bool)
    occ[15:17, 15:17, 15:17] = True  # the 2³ voxels around the origin
    K, R, t = r2n2_camera(30.0, 25.0, 0.0, 0.8, 112)
    sil = projected_silhouettes(occ, DEFAULT_GRID, Cameras(K[None], R[None], t[None], np.array([[112.0, 112.0]])), size=112)[0]
    ys, xs = torch.nonzero(sil, as_tuple=True)
    assert len(xs) > 4 and abs(float(xs.float().mean()) + 0.5 - 56) < 1.5 and abs(float(ys.float().mean()) + 0.5 - 56) < 1.5


def test_assessment_names_doubtful_masks_and_unexplained_views(car):
    from p2v.reconstruct import assess_reconstruction

    _, masks, cams, gt = car
    views = [{"name": f"{i:02d}.png", "mask_mode": "alpha", "mask_area_fraction": 0.1, "touches_border": False} for i in range(4)]
    views[1].update(mask_mode="grabcut", mask_area_fraction=0.75, touches_border=True)
    views[3].update(mask_mode="none")
    sa = assess_reconstruction(gt.astype(np.float32), DEFAULT_GRID, masks[:4], views, _turned(cams[:4], 2))
    assert [v["explained"] for v in sa["views"]] == [True, True, False, None]
    assert sa["views"][1]["agreement"] > 0.88 and sa["views"][2]["agreement"] < 0.6
    text = "\n".join(sa["warnings"])
    assert "the reconstruction does not explain view 3 (02.png)" in text
    assert "the mask of view 2 (01.png) covers 75 % of the image" in text and "the mask of view 2 (01.png) touches the image border" in text
    assert "view 4 (03.png) has no mask" in text and "explain view 4" not in text  # no mask: nothing to compare
    assert len(sa["warnings"]) == 4 and sa["pose"] == "the cameras used"
    empty = assess_reconstruction(np.zeros((32, 32, 32), np.float32), DEFAULT_GRID, masks[:2], views[:2], cams[:2])
    assert empty["views"][0]["agreement"] == 0.0 and "the reconstruction is empty" in empty["warnings"][0]


def test_the_warning_reaches_the_terminal_report_json_and_html(car, checkpoints, tmp_path, capsys, monkeypatch):
    """A cameras.json with one wrong camera: the result (here the true voxels) does not explain that view."""
    import p2v.reconstruct as rec
    from calib.conversions import write_cameras_json
    from p2v.cli import main

    views, _, cams, gt = car
    write_cameras_json(tmp_path / "cameras.json", _turned(cams[:3], 1), [p.name for p in views[:3]])
    monkeypatch.setattr(rec, "reconstruct_calibrated", lambda *a, **k: rec.Reconstruction(gt.astype(np.float32), DEFAULT_GRID, "calibrated"))
    out = tmp_path / "r"
    argv = ["reconstruct", *map(str, views[:3]), "--poses", str(tmp_path / "cameras.json"), "--lsm-model", str(checkpoints["calibrated"]), "--out", str(out), "--formats", "ply", "--no-preview"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "p2v reconstruct: warning: the reconstruction does not explain view 2 (01.png)" in err and "view 1" not in err
    report = json.loads((out / "report.json").read_text())
    assert [v["explained"] for v in report["self_assessment"]["views"]] == [True, False, True]
    assert any("does not explain view 2" in w for w in report["warnings"])
    html = (out / "report.html").read_text(encoding="utf-8")
    assert 'id="self-assessment"' in html and "does not explain view 2 (01.png)" in html
