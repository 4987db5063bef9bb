"""The conventions of docs/conventions.md, held by tests."""

import numpy as np
import pytest
import torch

from calib.cameras import Cameras, look_at, r2n2_camera, r2n2_cameras, r2n2_intrinsics
from p2v.data.binvox import encode_binvox, parse_binvox, read_binvox, write_binvox
from p2v.errors import P2VError
from p2v.grid import GridPlacement


def test_r2n2_focal_is_blender_default():
    K = r2n2_intrinsics(137)
    assert K[0, 0] == pytest.approx(149.84375)
    assert K[0, 2] == pytest.approx(68.5) and K[1, 2] == pytest.approx(68.5)


def test_r2n2_camera_looks_at_origin_with_y_up():
    K, R, t = r2n2_camera(90.0, 30.0, 0.0, 0.8, 137)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    C = -R.T @ t
    d = 0.8 * 1.75
    assert np.allclose(C, d * np.array([0.0, 0.5, np.cos(np.radians(30))]), atol=1e-9)
    # The origin projects to the image centre, a point above it projects above the centre (smaller v).
    cams = r2n2_cameras(np.array([[90.0, 30.0, 0.0, 0.8, 25.0]]), 137)
    uv, z = cams.project(torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.2, 0.0]]]))
    assert torch.allclose(uv[0, 0], torch.tensor([68.5, 68.5]))
    assert uv[0, 1, 1] < 68.5 and z[0, 0] == pytest.approx(d)


def test_camera_right_axis_is_image_right():
    # A camera on +Z looking at the origin: world +X appears to the right (larger u).
    R, t = look_at(np.array([0.0, 0.0, 2.0]))
    cams = Cameras(torch.tensor(r2n2_intrinsics(100))[None].float(), torch.tensor(R)[None].float(), torch.tensor(t)[None].float(), torch.tensor([[100.0, 100.0]]))
    uv, _ = cams.project(torch.tensor([[[0.1, 0.0, 0.0]]]))
    assert uv[0, 0, 0] > 50


def test_resize_and_crop_update_K_consistently():
    cams = r2n2_cameras(np.array([[10.0, 27.0, 0.0, 0.7, 25.0]]), 137)
    pts = torch.tensor([[[0.1, -0.2, 0.3]]])
    uv, _ = cams.project(pts)
    crop = cams.cropped(4.5, 4.5, 128, 128).resized(224, 224)
    uv2, _ = crop.project(pts)
    assert torch.allclose(uv2, (uv - 4.5) * 224 / 128, atol=1e-4)


def test_grid_centers_follow_placement():
    g = GridPlacement(4, (-0.5, -0.5, -0.5), 1.0)
    c = g.centers()
    assert c.shape == (4, 4, 4, 3)
    assert torch.allclose(c[0, 1, 3], torch.tensor([-0.375, -0.125, 0.375]))
    assert np.allclose(g.world_to_index(g.index_to_world(np.array([1.0, 2.0, 3.0]))), [1, 2, 3])


def test_binvox_round_trip_keeps_header(tmp_path):
    rng = np.random.default_rng(0)
    occ = rng.random((32, 32, 32)) > 0.7
    occ[:, :5] = True  # long runs (> 255) exercise the run splitting
    placement = GridPlacement(32, (-0.31, -0.12, -0.45), 0.93)
    path = tmp_path / "model.binvox"
    write_binvox(path, occ, placement)
    back, pl = read_binvox(path)
    assert np.array_equal(back, occ)
    assert pl == placement


def test_binvox_order_is_xzy_on_disk():
    occ = np.zeros((2, 2, 2), bool)
    occ[0, 0, 1] = True  # x=0, y=0, z=1 -> linear index x*4 + z*2 + y = 2
    raw = encode_binvox(occ)
    body = raw[raw.index(b"data\n") + 5 :]
    flat = np.repeat(np.frombuffer(body, np.uint8)[0::2], np.frombuffer(body, np.uint8)[1::2])
    assert flat.tolist() == [0, 0, 1, 0, 0, 0, 0, 0]


@pytest.mark.parametrize(
    "raw, msg",
    [
        (b"", "binvox"),
        (b"#binvox 1\ndim 2 2 2\ndata\n\x00", "truncated"),
        (b"#binvox 1\ndim 2 2 2\ndata\n\x00\x07", "holds 7 voxels"),
        (b"#binvox 1\ndim 2 3 2\ndata\n\x00\x0c", "cubic"),
        (b"#binvox 1\ndim 2 2 2\nscale -1\ndata\n\x00\x08", "scale > 0"),
        (b"hello\n", "magic"),
    ],
)
def test_binvox_bad_input_is_a_clear_error(raw, msg):
    with pytest.raises(P2VError, match=msg):
        parse_binvox(raw, "x.binvox")
