"""Poses from silhouette coherence (calib.coherence_poses) and ``p2v poses --method coherence``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from calib.cameras import Cameras, r2n2_cameras
from calib.coherence_poses import (
    CoherencePoseError,
    CoherencePoseOptions,
    ViewPair,
    estimate_coherence_poses,
    pose_check,
    r2n2_coherence_options,
    relative_rotation_deg,
    silhouette_coherence,
)
from p2v.cli import main
from p2v.errors import P2VError

EXAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"
CAR = next((EXAMPLE / "ShapeNetRendering" / "02958343").iterdir())
HALF_TURN_Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))

# An asymmetric object: a slab, a tower at one corner and a beam along one side (boxes: centre, half extents).
L_SHAPE = [((0.0, -0.15, 0.0), (0.35, 0.08, 0.22)), ((0.25, 0.12, -0.12), (0.09, 0.2, 0.09)), ((-0.2, 0.0, 0.15), (0.14, 0.07, 0.06))]
BOX = [((0.0, 0.0, 0.0), (0.4, 0.2, 0.28))]  # 2 : 1 : 1.4, the same after a half turn about +Y


def box_masks(boxes, cams: Cameras, size: int) -> torch.Tensor:
    """Silhouettes ``(V, size, size)`` of a union of solid boxes (dense points, projected, closed)."""
    pts = []
    for c, h in boxes:
        g = [torch.linspace(ci - hi, ci + hi, 40) for ci, hi in zip(c, h)]
        pts.append(torch.stack(torch.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3))
    uv, _ = cams.project(torch.cat(pts).expand(len(cams), -1, -1))
    out = []
    for i in range(len(cams)):
        m = np.zeros((size, size), np.uint8)
        ij = uv[i].floor().long().numpy()
        ok = (ij >= 0).all(1) & (ij < size).all(1)
        m[ij[ok, 1], ij[ok, 0]] = 1
        out.append(cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)))
    return torch.from_numpy(np.stack(out)).float()


def cameras(azimuths, elevation: float = 27.0, ratio: float = 0.8, size: int = 137) -> Cameras:
    return r2n2_cameras(np.array([[az, elevation, 0, ratio, 25] for az in azimuths]), size)


@pytest.fixture(scope="module")
def l_shape():
    cams = cameras([10.0, 55.0, 130.0, 190.0, 250.0, 320.0])
    return box_masks(L_SHAPE, cams, 137), cams


def test_recovers_known_cameras_of_an_asymmetric_object(l_shape):
    """Six views at unknown azimuths: every rotation relative to the first view within 10° (median 6°), the frame normalised."""
    masks, cams = l_shape
    res = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options())
    err = relative_rotation_deg(res.cameras.R, cams.R)
    assert float(err.max()) < 10.0 and float(err.median()) < 6.0, err
    assert torch.allclose(res.cameras.K, cams.K) and torch.equal(res.cameras.size, cams.size)
    assert res.score > 0.97 and res.report["score"] == pytest.approx(res.hypotheses[0].score)
    # The frame: +Y up (no roll: every camera's right axis horizontal), the cameras around the origin at a common distance.
    assert float(res.cameras.R[:, 0, 1].abs().max()) < 0.05
    dist = res.cameras.centers.norm(dim=-1)
    assert float(dist.max() / dist.min()) < 1.1 and 0.8 < float(dist.mean()) < 3.0
    json.dumps(res.report)


def test_searches_side_by_side_give_the_same_cameras(l_shape):
    """workers=2 runs the coarse searches and the refinements on two threads: the same hypotheses, bit for bit."""
    masks, cams = l_shape
    one = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(workers=1, restarts=1))
    two = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(workers=2, restarts=1))
    assert len(one.hypotheses) == len(two.hypotheses) >= 2
    for a, b in zip(one.hypotheses, two.hypotheses):
        assert torch.equal(a.params, b.params) and a.origin == b.origin


def test_coherence_prefers_the_true_cameras(l_shape):
    """The measure itself: one view turned by 25° about the object loses coherence, in any frame and scale."""
    masks, cams = l_shape
    true = silhouette_coherence(masks, cams)
    wrong = cameras([10.0, 55.0, 155.0, 190.0, 250.0, 320.0])
    bad = silhouette_coherence(masks, wrong)
    assert float(true.mean()) > 0.98 and float(bad.mean()) < float(true.mean()) - 0.01
    assert float(bad[2]) < float(true[2]) - 0.02  # the moved view is the one least explained
    scaled = Cameras(cams.K, cams.R, cams.t * 3.0, cams.size)  # the whole scene 3× larger
    assert torch.allclose(silhouette_coherence(masks, scaled), true, atol=0.02)


def test_feature_pairs_enter_the_score(l_shape):
    masks, cams = l_shape
    good = ViewPair(0, 1, cams.R[1] @ cams.R[0].T, 60, 1.0)
    check = pose_check(masks, cams, [good])
    assert check["features"] == pytest.approx(CoherencePoseOptions().feature_weight / len(cams), rel=1e-3)
    wrong = ViewPair(0, 1, cams.R[0] @ cams.R[0].T, 60, 1.0)  # a pair claiming no rotation between views 35° apart
    assert pose_check(masks, cams, [wrong])["features"] < 0.2 * check["features"]


def test_half_turn_hypotheses_are_returned_and_ranked():
    """A box looks the same after a half turn about +Y (and its mirror planes allow more): the
    result keeps the alternatives that explain the silhouettes as well, ranked, and says so."""
    cams = cameras([20.0, 110.0, 200.0, 290.0])
    masks = box_masks(BOX, cams, 137)
    res = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(refine_hypotheses=3))
    scores = [h.score for h in res.hypotheses]
    assert len(scores) >= 3 and scores == sorted(scores, reverse=True)
    assert res.score > 0.99 and float(silhouette_coherence(masks, cams).mean()) > res.score - 0.01  # the truth is one of the equally good sets
    alts = res.report["alternatives"]
    assert res.report["ambiguous"] and any(a["equally_good"] and a["max_view_rotation_from_best_deg"] > 150 for a in alts), alts
    assert any(h.origin.startswith("mirror of") for h in res.hypotheses)
    # Every hypothesis is its own camera set in the normalised frame, not a copy of the best.
    assert all(float(relative_rotation_deg(h.cameras.R, res.cameras.R).max()) > 10 for h in res.hypotheses[1:])


@pytest.mark.parametrize(
    "case, message",
    [("one view", "at least 2 views"), ("empty mask", "empty (or tiny) mask"), ("bad masks", "masks must be (V, H, W)"), ("bad K", "K must be")],
)
def test_bad_input_is_a_one_line_p2v_error(l_shape, case, message):
    masks, cams = l_shape
    K = cams.K
    if case == "one view":
        masks = masks[:1]
    elif case == "empty mask":
        masks = masks.clone()
        masks[2] = 0
    elif case == "bad masks":
        masks = masks[0]
    else:
        K = K[:2]
    with pytest.raises(P2VError) as e:
        estimate_coherence_poses(masks, K)
    assert isinstance(e.value, CoherencePoseError)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_poses_command_coherence_writes_cameras_and_report(tmp_path):
    """The bundled example car, four views, no network: cameras.json + report.json, errors against its cameras."""
    from calib.conversions import read_cameras_json, write_cameras_json

    paths = [CAR / "rendering" / f"{i:02d}.png" for i in range(4)]
    meta = np.loadtxt(CAR / "rendering" / "rendering_metadata.txt")[:4]
    gt = r2n2_cameras(meta, 137)
    ref = tmp_path / "gt.json"
    write_cameras_json(ref, gt, [p.name for p in paths])
    out = tmp_path / "p"
    assert main(["poses", *map(str, paths), "--method", "coherence", "--reference", str(ref), "--out", str(out)]) == 0
    est, names = read_cameras_json(out / "cameras.json")
    assert names == [p.name for p in paths] and est.K.shape == (4, 3, 3) and torch.equal(est.size, gt.size)
    rep = json.loads((out / "report.json").read_text())
    assert rep["poses"] == "coherence" and rep["frame"] == "free" and rep["method"] == "coherence"
    assert len(rep["coherence_poses"]["views"]) == 4 and rep["coherence_poses"]["score"] > 0.9
    rel = rep["evaluation"]["rotation_relative_to_first_deg"]
    assert len(rel) == 3 and all(0 <= r <= 180 for r in rel)


def test_poses_command_coherence_with_one_view_is_one_line_and_nonzero(tmp_path, capsys):
    rc = main(["poses", str(CAR / "rendering" / "00.png"), "--method", "coherence", "--out", str(tmp_path / "p")])
    assert rc != 0
    err = capsys.readouterr().err.strip()
    assert "at least 2 views" in err and len(err.splitlines()) == 1


# --- --poses auto: the image check between the sources --------------------------------------


def test_the_image_check_prefers_the_shape_prior_unless_coherence_explains_the_images_better(l_shape):
    from p2v.pose_prior import AUTO_KEEP_SCORE, AUTO_MARGIN, choose_by_check

    masks, cams = l_shape
    keep = list(range(len(cams)))
    off = cameras([10.0, 55.0, 175.0, 190.0, 250.0, 320.0])  # one view 45° off: the silhouettes are not explained
    pick, reasons, report = choose_by_check([("shape", off, keep), ("coherence", cams, keep)], masks)
    assert pick == 1 and report["shape"]["score"] < AUTO_KEEP_SCORE <= report["coherence"]["score"]
    assert "chose coherence" in reasons[0]
    pick, _, _ = choose_by_check([("shape", cams, keep), ("coherence", cams, keep)], masks)
    assert pick == 0  # equally good: the preferred source
    # One view 25° off still explains the silhouettes (above the bar): the preferred source is kept
    # although coherence scores higher by more than the margin, which alone would choose it.
    near = cameras([10.0, 55.0, 155.0, 190.0, 250.0, 320.0])
    pick, reasons, report = choose_by_check([("shape", near, keep), ("coherence", cams, keep)], masks)
    assert report["coherence"]["score"] > report["shape"]["score"] + AUTO_MARGIN and report["shape"]["score"] >= AUTO_KEEP_SCORE
    assert pick == 0 and "reaches" in reasons[0]
    assert choose_by_check([("shape", near, keep), ("coherence", cams, keep)], masks, keep_at=None)[0] == 1
    # Two views: the scores are reported, the preferred order decides.
    two = [0, 2]
    pick, reasons, report = choose_by_check([("shape", off[torch.tensor(two)], [0, 1]), ("coherence", cams[torch.tensor(two)], [0, 1])], masks[torch.tensor(two)])
    assert pick == 0 and "cannot rank" in reasons[0] and set(report) == {"shape", "coherence"}


def test_auto_poses_with_colmap_and_the_shape_prior_failing_come_from_coherence(checkpoints, monkeypatch, tmp_path):
    import p2v.pose_prior as pp
    from calib import colmap
    from calib.colmap import PoseEstimationError
    from calib.shape_poses import ShapePoseError

    def no_colmap(*a, **k):
        raise PoseEstimationError("COLMAP could not initialise a model")

    def no_shape(*a, **k):
        raise ShapePoseError("no view matches the shape's silhouette")

    monkeypatch.setattr(colmap, "estimate_poses", no_colmap)
    monkeypatch.setattr(pp, "shape_poses", no_shape)
    paths = [CAR / "rendering" / f"{i:02d}.png" for i in range(4)]
    out = tmp_path / "p"
    assert main(["poses", *map(str, paths), "--method", "auto", "--model", str(checkpoints["uncalibrated"]), "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["poses"] == "coherence" and rep["frame"] == "free"
    assert "COLMAP failed" in rep["pose_reason"] and "shape prior failed" in rep["pose_reason"]
    assert rep["registered"] == [p.name for p in paths]


def test_compare_has_a_calibrated_coherence_row(checkpoints, tmp_path):
    out = tmp_path / "c"
    rc = main(["compare", "--data", str(EXAMPLE), "--views", "1", "4", "--routes", "uncalibrated", "calibrated-coherence", "--categories", "02958343",
               "--model", str(checkpoints["uncalibrated"]), "--lsm-model", str(checkpoints["calibrated"]), "--no-fscore", "--out", str(out)])
    assert rc == 0
    row = json.loads((out / "compare.json").read_text())["routes"]["calibrated-coherence"]
    assert row["1"]["failed_poses"] == 1 and row["1"]["pose_branches"] == {"none": 1}  # one view: the uncalibrated fallback
    four = row["4"]
    assert four["pose_branches"] == {"coherence": 1} and four["failed_poses"] == 0 and 0 <= four["iou"] <= 1
    assert 0 <= four["rotation_error_deg_median"] <= 180 and four["pose_seconds_per_object"] > 0


def test_alternation_with_a_reconstruction_pulls_a_wrong_view_back(l_shape):
    """The hook: a reconstruction (here the exact voxels, in the cameras' frame) refines the poses with coherence."""
    from calib.coherence_poses import CoherencePoseResult, alternate
    from p2v.grid import GridPlacement

    masks, cams = l_shape
    off = cameras([10.0, 55.0, 138.0, 190.0, 250.0, 320.0])  # view 2 8° off
    grid = GridPlacement(32)
    c = grid.centers()
    occ = torch.zeros(32, 32, 32)
    for ctr, h in L_SHAPE:
        occ = torch.maximum(occ, ((c - torch.tensor(ctr)).abs() <= torch.tensor(h) + 0.5 / 32).all(-1).float())
    calls = []

    def reconstruct(cm: Cameras):
        calls.append(len(cm))
        return occ, grid

    out = alternate(masks, CoherencePoseResult(off, silhouette_coherence(masks, off), [], {}), reconstruct, rounds=1)
    err = relative_rotation_deg(out.cameras.R, cams.R)
    assert calls == [6] and out.report["alternation"]["kept"]
    assert float(err[2]) < 6.0 and float(err.max()) < 8.0, err  # measured: 8° → 2.3°, the others within 5.2°


def test_the_coordinate_scans_turn_view_0_too(l_shape):
    """The others right among themselves but all a third of a turn off view 0 (a state no
    single other view can leave): the scans turn view 0 and fix the gauge again."""
    from calib import coherence_poses as cp

    masks, cams = l_shape
    options = r2n2_coherence_options(passes=1)
    m, K = cp._check_inputs(masks, cams.K, options)
    views = cp._prepare(m, K, options)
    start, radius = cp._initial_params(m, K, options)
    az = torch.deg2rad(torch.tensor([10.0, 55.0, 130.0, 190.0, 250.0, 320.0]) - 10.0)
    sign = min((1.0, -1.0), key=lambda s: float(relative_rotation_deg(cp.pose_from_params(_with_azimuths(start, s * az))[0], cams.R).max()))
    assert float(relative_rotation_deg(cp.pose_from_params(_with_azimuths(start, sign * az))[0], cams.R).max()) < 5.0
    off = sign * az + torch.tensor([0.0] + [2 * np.pi / 3] * 5)
    assert float(relative_rotation_deg(cp.pose_from_params(_with_azimuths(start, off))[0], cams.R).median()) > 60.0
    state = cp._State(views, _with_azimuths(start, off), radius, options.depth_samples, (), options)
    cp._search(state, [], options)
    assert float(state.params[0, 0]) == 0.0
    assert float(relative_rotation_deg(cp.pose_from_params(state.params)[0], cams.R).max()) < 10.0


def _with_azimuths(params: torch.Tensor, azimuths: torch.Tensor) -> torch.Tensor:
    p = params.clone()
    p[:, 0] = azimuths
    return p


def test_the_frame_is_turned_to_the_hulls_box_and_look_at_follows():
    """``align_yaw``: the L-shaped object (boxes on the data set's axes) seen from azimuths 35°, 80°, …
    lands in a frame whose x and z axes are its box's (the turn between the estimate's frame and the
    data set's is a multiple of 90° about +Y); without it the frame keeps view 0's azimuth (35° off).
    ``look_at`` is where the cameras look in either."""
    from calib.align import first_view_gauge, optical_axes_center

    cams = cameras([35.0, 80.0, 155.0, 215.0, 275.0, 345.0])
    masks = box_masks(L_SHAPE, cams, 137)
    for align, aligned in ((True, True), (False, False)):
        res = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(align_yaw=align))
        _, M, _ = first_view_gauge(res.cameras, cams, res.look_at)
        turn = math.degrees(math.atan2(M[0, 2], M[0, 0]))  # M: a turn about +Y (roll-free, Y up)
        off = abs((turn + 45.0) % 90.0 - 45.0)
        assert (off < 6.0) == aligned, (align, turn)
        assert abs(M[1, 1]) > 0.99
        np.testing.assert_allclose(optical_axes_center(res.cameras), res.look_at.numpy(), atol=0.05)
        assert ("yaw_deg" in res.report["frame"]) and (align or res.report["frame"]["yaw_deg"] == 0.0)


