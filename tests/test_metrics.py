"""IoU, F-Score@1 %, the accumulator and the high-resolution protocol, on hand-computed cases."""

import json

import numpy as np
import pytest
import torch

from p2v.metrics import (
    IOU_THRESHOLDS,
    MetricAccumulator,
    fscore,
    fscore_points,
    iou,
    iou_upsampled,
    sample_surface,
    surface_mesh,
    upsample_volume,
)


def box(r: int, lo, hi) -> np.ndarray:
    v = np.zeros((r, r, r), dtype=bool)
    v[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    return v


# --------------------------------------------------------------------------- IoU


def test_iou_small_grid_every_threshold():
    pred = torch.tensor([0.1, 0.2, 0.3, 0.45, 0.5, 0.9, 0.0, 0.3]).reshape(1, 2, 2, 2)
    gt = torch.tensor([0, 1, 1, 0, 1, 1, 0, 0], dtype=torch.bool).reshape(1, 2, 2, 2)
    # t=0.2: pred = {1,2,3,4,5,7}, gt = {1,2,4,5}: 4/6.   t=0.3: {2,3,4,5,7}: 3/6.
    # t=0.4: {3,4,5}: 2/5.   t=0.5: {4,5}: 2/4.   (">=": the 0.3 voxels count at t=0.3.)
    out = iou(pred, gt)
    assert out.shape == (1, 4)
    assert torch.allclose(out[0], torch.tensor([4 / 6, 3 / 6, 2 / 5, 2 / 4]))


def test_iou_batch_numpy_float_gt_and_empty_cases():
    r = 4
    pred = np.zeros((3, r, r, r), np.float32)
    gt = np.zeros((3, r, r, r), np.float32)
    pred[1, 0, 0, 0] = 0.9  # predicted voxel, empty ground truth → 0
    gt[2, 1, 1, 1] = 1.0  # missed voxel → 0
    out = iou(pred, gt, thresholds=(0.3,))
    assert out.shape == (3, 1)
    assert out[:, 0].tolist() == [1.0, 0.0, 0.0]  # both empty → 1 (documented)


def test_iou_cube_shifted_by_one_voxel():
    # Two 10³ cubes offset by one voxel in x: intersection 9·10², union 11·10².
    a = box(32, (5, 5, 5), (15, 15, 15))
    b = box(32, (6, 5, 5), (16, 15, 15))
    out = iou(torch.from_numpy(b).float(), torch.from_numpy(a))
    assert torch.allclose(out, torch.full((1, 4), 9 / 11))
    assert torch.allclose(iou(torch.from_numpy(a).float(), torch.from_numpy(a)), torch.ones(1, 4))


def test_iou_numpy_and_torch_paths_agree():
    from p2v.metrics import _iou_numpy, _iou_torch

    torch.manual_seed(1)
    p = torch.rand(3, 6**3)
    p[0, :5] = 0.3  # ties at a threshold
    g = torch.rand(3, 6**3) > 0.6
    g[2] = False
    p[2] = 0.0  # empty union
    assert torch.equal(_iou_numpy(p, g, IOU_THRESHOLDS), _iou_torch(p, g, IOU_THRESHOLDS))
    assert iou(p.view(3, 6, 6, 6).bfloat16().requires_grad_(), g.view(3, 6, 6, 6)).shape == (3, 4)


def test_iou_rejects_shape_mismatch():
    with pytest.raises(ValueError, match="differ in shape"):
        iou(torch.zeros(1, 4, 4, 4), torch.zeros(1, 8, 8, 8))


# --------------------------------------------------------------------------- F-Score


def test_fscore_identical_volumes_is_one():
    gt = box(32, (8, 6, 9), (20, 25, 17))
    assert fscore(gt.astype(np.float32), gt, level=0.5) == 1.0
    # A confident prediction thresholded at 0.3 lies 0.2 voxel outside the 0.5 surface of
    # the same grid: still well inside the 0.32-voxel threshold on the flat faces.
    assert fscore(gt.astype(np.float32), gt) > 0.8


def test_fscore_shifted_copy_below_and_above_threshold():
    # A 12³ box and a copy shifted by exactly 1 voxel in x, both surfaces at level 0.5.
    # Same topology and seed → every predicted point is a ground-truth point + (1, 0, 0).
    gt = box(32, (10, 10, 10), (22, 22, 22))
    shifted = box(32, (11, 10, 10), (23, 22, 22)).astype(np.float32)
    # Threshold 0.05·32 = 1.6 voxels > the shift: every point has its twin within 1 voxel.
    assert fscore(shifted, gt, threshold_fraction=0.05, level=0.5) == 1.0
    # Threshold 0.025·32 = 0.8 voxels < the shift. The marching-cubes surface of the box is
    # 6 flat 11×11 faces, 12 chamfers 11 long and 0.5·√2 wide, tiny corners: area ≈ 821.
    # Far (> 0.8) from the other surface: the outer +x face (121, at distance 1), the inner
    # -x face except a 0.3-wide band along its border (121·(10.4/11)² = 108.2) and 47 % of
    # the four outer chamfers (0.471·31.1 = 14.6). P ≈ 1 − 243.8/821 = 0.703 and R the same
    # by symmetry; finite sampling makes the effective distance a little smaller.
    f, p, r = fscore(shifted, gt, threshold_fraction=0.025, level=0.5, return_pr=True)
    assert p == pytest.approx(0.703, abs=0.025) and r == pytest.approx(0.703, abs=0.025)
    assert f == pytest.approx(2 * p * r / (p + r))


def test_fscore_empty_cases_and_batch():
    r = 16
    empty = np.zeros((r, r, r), np.float32)
    shape = box(r, (4, 4, 4), (10, 10, 10))
    assert fscore(empty, np.zeros((r, r, r), bool)) == 1.0  # nothing predicted, nothing there
    assert fscore(empty + 0.29, shape) == 0.0  # nothing reaches the 0.3 level
    assert fscore(shape.astype(np.float32), np.zeros((r, r, r), bool)) == 0.0
    batch_pred = np.stack([shape.astype(np.float32), empty])
    batch_gt = np.stack([shape, shape])
    out = fscore(torch.from_numpy(batch_pred), torch.from_numpy(batch_gt), level=0.5, workers=2)
    assert isinstance(out, np.ndarray) and out.tolist() == [1.0, 0.0]


def test_fscore_points_counts_strictly_below_distance():
    g = np.array([[0.0, 0, 0], [10, 0, 0]])
    p = np.array([[0.5, 0, 0], [10, 1.0, 0], [20, 0, 0]])
    f, prec, rec = fscore_points(p, g, distance=1.0)
    assert prec == pytest.approx(1 / 3) and rec == pytest.approx(1 / 2)  # 1.0 is not < 1.0
    assert f == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))


