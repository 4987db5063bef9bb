"""Poses from the shape prior (calib.shape_poses, p2v.pose_prior) and the ``--poses auto`` branches."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from calib.align import Sim3
from calib.cameras import Cameras, r2n2_camera, r2n2_cameras
from calib.shape_poses import ShapePoseError, ShapePoseOptions, estimate_shape_poses, r2n2_rotation
from p2v.cli import main
from p2v.data.binvox import read_binvox
from p2v.errors import P2VError
from p2v.grid import GridPlacement

EXAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"
CAR = next((EXAMPLE / "ShapeNetRendering" / "02958343").iterdir())
HALF_TURN_Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))


def angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    M = Ra.double() @ Rb.double().transpose(-1, -2)
    return torch.rad2deg(torch.arccos(((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def test_r2n2_rotation_matches_the_metadata_camera():
    for az, el in [(0.0, 25.0), (123.4, 28.0), (300.0, 5.0)]:
        _, R, t = r2n2_camera(az, el, 0.0, 0.8, 137)
        ours = r2n2_rotation(torch.tensor(math.radians(az), dtype=torch.float64), torch.tensor(math.radians(el), dtype=torch.float64))
        assert np.allclose(ours.numpy(), R, atol=1e-9)
        assert np.allclose(t, [0, 0, 0.8 * 1.75], atol=1e-9)  # looking at the origin: t = (0, 0, d)


@pytest.fixture(scope="module")
def rendered_chair():
    """Four R2N2 views of a procedural chair (the project's renderer) and its 32³ voxels."""
    from p2v.synth import render_object_views, voxelize

    images, cams, obj = render_object_views("chair", seed=3, n_views=4, size=137, supersample=1)
    occ = voxelize(obj, GridPlacement(32))
    masks = torch.stack([torch.from_numpy(im[..., 3].copy()) for im in images]).float() / 255
    return torch.from_numpy(occ), masks, cams


def test_recovers_known_cameras_of_an_asymmetric_object(rendered_chair):
    """Tolerance: every view within 10° of its camera, distance within 8 %, from the exact voxels."""
    occ, masks, cams = rendered_chair
    res = estimate_shape_poses(occ, GridPlacement(32), masks)
    err = angle_deg(res.cameras.R, cams.R)
    assert float(err.max()) < 10.0, err
    dist = res.cameras.centers.norm(dim=-1) / cams.centers.norm(dim=-1)
    assert float((dist - 1).abs().max()) < 0.08, dist
    assert bool(res.ok.all()) and float(res.confidence.min()) > 0.7
    assert torch.allclose(res.cameras.K, cams.K) and torch.equal(res.cameras.size, cams.size)
    views = res.report["views"]
    assert len(views) == 4 and all(0 <= v["azimuth"] < 360 for v in views)
    json.dumps(res.report)  # serialisable as it stands


def _box_masks(half: tuple[float, float, float], cams: Cameras, size: int) -> torch.Tensor:
    """Silhouettes of a solid box centred at the origin (dense points, projected, closed)."""
    g = [torch.linspace(-h, h, 48) for h in half]
    pts = torch.stack(torch.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    uv, _ = cams.project(pts.expand(len(cams), -1, -1))
    out = []
    for i in range(len(cams)):
        m = np.zeros((size, size), np.uint8)
        ij = uv[i].floor().long().numpy()
        ok = (ij >= 0).all(1) & (ij < size).all(1)
        m[ij[ok, 1], ij[ok, 0]] = 1
        out.append(cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)))
    return torch.from_numpy(np.stack(out)).float()


def test_symmetric_object_reports_the_half_turn():
    """A box (2:1:1.4) looks the same after a half turn about +Y: each view must say so."""
    half = (0.4, 0.2, 0.28)
    meta = np.array([[az, 27.0, 0, 0.8, 25] for az in (20.0, 110.0, 200.0, 290.0)])
    cams = r2n2_cameras(meta, 137)
    masks = _box_masks(half, cams, 137)
    grid = GridPlacement(32)
    c = grid.centers()
    occ = (c.abs() <= torch.tensor(half) + 0.5 / 32).all(-1)
    res = estimate_shape_poses(occ, grid, masks, options=ShapePoseOptions(coherence_weight=0.0))
    err = torch.minimum(angle_deg(res.cameras.R, cams.R), angle_deg(res.cameras.R, cams.R @ HALF_TURN_Y))
    assert float(err.max()) < 10.0, err  # right up to the symmetry
    views = res.report["views"]
    ambiguous = [v for v in views if v["ambiguous"]]
    assert len(ambiguous) >= 3, views
    for v in ambiguous:
        assert any(a["rotation_from_chosen_deg"] > 150 for a in v["alternatives"]), v
    assert res.report["views_ambiguous"] == len(ambiguous)


