"""The calibrated route (lsm_fusion): unprojection geometry, fusions, shapes, augmentation."""

import math

import numpy as np
import pytest
import torch

from calib.cameras import look_at, project_points, r2n2_cameras
from lsm_fusion import LSMConfig, LSMFusionNet, build_lsm, count_parameters, grid_centers, unproject_features
from lsm_fusion.augment import apply_yaw, random_yaw, rotate_cameras_yaw, rotate_voxels_yaw, yaw_matrix
from lsm_fusion.gru import ConvGRU3d
from p2v.grid import GridPlacement

# A real R2N2 metadata line (FACTS §1).
R2N2_ROW = [222.956664706, 28.6626066017, 0.0, 0.926673522361, 25.0]


def _one_camera(K, R, t, size):
    as_t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]  # noqa: E731
    return as_t(K), as_t(R), as_t(t), as_t(size)


def test_grid_centers_match_grid_placement():
    tr = torch.tensor([[-0.5, -0.5, -0.5], [0.1, -0.3, 0.25]])
    sc = torch.tensor([1.0, 0.8])
    got = grid_centers(tr, sc, 8)
    assert got.shape == (2, 8, 8, 8, 3)
    for b in range(2):
        ref = GridPlacement(8, tuple(tr[b].tolist()), float(sc[b])).centers()
        assert torch.allclose(got[b], ref, atol=1e-6)