def test_surface_sampling_is_uniform_by_area_and_seeded():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [3, 0, 0], [0, 3, 0]])
    verts[3:, 2] = 5.0  # a second triangle 9× the area, at z = 5
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    pts = sample_surface(verts, faces, 20000, seed=3)
    assert np.allclose(pts, sample_surface(verts, faces, 20000, seed=3))
    assert (pts[:, 2] == 5).mean() == pytest.approx(0.9, abs=0.01)
    big = pts[pts[:, 2] == 5]
    assert (big[:, 0] + big[:, 1] <= 3 + 1e-9).all() and (big[:, :2] >= -1e-12).all()


def test_surface_mesh_is_in_unpadded_index_units():
    v = box(8, (0, 2, 2), (3, 5, 5)).astype(np.float32)  # touches the x = 0 border
    verts, _ = surface_mesh(v, 0.5)
    # Faces halfway between occupied and empty voxel centres, closed at the border (x = -0.5).
    assert verts[:, 0].min() == pytest.approx(-0.5) and verts[:, 0].max() == pytest.approx(2.5)
    assert verts[:, 1].min() == pytest.approx(1.5) and verts[:, 1].max() == pytest.approx(4.5)


# --------------------------------------------------------------------------- accumulator


def test_accumulator_means_over_samples_and_categories_differ():
    acc = MetricAccumulator({"03001627": "chair", "02691156": "aeroplane"})
    acc.add(["03001627", "03001627", "02691156"], {"iou@0.3": [0.9, 0.7, 0.2]}, key=("pix2vox_f", 1))
    acc.add(["03001627"], {"iou@0.3": torch.tensor([0.8])}, key=("pix2vox_f", 1))
    acc.add("02691156", {"iou@0.3": np.array([0.5])}, key=("pix2vox_f", 2), sample_ids="m9")  # one sample
    s = acc.summary()
    json.dumps(s)  # JSON-ready
    g = s["pix2vox_f/1"]
    assert g["key"] == ["pix2vox_f", 1] and g["n_samples"] == 4 and g["n_categories"] == 2
    # Samples: (0.9 + 0.7 + 0.2 + 0.8) / 4 = 0.65. Categories: chair 0.8, aeroplane 0.2 → 0.5.
    assert g["mean_over_samples"]["iou@0.3"] == pytest.approx(0.65)
    assert g["mean_over_categories"]["iou@0.3"] == pytest.approx(0.5)
    assert g["per_category"]["03001627"] == {"name": "chair", "n": 3, "iou@0.3": pytest.approx(0.8)}
    assert s["pix2vox_f/2"]["mean_over_samples"]["iou@0.3"] == pytest.approx(0.5)
    assert acc.mean("iou@0.3", ("pix2vox_f", 1), over="categories") == pytest.approx(0.5)
    assert len(acc) == 5 and len(acc.records()) == 5