def test_feature_pairs_are_the_same_on_one_and_two_threads_and_near_the_true_rotations():
    from calib.coherence_poses import match_views
    from p2v.data.r2n2 import read_metadata

    folder = CAR / "rendering"
    rgba = [np.asarray(cv2.cvtColor(cv2.imread(str(folder / f"{i:02d}.png"), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)) for i in range(8)]
    images = [a[..., :3].copy() for a in rgba]
    masks = torch.from_numpy(np.stack([a[..., 3] for a in rgba])).float() / 255.0
    one, two = match_views(images, masks, workers=1), match_views(images, masks, workers=2)
    assert one, "the textured car gives feature pairs"
    assert [(p.i, p.j, p.inliers) for p in one] == [(p.i, p.j, p.inliers) for p in two]
    assert all(torch.equal(a.rotation, b.rotation) for a, b in zip(one, two))
    assert [(p.i, p.j) for p in one] == sorted((p.i, p.j) for p in one)
    gt = r2n2_cameras(read_metadata(folder / "rendering_metadata.txt")[:8], masks.shape[-1])
    errors = []
    for p in one:
        true = gt.R[p.j].double() @ gt.R[p.i].double().T
        errors.append(math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(p.rotation.double() @ true.T)) - 1) / 2)))))
    assert np.median(errors) < 10.0, errors
