"""The commands a user runs: reconstruct (both routes), compare, bad input as one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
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


def test_compare_visual_hull_rows_and_per_row_timings(checkpoints, tmp_path, monkeypatch):
    """The visual-hull rows carve the same masks with the same cameras on the voxel file's grid (checked
    against calib.hull fed from the raw PNG alpha); rows sharing a pose source share its poses and their
    cost; every row that reconstructs reports its own reconstruction time (calibrated-shape was 0.000).
    The shape prior is replaced by the true cameras here (fast, exact; tests/test_shape_poses.py runs it)."""
    from calib import Cameras
    from calib.hull import visual_hull
    from p2v import pose_prior
    from p2v.compare import pre_crop
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.grid import GridPlacement
    from p2v.metrics import iou

    s = R2N2Dataset(str(EXAMPLE), split="test", n_views=4, resolution=32, categories=["02958343"], preprocess=Preprocess(train=False), random_views=False)[0]
    cams = Cameras(s["K"], s["R"], s["t"], s["image_size"])
    calls = []

    def true_poses(volume, placement, masks, K, colmap=None, options=None):
        calls.append(len(masks))
        return pose_prior.PoseChoice("shape", list(range(len(masks))), cams[: len(masks)], ["true cameras (test)"])

    monkeypatch.setattr(pose_prior, "poses_for_sample", true_poses)
    # An untrained calibrated model may predict "all occupied" like the untrained uncalibrated one
    # (the same IoU); one whose hull skip follows the hull shows that the calibrated model ran.
    from p2v.checkpoint import load_checkpoint, save_checkpoint

    lsm, meta = load_checkpoint(checkpoints["calibrated"])
    with torch.no_grad():
        lsm.grid_skip.weight.zero_()
        lsm.grid_skip.weight[0, 1] = 1.0  # the hull channel (in [-1, 1]), times 10 into the logits
    save_checkpoint(tmp_path / "lsm_hull", lsm, {k: v for k, v in meta.items() if k in ("route", "model_config")})
    out = tmp_path / "cmp"
    routes = ["uncalibrated", "calibrated-shape", "visual-hull-gt", "visual-hull-shape"]
    rc = main(["compare", "--data", str(EXAMPLE), "--views", "1", "4", "--routes", *routes, "--categories", "02958343", "--no-fscore",
               "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(tmp_path / "lsm_hull"), "--out", str(out)])
    assert rc == 0 and calls == [4]  # one pose estimate for the two shape rows (none at one view)
    res = json.loads((out / "compare.json").read_text())["routes"]
    masks = pose_prior.dataset_view_masks(EXAMPLE, "02958343", s["model_id"], s["view_ids"].tolist(), pre_crop(Preprocess(train=False)))
    grid = GridPlacement(32, tuple(s["grid_translate"].tolist()), float(s["grid_scale"]))
    for n in (1, 4):
        hull = visual_hull(masks[:n], cams[:n], grid.centers(), footprint=True)
        expected = float(iou(hull.float()[None], s["voxels"][None], thresholds=(0.3,))[0, 0])
        assert abs(res["visual-hull-gt"][str(n)]["iou"] - expected) < 1e-6
    assert res["visual-hull-gt"]["4"]["iou"] > 0.6 > res["visual-hull-gt"]["1"]["iou"]  # measured 0.699 / 0.178: carving needs views
    gt4, shape4, hull4 = res["visual-hull-gt"]["4"], res["calibrated-shape"]["4"], res["visual-hull-shape"]["4"]
    assert hull4["iou"] == gt4["iou"] and hull4["rotation_error_deg_median"] < 1e-3
    assert "pose_seconds_per_object" not in gt4 and gt4["failed_poses"] == 0 and gt4["seconds_per_object"] > 0
    for key in ("pose_seconds_per_object", "pose_branches", "failed_poses", "rotation_error_deg_median"):
        assert shape4[key] == hull4[key], key  # one pose estimate, two rows
    assert shape4["pose_branches"] == {"shape": 1} and shape4["failed_poses"] == 0
    assert shape4["pose_seconds_per_object"] >= res["uncalibrated"]["4"]["seconds_per_object"]  # it starts from the uncalibrated prediction
    assert shape4["seconds_per_object"] > 0.0 and shape4["iou"] != res["uncalibrated"]["4"]["iou"]  # the calibrated model ran, and was timed
    for route in ("calibrated-shape", "visual-hull-shape"):
        assert res[route]["1"]["failed_poses"] == 1 and res[route]["1"]["iou"] == res["uncalibrated"]["1"]["iou"]  # one view: the fallback
    table = (out / "compare.md").read_text()
    assert "| visual-hull-shape | 4 |" in table and "s/object (poses)" in table
    page = (out / "compare.html").read_text()
    assert "visual-hull-gt" in page and "s/object (reconstruction)" in page


def test_compare_gives_masks_and_prior_to_a_model_that_takes_them(checkpoints, tmp_path, monkeypatch):
    """A calibrated model with silhouette/hull/prior inputs gets the views' masks (B, V, 1, 224, 224) and the
    uncalibrated row's prediction as ``prior`` (B, R, R, R) from p2v compare."""
    import torch

    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v import compare as cmp
    from p2v.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = LSMConfig(encoder="resnet", fusion="mctx", grid_channels=8, unet3d_channels=(8, 16, 32), silhouette_input=True, hull_input=True, prior_input=True)
    save_checkpoint(tmp_path / "lsm", LSMFusionNet(cfg), {"route": "calibrated", "model_config": cfg.to_dict()})
    seen = []
    forward = LSMFusionNet.forward

    def spy(self, *args, masks=None, prior=None, **kwargs):
        seen.append((tuple(masks.shape), tuple(prior.shape), float(masks.min()), float(masks.max())))
        return forward(self, *args, masks=masks, prior=prior, **kwargs)

    monkeypatch.setattr(LSMFusionNet, "forward", spy)
    run = cmp.CompareConfig(data=str(EXAMPLE), out=str(tmp_path), views=(2,), routes=("calibrated-gt",), categories=["02958343"], fscore=False,
                            uncalibrated_model=str(checkpoints["uncalibrated"]), calibrated_model=str(tmp_path / "lsm"))
    res = cmp.compare(run, progress=False)["routes"]["calibrated-gt"]["2"]
    assert seen == [((1, 2, 1, 224, 224), (1, 32, 32, 32), 0.0, 1.0)] and 0.0 <= res["iou"] <= 1.0