def test_accumulator_add_iou_names_columns_and_checks_input():
    acc = MetricAccumulator()
    ious = iou(torch.rand(3, 4, 4, 4), torch.rand(3, 4, 4, 4) > 0.5)
    acc.add_iou(["a", "b", "b"], ious, key="lsm", sample_ids=["m1", "m2", "m3"], extra={"fscore@1%": [0.1, 0.2, 0.3]})
    acc.add(["b"], {"iou@0.3": [1.0]}, key="lsm")  # a sample without an F-Score
    s = acc.summary()["lsm"]
    assert list(s["mean_over_samples"]) == [f"iou@{t:g}" for t in IOU_THRESHOLDS] + ["fscore@1%"]
    assert s["mean_over_samples"]["iou@0.3"] == pytest.approx((float(ious[:, 1].sum()) + 1.0) / 4)
    assert s["n_samples"] == 4 and s["per_category"]["b"]["n"] == 3
    assert s["mean_over_samples"]["fscore@1%"] == pytest.approx(0.2)
    assert s["mean_over_categories"]["fscore@1%"] == pytest.approx((0.1 + 0.25) / 2)
    assert acc.records()[0]["sample_id"] == "m1" and acc.records()[0]["fscore@1%"] == 0.1
    assert "fscore@1%" not in acc.records()[3]
    with pytest.raises(ValueError, match="2 values for 3 samples"):
        acc.add(["a", "b", "c"], {"x": [1.0, 2.0]})
    with pytest.raises(ValueError, match="non-finite"):
        acc.add(["a"], {"x": [float("nan")]})


# --------------------------------------------------------------------------- high resolution


def test_upsample_nearest_repeats_and_trilinear_follows_voxel_centres():
    x = torch.rand(3, 4, 4, 4)
    up = upsample_volume(x, 8, mode="nearest", chunk_size=2)
    assert torch.equal(up, x.repeat_interleave(2, 1).repeat_interleave(2, 2).repeat_interleave(2, 3))
    # A linear ramp over voxel centres: trilinear (align_corners=False) reproduces it at the
    # fine centres that lie between coarse centres, i.e. both grids cover the same cube.
    r, s = 8, 32
    ramp = ((torch.arange(r) + 0.5) / r).view(1, r, 1, 1).expand(1, r, r, r)
    fine = upsample_volume(ramp, s)
    expect = (torch.arange(s) + 0.5) / s
    inner = slice(2, s - 2)  # the border replicates the outermost coarse voxel
    assert torch.allclose(fine[0, inner, 3, 5], expect[inner], atol=1e-6)


def test_iou_upsampled_matches_full_upsampling_in_chunks():
    torch.manual_seed(0)
    pred = torch.rand(3, 8, 8, 8)
    gt = torch.rand(3, 16, 16, 16) > 0.5
    full = iou(upsample_volume(pred, 16), gt)
    assert torch.allclose(iou_upsampled(pred, gt, chunk_size=1), full)
    assert torch.allclose(iou_upsampled(pred, gt, chunk_size=3), full)