@pytest.mark.parametrize(
    "case, message",
    [
        ("one view", "at least 2 views"),
        ("empty mask", "empty mask"),
        ("empty shape", "no occupied voxels"),
        ("bad masks", "masks must be (V, H, W)"),
    ],
)
def test_bad_input_is_a_one_line_p2v_error(rendered_chair, case, message):
    occ, masks, _ = rendered_chair
    if case == "one view":
        masks = masks[:1]
    elif case == "empty mask":
        masks = masks.clone()
        masks[1] = 0
    elif case == "empty shape":
        occ = torch.zeros_like(occ)
    else:
        masks = masks[0]
    with pytest.raises(P2VError) as e:
        estimate_shape_poses(occ, GridPlacement(32), masks)
    assert isinstance(e.value, ShapePoseError)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_poses_command_with_one_view_is_one_line_and_nonzero(tmp_path, capsys):
    rc = main(["poses", str(CAR / "rendering" / "00.png"), "--method", "shape", "--out", str(tmp_path / "p")])
    assert rc != 0
    err = capsys.readouterr().err.strip()
    assert "at least 2 views" in err and len(err.splitlines()) == 1


# --- `--poses auto`: each branch, with the reason in report.json ---------------------------------


N_VIEWS = 4


@pytest.fixture
def car(monkeypatch):
    """The bundled example car: its first views, cameras, and a shape prior fed its exact voxels
    (an untrained network's reconstruction could not pose anything)."""
    import p2v.pose_prior as pp

    paths = [CAR / "rendering" / f"{i:02d}.png" for i in range(N_VIEWS)]
    meta = np.loadtxt(CAR / "rendering" / "rendering_metadata.txt")[:N_VIEWS]
    occ, placement = read_binvox(EXAMPLE / "ShapeNetVox32" / "02958343" / CAR.name / "model.binvox")
    real = pp.shape_poses

    def exact_shape(prob, grid, masks, K=None, options=None, names=None):
        return real(torch.from_numpy(occ), placement, masks, K, options, names)

    monkeypatch.setattr(pp, "shape_poses", exact_shape)
    # These tests hold the COLMAP and shape-prior branches of --poses auto; silhouette coherence,
    # its third candidate, is left out here (tests/test_coherence_poses.py has auto with it).
    monkeypatch.setattr(pp, "coherence_poses", _no_coherence)
    return paths, r2n2_cameras(meta, 137)


def _no_coherence(*a, **k):
    from calib.coherence_poses import CoherencePoseError

    raise CoherencePoseError("left out of this test")


def _fake_colmap(monkeypatch, cams: Cameras | None, registered: int = N_VIEWS):
    """calib.colmap.estimate_poses replaced: the true cameras in another similarity frame, or a failure."""
    from calib import colmap
    from calib.colmap import PoseEstimationError, PoseResult

    def estimate(images, out_dir, options=None):
        if cams is None:
            raise PoseEstimationError("COLMAP could not initialise a model")
        names = [Path(p).name for p in images]
        sim = Sim3(2.5, r2n2_rotation(torch.tensor(0.7), torch.tensor(0.3)).numpy(), np.array([1.0, -2.0, 0.5]))
        moved = sim.apply_cameras(cams[:registered])
        report = {"check": {"passed": True}, "registered": names[:registered]}
        pts = sim.apply_points(np.random.default_rng(0).uniform(-0.3, 0.3, (50, 3)))
        return PoseResult(moved, names[:registered], names[registered:], report, None, pts)

    monkeypatch.setattr(colmap, "estimate_poses", estimate)


def _reconstruct(checkpoints, paths, out: Path, poses: str) -> dict:
    rc = main(["reconstruct", *map(str, paths), "--poses", poses, "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(checkpoints["calibrated"]),
               "--out", str(out), "--no-preview", "--formats", "ply"])
    assert rc == 0
    return json.loads((out / "report.json").read_text())