def test_compare_registry_a_new_row_is_one_entry(checkpoints, tmp_path, monkeypatch):
    """A row is a (pose source, method) entry of p2v.compare.ENTRIES: one entry adds it to compare()."""
    from p2v import compare as cmp

    class FirstViewOnly:
        key, estimates = "first-view", True

        def poses(self, obj, n):
            return cmp.Poses(obj.gt_cameras[:1], [0], "the first view's camera", seconds=0.5)

    monkeypatch.setitem(cmp.ENTRIES, "visual-hull-first-view", cmp.Row(FirstViewOnly(), cmp.VISUAL_HULL))
    cfg = cmp.CompareConfig(data=str(EXAMPLE), out=str(tmp_path), views=(1, 4), routes=("visual-hull-gt", "visual-hull-first-view"),
                            categories=["02958343"], fscore=False, uncalibrated_model=str(checkpoints["uncalibrated"]))
    res = cmp.compare(cfg, progress=False)["routes"]
    assert res["visual-hull-first-view"]["4"]["iou"] == res["visual-hull-gt"]["1"]["iou"]
    assert res["visual-hull-first-view"]["4"]["pose_seconds_per_object"] == 0.5
    with pytest.raises(cmp.P2VError, match="unknown route"):
        cmp.compare(cmp.CompareConfig(data=str(EXAMPLE), out=str(tmp_path), routes=("visual-hull-nothing",)), progress=False)


def test_many_views_are_chunked_and_fused_exactly():
    """40 views go through encoder/decoder at most `chunk` at a time (bounded memory: three
    chunks, the last one short) and the fusion over all coarse volumes equals the one-batch forward."""
    import torch

    from p2v.models import build_model
    from p2v.reconstruct import reconstruct_uncalibrated

    torch.manual_seed(0)
    model = build_model("F", 32).eval()
    seen: list[int] = []
    model.encoder.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    views = torch.randn(40, 3, 224, 224)
    rec = reconstruct_uncalibrated(model, views, chunk=16, bf16=False)
    assert seen == [16, 16, 8]
    small = views[:12]
    chunked = reconstruct_uncalibrated(model, small, chunk=5, bf16=False).probabilities
    with torch.inference_mode():
        whole = model(small[None]).volume[0].numpy()
    assert rec.probabilities.shape == (32, 32, 32)
    assert np.abs(chunked - whole).max() <= 1e-5


def test_compare_command_route_names_are_the_compare_modules():
    """The parser lists the routes without importing p2v.compare (and torch): the two lists agree."""
    from p2v.commands.compare import DEFAULT_ROUTES, ROUTE_NAMES
    from p2v.compare import ROUTES, CompareConfig

    assert ROUTE_NAMES == tuple(ROUTES) and DEFAULT_ROUTES == tuple(CompareConfig.routes)


def test_console_script_ends_one_shot_commands_fast_with_everything_written(checkpoints, tmp_path):
    """``python -m p2v`` (the console script's entry): reconstruct ends by os._exit after
    flushing, with its exit status, its printed lines and every file; an error is one line, 2."""
    import subprocess
    import sys

    from p2v import cli

    assert "reconstruct" in cli.FAST_EXIT and "train" not in cli.FAST_EXIT
    out = tmp_path / "r"
    run = subprocess.run([sys.executable, "-m", "p2v", "reconstruct", str(_views("02958343")[0]), "--model", str(checkpoints["uncalibrated"]), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("uncalibrated route: 1 image(s)") and str(out / "report.json") in run.stdout
    assert json.loads((out / "report.json").read_text())["files"] and (out / "reconstruction.glb").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "p2v", "reconstruct", str(tmp_path / "missing.jpg"), "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "missing.jpg" in bad.stderr


def test_train_inference_choices_come_from_the_checkpoint(checkpoints, tmp_path, capsys):
    """``p2v train --inference-choices CKPT`` trains through CKPT's gate, averages, factor, fill and prior views."""
    from lsm_fusion.model import INFERENCE_CHOICES
    from p2v.checkpoint import bundled_weights, read_metadata

    base = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--route", "calibrated", "--encoder", "resnet", "--fusion", "mctx",
            "--hull-input", "--prior-input", "--hull-footprint", "--silhouette-input", "--print-config"]
    assert main(base) == 0
    plain = json.loads(capsys.readouterr().out)["model"]
    assert main([*base, "--inference-choices", "bundled"]) == 0
    model = json.loads(capsys.readouterr().out)["model"]
    bundled = read_metadata(bundled_weights("calibrated"))["model_config"]
    assert {k: model[k] for k in INFERENCE_CHOICES} == {k: bundled[k] for k in INFERENCE_CHOICES}
    assert model["prior_blend_logit"] != plain["prior_blend_logit"], "the bundled model has choices to copy"
    assert {k: v for k, v in model.items() if k not in INFERENCE_CHOICES} == {k: v for k, v in plain.items() if k not in INFERENCE_CHOICES}
    assert main([*base, "--inference-choices", str(checkpoints["uncalibrated"])]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "calibrated checkpoint" in err
