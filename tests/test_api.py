"""The Python API (p2v.load_model, p2v.reconstruct): inputs of every kind, both routes, the
same result and files as the command, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import p2v
from p2v.errors import P2VError

EXAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"
CAR = sorted((EXAMPLE / "ShapeNetRendering" / "02958343").glob("*/rendering/*.png"))


def _rgba(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGBA")).copy()


@pytest.fixture(scope="module")
def models(checkpoints) -> dict[str, p2v.Model]:
    return {route: p2v.load_model(path) for route, path in checkpoints.items()}


def test_load_model_by_bundled_name_path_and_module(checkpoints):
    from p2v.models import build_model

    bundled = p2v.load_model("lsm-ctx-fusion-32")
    assert bundled.route == "calibrated" and bundled.name == "lsm-ctx-fusion-32" and bundled.config.resolution == 32
    assert p2v.load_model().route == "uncalibrated"  # the default: bundled Pix2Vox++/F
    m = p2v.load_model(str(checkpoints["uncalibrated"]) + ".json")
    assert m.route == "uncalibrated" and m.name == "p2v"
    assert m.inference() is m.inference() and m.inference() is not m.net  # the fast copy is made once
    raw = p2v.load_model(build_model("F", 32))
    assert raw.route == "uncalibrated"
    with pytest.raises(P2VError, match="checkpoint not found"):
        p2v.load_model("no-such-model")


def test_images_as_paths_arrays_and_pil_give_the_same_reconstruction(models):
    by_path = p2v.reconstruct([str(p) for p in CAR[:2]], model=models["uncalibrated"], bf16=False, assess=False)
    arrays = [_rgba(p) for p in CAR[:2]]
    by_array = p2v.reconstruct(arrays, model=models["uncalibrated"], bf16=False, assess=False)
    by_pil = p2v.reconstruct([Image.open(CAR[0]), arrays[1].astype(np.float32) / 255.0], model=models["uncalibrated"], bf16=False, assess=False)
    np.testing.assert_array_equal(by_path.probabilities, by_array.probabilities)
    np.testing.assert_allclose(by_pil.probabilities, by_array.probabilities, atol=1e-5)
    assert by_path.probabilities.shape == (32, 32, 32) and by_path.probabilities.dtype == np.float32
    assert by_path.route == "uncalibrated" and by_path.cameras is None and by_path.placement.resolution == 32
    assert by_path.names == ["00.png", "01.png"] and by_array.names == ["view_00.png", "view_01.png"]
    assert by_path.report["mask"]["views"][0]["mask_mode"] == "alpha"


def test_the_command_is_the_api(models, checkpoints, tmp_path):
    """`p2v reconstruct` writes what Reconstruction.save writes, with the probabilities of p2v.reconstruct."""
    from p2v.cli import main

    views = [str(p) for p in CAR[:3]]
    assert main(["reconstruct", *views, "--model", str(checkpoints["uncalibrated"]), "--out", str(tmp_path / "cli"), "--fp32"]) == 0
    rec = p2v.reconstruct(views, model=models["uncalibrated"], bf16=False)
    files = rec.save(tmp_path / "api")
    assert sorted(p.name for p in files) == sorted(p.name for p in (tmp_path / "cli").iterdir())
    assert files[-1].name == "report.json" and {p.name for p in files} >= {"reconstruction.binvox", "reconstruction.npz", "reconstruction.glb", "preview.png", "report.html"}
    cli = np.load(tmp_path / "cli" / "reconstruction.npz")["probabilities"]
    np.testing.assert_array_equal(cli, rec.probabilities.astype(np.float16))
    a, b = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("cli", "api"))
    assert a["route"] == b["route"] == "uncalibrated" and a["mask"] == b["mask"]
    assert "self_assessment" in a and len(a["self_assessment"]["views"]) == 3


def test_to_mesh_is_a_trimesh_in_the_object_frame(models):
    import trimesh

    rec = p2v.reconstruct(str(CAR[0]), model=models["uncalibrated"], assess=False)
    rec.probabilities = np.zeros_like(rec.probabilities)
    rec.probabilities[8:24, 8:16, 8:24] = 0.9
    mesh = rec.to_mesh()
    assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds, [[-0.25, -0.25, -0.25], [0.25, 0.0, 0.25]], atol=1 / 32)
    assert rec.occupancy().sum() == 16 * 8 * 16


def test_calibrated_route_with_cameras_object(models):
    from calib.cameras import r2n2_cameras
    from p2v.data.r2n2 import read_metadata

    views = CAR[:3]
    cams = r2n2_cameras(read_metadata(views[0].parent / "rendering_metadata.txt")[:3], 137)
    rec = p2v.reconstruct([_rgba(p) for p in views], poses=cams, model=models["uncalibrated"], lsm_model=models["calibrated"])
    assert rec.route == "calibrated" and rec.report["views_used"] == ["view_00.png", "view_01.png", "view_02.png"]
    torch.testing.assert_close(rec.cameras.R, cams.R)  # the cameras used, as given (original pixels, grid frame)
    sa = rec.report["self_assessment"]
    assert sa["pose"] == "the cameras used" and all(0.0 <= v["agreement"] <= 1.0 for v in sa["views"])
    # the model takes the uncalibrated prior; cameras from a file are not in its frame, so it ran without
    assert rec.report["prior"]["given"] is False and rec.report["prior"]["used"] is False and "frame" in rec.report["prior"]["reason"]
    # a calibrated model given as model= is taken as the calibrated one
    again = p2v.reconstruct([_rgba(p) for p in views], poses=cams, model=models["calibrated"], assess=False)
    np.testing.assert_allclose(again.probabilities, rec.probabilities, atol=1e-6)


def test_own_masks_as_arrays_and_as_a_folder(models, tmp_path):
    """An RGB photo without alpha on a noisy background: the user's masks make it the RGBA render again."""
    rng = np.random.default_rng(0)
    rgba = [_rgba(p) for p in CAR[:2]]
    photos, folder = [], tmp_path / "masks"
    folder.mkdir()
    for i, a in enumerate(rgba):
        noise = rng.integers(0, 255, a.shape[:2] + (3,), dtype=np.uint8)
        rgb = np.where(a[..., 3:] >= 128, a[..., :3], noise)
        Image.fromarray(rgb).save(tmp_path / f"p{i}.jpg", quality=98)
        photos.append(tmp_path / f"p{i}.jpg")
        Image.fromarray(np.where(a[..., 3] >= 128, 255, 0).astype(np.uint8)).save(folder / f"p{i}.png")
    from_folder = p2v.reconstruct(photos, masks=folder, model=models["uncalibrated"], assess=False)
    from_arrays = p2v.reconstruct(photos, masks=[a[..., 3] >= 128 for a in rgba], model=models["uncalibrated"], assess=False)
    np.testing.assert_array_equal(from_folder.probabilities, from_arrays.probabilities)
    views = from_folder.report["mask"]["views"]
    assert [v["mask_mode"] for v in views] == ["file", "file"] and [v["mask_mode"] for v in from_arrays.report["mask"]["views"]] == ["given", "given"]
    assert views[0]["mask_area_fraction"] == pytest.approx((rgba[0][..., 3] >= 128).mean())
    without = p2v.reconstruct(photos, model=models["uncalibrated"], assess=False)  # no mask: the noise is taken as object
    assert [v["mask_mode"] for v in without.report["mask"]["views"]] == ["none", "none"]
    (folder / "p1.png").unlink()
    with pytest.raises(P2VError, match=r"no mask for p1\.jpg"):
        p2v.reconstruct(photos, masks=folder, model=models["uncalibrated"])
    with pytest.raises(P2VError, match="another aspect ratio"):
        p2v.reconstruct(photos[:1], masks=[np.ones((40, 80), bool)], model=models["uncalibrated"])
    with pytest.raises(P2VError, match=r"mask of p0\.jpg is empty"):
        p2v.reconstruct(photos[:1], masks=[np.zeros((137, 137), bool)], model=models["uncalibrated"])