def test_auto_uses_colmap_and_gives_dropped_views_the_shape_prior(checkpoints, car, monkeypatch, tmp_path):
    paths, cams = car
    _fake_colmap(monkeypatch, cams, registered=3)
    rep = _reconstruct(checkpoints, paths, tmp_path / "r", "auto")
    assert rep["route"] == "calibrated" and rep["poses"] == "colmap+shape"
    assert "COLMAP registered 3 of 4 views" in rep["pose_reason"]
    merge = rep["pose_merge"]
    assert merge["source"] == ["colmap"] * 3 + ["shape"]
    # The fake frame's scale undone, up to the focal the shape prior assumes for user photos.
    assert 0.25 < merge["sim3_colmap_to_shape"]["s"] < 0.5
    assert merge["views_agreeing"] >= 2 and merge["median_rotation_disagreement_deg"] < 10
    assert rep["views_used"] == [p.name for p in paths] and (tmp_path / "r" / "reconstruction_colmap_frame.ply").exists()


def test_auto_falls_back_to_the_shape_prior_when_colmap_fails(checkpoints, car, monkeypatch, tmp_path):
    paths, _cams = car
    _fake_colmap(monkeypatch, None)
    rep = _reconstruct(checkpoints, paths, tmp_path / "r", "auto")
    assert rep["route"] == "calibrated" and rep["poses"] == "shape"
    assert "COLMAP failed" in rep["pose_reason"]
    assert rep["shape_poses"]["views_ok"] == N_VIEWS


def test_auto_falls_back_to_uncalibrated_when_the_estimator_fails(checkpoints, car, monkeypatch, tmp_path):
    import p2v.pose_prior as pp

    paths, _ = car
    _fake_colmap(monkeypatch, None)

    def fail(*a, **k):
        raise ShapePoseError("no view matches the shape's silhouette (best IoU 0.10 < 0.35)")

    monkeypatch.setattr(pp, "shape_poses", fail)
    rep = _reconstruct(checkpoints, paths, tmp_path / "r", "auto")
    assert rep["route"] == "uncalibrated (fallback)" and rep["poses"] == "none"
    assert "COLMAP failed" in rep["pose_reason"] and "shape prior failed" in rep["pose_reason"]


def test_poses_command_shape_method_writes_cameras_in_the_object_frame(checkpoints, car, tmp_path):
    paths, cams = car
    out = tmp_path / "p"
    ref = tmp_path / "gt.json"
    from calib.conversions import read_cameras_json, write_cameras_json

    write_cameras_json(ref, cams, [p.name for p in paths])
    assert main(["poses", *map(str, paths), "--method", "shape", "--model", str(checkpoints["uncalibrated"]), "--reference", str(ref), "--out", str(out)]) == 0
    est, names = read_cameras_json(out / "cameras.json")
    assert names == [p.name for p in paths]
    # In the original images' pixels and the object frame, up to the half turn a car's silhouette cannot tell;
    # the user-photo path (broad prior, assumed focal) is looser than the data-set one: measured 7.8, 24.5, 10.5, 11.6°.
    err = torch.minimum(angle_deg(est.R, cams.R), angle_deg(est.R, cams.R.double() @ HALF_TURN_Y.double()))
    assert float(err.median()) < 12 and float(err.max()) < 30, err
    assert est.K.shape == (N_VIEWS, 3, 3)  # an assumed focal (R2N2's for the network input), not the true one
    rep = json.loads((out / "report.json").read_text())
    assert rep["poses"] == "shape" and len(rep["evaluation"]["rotation_deg"]) == N_VIEWS


def test_compare_has_shape_and_auto_rows(checkpoints, monkeypatch, tmp_path):
    """The new rows of ``p2v compare`` (COLMAP failing here, so auto goes down to the shape prior)."""
    _fake_colmap(monkeypatch, None)
    out = tmp_path / "c"
    rc = main(["compare", "--data", str(EXAMPLE), "--views", "1", "4", "--routes", "uncalibrated", "calibrated-shape", "calibrated-auto", "--categories", "02958343",
               "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(checkpoints["calibrated"]), "--no-fscore", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "compare.json").read_text())
    for route in ("calibrated-shape", "calibrated-auto"):
        one, four = res["routes"][route]["1"], res["routes"][route]["4"]
        assert one["failed_poses"] == 1 and one["pose_branches"] == {"none": 1}  # one view: the uncalibrated fallback
        assert sum(four["pose_branches"].values()) == 1 and 0 <= four["iou"] <= 1