def test_bright_pixel_lights_exactly_its_voxel_column():
    # Camera on the line through the centre of voxel column (i0, j0, :), looking along +z,
    # with a focal long enough that neighbouring columns project more than one feature
    # pixel away. The feature map (half the image) is zero except one pixel, whose centre
    # the column projects onto: exactly that column gets the value, all along the ray.
    res, i0, j0 = 32, 20, 9
    x0, y0 = -0.5 + (i0 + 0.5) / res, -0.5 + (j0 + 0.5) / res
    W = H = 64
    f = 256.0
    # Feature pixel (fi, fj) of the 32² map covers image pixels [2fi, 2fi + 2): its centre is
    # image pixel (2fi + 1). Put the principal point there.
    fi, fj = 17, 13
    K = [[f, 0, 2 * fi + 1], [0, f, 2 * fj + 1], [0, 0, 1]]
    C = np.array([x0, y0, -1.5])
    R = np.eye(3)
    t = -R @ C
    Kt, Rt, tt, size = _one_camera(K, R, t, [W, H])
    feats = torch.zeros(1, 1, H // 2, W // 2)
    feats[0, 0, fj, fi] = 1.0
    centers = grid_centers(torch.full((1, 3), -0.5), torch.ones(1), res)
    out = unproject_features(feats, Kt, Rt, tt, size, centers, depth_channel=False, validity_channel=False)
    assert out.shape == (1, 1, res, res, res)
    expected = torch.zeros(res, res, res)
    expected[i0, j0, :] = 1.0
    assert torch.allclose(out[0, 0], expected, atol=1e-5)
    # The lit voxels lie on the line through the camera centre and that pixel's ray.
    lit = centers[0][out[0, 0] > 0.5]  # (32, 3)
    ray = np.array([0.0, 0.0, 1.0])
    rel = lit.numpy() - C
    dist = np.linalg.norm(rel - (rel @ ray)[:, None] * ray, axis=1)
    assert lit.shape[0] == res and dist.max() < 1e-6


def test_bilinear_sampling_matches_a_hand_projection():
    # A generic camera (look_at from an oblique position): every voxel's sampled value of a
    # one-hot feature map equals the bilinear weight of that pixel at the voxel's projection,
    # computed here with numpy from the convention's formulas.
    res, W, H = 16, 96, 64
    C = np.array([1.1, 0.7, -0.9])
    R, t = look_at(C)
    K = np.array([[110.0, 0, 47.0], [0, 105.0, 33.0], [0, 0, 1]])
    feats = torch.zeros(1, 1, H // 2, W // 2)
    fi, fj = 23, 15
    feats[0, 0, fj, fi] = 1.0
    centers = grid_centers(torch.full((1, 3), -0.5), torch.ones(1), res)
    out = unproject_features(feats, *_one_camera(K, R, t, [W, H]), centers, depth_channel=False, validity_channel=False)
    X = centers[0].reshape(-1, 3).double().numpy()
    cam = X @ R.T + t
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    # Continuous feature-map coordinates (corner origin), pixel centres at i + 0.5.
    fu, fv = u / 2.0, v / 2.0
    w = np.clip(1 - np.abs(fu - (fi + 0.5)), 0, None) * np.clip(1 - np.abs(fv - (fj + 0.5)), 0, None)
    assert (w > 0).sum() > 5  # the test is not vacuous
    assert np.allclose(out[0, 0].reshape(-1).numpy(), w, atol=1e-5)


def test_validity_and_depth_channels():
    # Camera at the grid centre looking along +z: the back half is behind it, the sides of the
    # front half are outside its narrow field of view.
    res, W, H = 8, 32, 32
    K = np.array([[40.0, 0, 16.0], [0, 40.0, 16.0], [0, 0, 1]])
    R, t = np.eye(3), np.zeros(3)
    feats = torch.ones(1, 3, H // 2, W // 2)
    centers = grid_centers(torch.full((1, 3), -0.5), torch.ones(1), res)
    out = unproject_features(feats, *_one_camera(K, R, t, [W, H]), centers)
    assert out.shape == (1, 5, res, res, res)
    valid, depth = out[0, 4], out[0, 3]
    X = centers[0].numpy()
    z = X[..., 2]
    u = 40 * X[..., 0] / np.where(z > 0, z, 1) + 16
    v = 40 * X[..., 1] / np.where(z > 0, z, 1) + 16
    expected = (z > 0) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    assert 0 < expected.sum() < res**3 // 2
    assert torch.equal(valid.bool(), torch.from_numpy(expected))
    assert torch.all(valid[:, :, : res // 2] == 0)  # behind the camera
    assert torch.all(out[0, :3][:, ~torch.from_numpy(expected)] == 0)  # features zeroed
    # Depth relative to the grid centre's depth (0 here), in grid sides.
    assert torch.allclose(depth, torch.from_numpy(z).float(), atol=1e-6)


def test_r2n2_camera_origin_samples_image_centre():
    # The project's camera convention end to end: a voxel centred at the world origin, seen by
    # an R2N2 camera (224 px), samples the image centre; a ramp feature map shows where.
    res, S = 32, 224
    cams = r2n2_cameras(np.array([R2N2_ROW]), S)
    tr = torch.full((1, 3), -(res // 2 + 0.5) / res)  # voxel (16, 16, 16) centred at 0
    centers = grid_centers(tr, torch.ones(1), res)
    assert torch.allclose(centers[0, 16, 16, 16], torch.zeros(3), atol=1e-6)
    h = w = S // 2
    cols = (torch.arange(w) + 0.5) / w
    rows = (torch.arange(h) + 0.5) / h
    ramp = torch.stack([cols.expand(h, w), rows[:, None].expand(h, w)])[None]  # u/W, v/H
    out = unproject_features(ramp, cams.K, cams.R, cams.t, cams.size, centers)
    assert torch.allclose(out[0, :2, 16, 16, 16], torch.tensor([0.5, 0.5]), atol=1e-5)
    assert out[0, 3, 16, 16, 16] == 1.0
    # Everywhere the projection is away from the border, the ramp reads back u/W, v/H.
    uv, _ = project_points(centers.reshape(1, -1, 3), cams.K, cams.R, cams.t)
    interior = ((uv > 2) & (uv < S - 2)).all(-1)[0]
    assert interior.sum() > 1000
    got = out[0, :2].reshape(2, -1)[:, interior].T
    assert torch.allclose(got, uv[0, interior] / S, atol=1e-4)


def _inputs(batch, views, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    meta = np.array([[(37 + 71 * i) % 360, 25 + 4 * (i % 2), 0.0, 0.8, 25.0] for i in range(batch * views)])
    cams = r2n2_cameras(meta, size)
    shape = lambda x: x.reshape(batch, views, *x.shape[1:])  # noqa: E731
    images = torch.randn(batch, views, 3, size, size, generator=g)
    return dict(
        images=images,
        K=shape(cams.K),
        R=shape(cams.R),
        t=shape(cams.t),
        image_size=shape(cams.size),
        grid_translate=torch.full((batch, 3), -0.5),
        grid_scale=torch.ones(batch),
    )


def test_gradients_reach_the_image_encoder():
    torch.manual_seed(0)
    # Narrow 3D layers keep the backward pass fast; the path to the encoder is the full one.
    model = build_lsm(fusion="mctx", image_size=64, grid_channels=8, unet3d_channels=(8, 16, 32))
    out = model(**_inputs(2, 2, 64))  # two objects: oneDNN's 3-D convolutions, not the slow native ones
    out.logits.square().mean().backward()
    grads = [p.grad for p in model.encoder.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    assert float(model.encoder.head.weight.grad.abs().sum()) > 0


def _permuted(inputs, order):
    return {k: (v[:, order] if k in ("images", "K", "R", "t", "image_size") else v) for k, v in inputs.items()}


@pytest.mark.parametrize("fusion", ["avg", "mctx"])
def test_avg_and_mctx_do_not_depend_on_view_order(fusion):
    torch.manual_seed(1)
    # Narrow 3-D layers and two objects: the property depends on neither, the cost does (with
    # one object of few channels PyTorch picks its slow native 3-D convolution, see
    # p2v.models.inference.MkldnnConv3d; with two, oneDNN's).
    model = build_lsm(fusion=fusion, image_size=64, grid_channels=8, unet3d_channels=(8, 16, 32)).eval()
    inputs = _inputs(2, 3, 64)
    with torch.no_grad():
        a = model(**inputs)
        b = model(**_permuted(inputs, [2, 0, 1]))
        fa, _ = model.fused_grid(**inputs)
        fb, _ = model.fused_grid(**_permuted(inputs, [2, 0, 1]))
    assert (a.logits - b.logits).abs().max() <= 1e-5
    assert (fa - fb).abs().max() <= 1e-5
    if fusion == "mctx":
        assert a.weights.shape == (2, 3, 1, 32, 32, 32)
        assert torch.allclose(a.weights.sum(1), torch.ones(2, 1, 32, 32, 32), atol=1e-5)
        assert torch.allclose(a.weights[:, [2, 0, 1]], b.weights, atol=1e-5)
    else:
        assert a.weights is None


def test_gru_depends_on_view_order():
    torch.manual_seed(2)
    model = build_lsm(fusion="gru", image_size=64, grid_channels=8, unet3d_channels=(8, 16, 32)).eval()
    inputs = _inputs(2, 3, 64)  # narrow, two objects (see above)
    with torch.no_grad():
        a = model(**inputs)
        b = model(**_permuted(inputs, [2, 0, 1]))
        fa, _ = model.fused_grid(**inputs)
        fb, _ = model.fused_grid(**_permuted(inputs, [2, 0, 1]))
    # The fused grid (the GRU's final hidden state) differs clearly; the logits of an
    # untrained network (BN running statistics at their initial values) are small, but
    # differ too.
    assert (fa - fb).abs().max() > max(1e-4, 0.05 * fa.abs().max())
    assert (a.logits - b.logits).abs().max() > 1e-5
    assert a.weights is None


def test_conv_gru_is_a_gru():
    # One view from h = 0: h = (1 - z) ⊙ 0 + z ⊙ tanh(W_h * [x, r ⊙ 0]) = z ⊙ tanh(W_h * [x, 0]);
    # a second identical view must then change h (the recurrence is used).
    gru = ConvGRU3d(2, 3)
    x = torch.randn(2, 2, 4, 4, 4)
    h = gru(x, views=1)
    z, _ = torch.sigmoid(gru.gates(torch.cat([x, torch.zeros(2, 3, 4, 4, 4)], 1))).chunk(2, 1)
    cand = torch.tanh(gru.candidate(torch.cat([x, torch.zeros(2, 3, 4, 4, 4)], 1)))
    assert torch.allclose(h, z * cand, atol=1e-6)
    assert not torch.allclose(gru(x.repeat_interleave(2, dim=0), views=2), h)


@pytest.mark.parametrize("fusion", ["gru", "avg", "mctx"])
def test_shapes_at_32(fusion):
    model = build_lsm(fusion=fusion, image_size=32).eval()
    with torch.no_grad():
        out = model(**_inputs(2, 2, 32))
    assert out.logits.shape == out.volume.shape == (2, 32, 32, 32)
    assert torch.allclose(out.volume, torch.sigmoid(out.logits))


def test_shapes_at_64_and_resnet_encoder():
    model = build_lsm(resolution=64, fusion="mctx", encoder="resnet", image_size=32, grid_channels=8, unet3d_channels=(8, 8, 8, 8)).eval()
    with torch.no_grad():
        out = model(**_inputs(1, 2, 32))
    assert out.logits.shape == (1, 64, 64, 64)
    assert out.weights.shape == (1, 2, 1, 64, 64, 64)
    assert model.encoder(torch.zeros(1, 3, 32, 32)).shape == (1, 32, 16, 16)


def test_config_round_trip_and_validation():
    cfg = LSMConfig(fusion="mctx", resolution=64, unet3d_channels=[16, 32, 64, 64])
    assert LSMConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.levels3d == (16, 32, 64, 64) and LSMConfig().levels3d == (32, 64, 128)
    assert LSMConfig().unprojected_channels == 34
    with pytest.raises(ValueError, match="fusion"):
        LSMConfig(fusion="max")
    with pytest.raises(ValueError, match="unknown"):
        LSMConfig.from_dict({"fusoin": "gru"})
    assert count_parameters(LSMFusionNet(LSMConfig(fusion="avg"))) < count_parameters(LSMFusionNet(LSMConfig(fusion="mctx")))


def test_model_rejects_wrong_image_size():
    model = build_lsm(image_size=32)
    inputs = _inputs(1, 1, 64)
    with pytest.raises(ValueError, match="image_size"):
        model(**inputs)


# --- random yaw ---------------------------------------------------------------------------


def _blob(res, translate, scale):
    """An asymmetric object (an L of two boxes and a ball) in a grid, ``(R, R, R)`` bool."""
    X = GridPlacement(res, translate, scale).centers()
    c = torch.tensor(translate) + 0.5 * scale
    p = (X - c) / scale
    box1 = (p[..., 0].abs() < 0.3) & (p[..., 1].abs() < 0.08) & (p[..., 2].abs() < 0.08)
    box2 = ((p[..., 0] - 0.25).abs() < 0.06) & (p[..., 1].abs() < 0.2) & ((p[..., 2] - 0.15).abs() < 0.18)
    ball = (p - torch.tensor([-0.2, 0.1, -0.2])).norm(dim=-1) < 0.12
    return box1 | box2 | ball


def _silhouette(voxels, translate, scale, K, R, t, size=64):
    """Pixels ``(V, size, size)`` hit by the centres of occupied voxels (3× supersampled)."""
    res = voxels.shape[0]
    # Sub-voxel points so the silhouette has no holes at this image size.
    sub = GridPlacement(3 * res, translate, scale).centers().reshape(-1, 3)
    occ = voxels.repeat_interleave(3, 0).repeat_interleave(3, 1).repeat_interleave(3, 2).reshape(-1)
    pts = sub[occ].double()
    uv, z = project_points(pts.expand(K.shape[0], -1, -1), K.double(), R.double(), t.double())
    assert bool((z > 0).all())
    ij = uv.floor().long().clamp(0, size - 1)
    img = torch.zeros(K.shape[0], size, size, dtype=torch.bool)
    for v in range(K.shape[0]):
        img[v, ij[v, :, 1], ij[v, :, 0]] = True
    return img


@pytest.mark.parametrize("quarter_turns", [True, False])
def test_random_yaw_keeps_silhouettes(quarter_turns):
    # 32³: at 16³ the resampling of arbitrary angles loses too much of the thin parts.
    res, translate, scale = 32, (0.1, -0.3, 0.25), 0.8
    vox = _blob(res, translate, scale)
    meta = np.array([[30.0, 27.0, 0, 0.9, 25], [200.0, 26.0, 0, 0.8, 25]])
    cams = r2n2_cameras(meta, 64)
    center = torch.tensor(translate) + 0.5 * scale
    # The R2N2 cameras look at the origin; move them to look at this grid's centre.
    t = cams.t - (cams.R @ center)
    K, R, t = cams.K[None], cams.R[None], t[None]
    g = torch.Generator().manual_seed(3 if quarter_turns else 5)
    drawn = random_yaw(K, R, t, vox[None], torch.tensor([translate]), torch.tensor([scale]), g, quarter_turns=quarter_turns)
    assert not torch.allclose(drawn.R, R, atol=1e-2)  # a real rotation was drawn
    # The same with an explicit angle, unpacked as the trainer does.
    yaw = torch.tensor([math.pi / 2 if quarter_turns else 1.3], dtype=torch.float64)
    explicit = apply_yaw(K, R, t, vox[None], torch.tensor([translate]), torch.tensor([scale]), yaw, quarter_turns=quarter_turns)
    before = _silhouette(vox, translate, scale, K[0], R[0], t[0])
    for aK, aR, at, avox in (drawn, explicit):
        assert not torch.equal(avox[0], vox)
        after = _silhouette(avox[0], translate, scale, aK[0], aR[0], at[0])
        if quarter_turns:
            assert avox.dtype == torch.bool and int(avox.sum()) == int(vox.sum())
            assert torch.equal(before, after)
        else:
            # Resampled: close, not exact (rotating the cameras the wrong way gives about 0.4).
            iou = (before & after).sum() / (before | after).sum()
            assert iou > 0.9


def test_rotated_camera_centres_move_with_the_scene():
    R = torch.tensor(look_at(np.array([1.0, 0.5, 0.3]))[0], dtype=torch.float64)[None, None]
    t = torch.tensor(look_at(np.array([1.0, 0.5, 0.3]))[1], dtype=torch.float64)[None, None]
    yaw = torch.tensor([0.7], dtype=torch.float64)
    c = torch.tensor([[0.2, -0.1, 0.4]], dtype=torch.float64)
    R2, t2 = rotate_cameras_yaw(R, t, yaw, c)
    C2 = -(R2.transpose(-1, -2) @ t2[..., None])[..., 0]
    Y = yaw_matrix(yaw)[0]
    expected = Y @ (torch.tensor([1.0, 0.5, 0.3], dtype=torch.float64) - c[0]) + c[0]
    assert torch.allclose(C2[0, 0], expected, atol=1e-12)
    # A quarter turn moves each voxel to the voxel whose centre is Y (X - c) + c (checked in
    # world coordinates): Y(90°) maps +x to -z and +z to +x.
    g = GridPlacement(4, (0.2 - 0.5, -0.1 - 0.5, 0.4 - 0.5), 1.0)
    vox = torch.zeros(1, 4, 4, 4, dtype=torch.bool)
    vox[0, 3, 1, 0] = True
    for turns in range(4):
        a = turns * math.pi / 2
        rot = rotate_voxels_yaw(vox, torch.tensor([a]), quarter_turns=True)
        X = g.index_to_world(np.array([3, 1, 0]))
        Xr = yaw_matrix(torch.tensor(a, dtype=torch.float64)).numpy() @ (X - c[0].numpy()) + c[0].numpy()
        idx = np.round(g.world_to_index(Xr)).astype(int).tolist()
        assert rot[0].nonzero().tolist() == [idx]
    assert rotate_voxels_yaw(vox, torch.tensor([math.pi / 2]), quarter_turns=True)[0].nonzero().tolist() == [[0, 1, 0]]