def test_a_model_that_takes_silhouettes_gets_the_masks():
    from lsm_fusion import LSMConfig, LSMFusionNet

    if "silhouette_input" not in {f.name for f in __import__("dataclasses").fields(LSMConfig)}:
        pytest.skip("this calibrated model takes no silhouettes")
    from calib.cameras import r2n2_cameras
    from p2v.data.r2n2 import read_metadata

    torch.manual_seed(0)
    net = LSMFusionNet(LSMConfig(encoder="resnet", fusion="mctx", grid_channels=8, unet3d_channels=(8, 16, 32), silhouette_input=True))
    seen = []
    net.encoder.register_forward_hook(lambda m, i, o: seen.append(i[0].shape))
    cams = r2n2_cameras(read_metadata(CAR[0].parent / "rendering_metadata.txt")[:2], 137)
    rec = p2v.reconstruct([str(p) for p in CAR[:2]], poses=cams, lsm_model=net, assess=False, bf16=False)
    assert rec.route == "calibrated" and seen and seen[0][1] == 4  # RGB + the silhouette


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"poses": 42}, "poses must be"),
        ({"poses": "sideways"}, "poses must be"),
        ({"mask_mode": "magic"}, "mask mode must be"),
        ({"threshold": 1.5}, "threshold must be"),
        ({"names": ["a.png"]}, "1 names for 2 images"),
    ],
)
def test_bad_arguments_are_one_line_errors(models, kwargs, message):
    with pytest.raises(P2VError, match=message):
        p2v.reconstruct([str(p) for p in CAR[:2]], model=models["uncalibrated"], **kwargs)


def test_wrong_number_of_cameras(models):
    from calib.cameras import r2n2_cameras
    from p2v.data.r2n2 import read_metadata

    cams = r2n2_cameras(read_metadata(CAR[0].parent / "rendering_metadata.txt")[:3], 137)
    with pytest.raises(P2VError, match="3 cameras for 2 images"):
        p2v.reconstruct([str(p) for p in CAR[:2]], poses=cams, model=models["uncalibrated"])


def test_bundled_calibrated_model_reports_its_average_with_the_prior():
    """Shape-prior poses put the prior in the grid's frame; where it fits the hull the bundled
    model averages it in (as logits) and report['prior'] gives the weight used and the space;
    report['hull_clip'] the factor with the hull."""
    lsm = p2v.load_model("lsm-ctx-fusion-32")
    assert lsm.config.prior_blend_logit and lsm.config.prior_blend_containment > 0
    rec = p2v.reconstruct([str(p) for p in CAR[:3]], poses="shape", lsm_model=lsm)
    prior = rec.report["prior"]
    assert rec.route == "calibrated" and prior["used"]
    assert prior["containment"] >= lsm.config.prior_blend_containment  # the example car's prior fits its hull (0.81)
    # shape-prior poses are the prior aligned: its weight is the aligned one (LSMConfig.aligned_prior_blend_logit)
    assert prior["blend"] == lsm.config.blend_logit_weight(3, aligned=True) > lsm.config.blend_logit_weight(3) > 0 and prior["blend_space"] == "logit"
    assert rec.report["hull_clip"] == {"weight": lsm.config.hull_clip_weight(3)}
