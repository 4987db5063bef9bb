"""calib/: conversions between pose sources, projection helpers, frame alignment, COLMAP SfM."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from calib.align import Sim3, align_cameras, estimate_up, normalize_frame, optical_axes_center, umeyama
from calib.cameras import Cameras, pixel_to_grid_sample_coords, r2n2_camera, r2n2_cameras, unproject_pixels
from calib.conversions import (
    cameras_from_nerf_transforms,
    cameras_from_reconstruction,
    cameras_to_json_dict,
    cameras_to_r2n2_metadata,
    quaternion_to_rotation,
    read_cameras_json,
    read_colmap_model,
    read_nerf_transforms,
    rotation_to_quaternion,
    write_cameras_json,
    write_colmap_text,
    write_nerf_transforms,
)
from p2v.errors import P2VError


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def r2n2_meta(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(0, 360, n), rng.uniform(25, 30, n), np.zeros(n), rng.uniform(0.65, 0.95, n), np.full(n, 25.0)], 1)


def r2n2_cameras64(meta: np.ndarray, width: int) -> Cameras:
    """R2N2 cameras in float64 (``r2n2_cameras`` rounds to float32, which is not exactly orthonormal)."""
    Ks, Rs, ts = zip(*(r2n2_camera(*row[:4], width) for row in meta))
    return Cameras(torch.tensor(np.stack(Ks)), torch.tensor(np.stack(Rs)), torch.tensor(np.stack(ts)), torch.tensor([[width, width]] * len(meta), dtype=torch.float64))


@pytest.fixture
def cams64() -> tuple[Cameras, list[str]]:
    cams = r2n2_cameras64(r2n2_meta(np.random.default_rng(0), 8), 137)
    return cams, [f"{i:02d}.png" for i in range(8)]


def assert_same_cameras(a: Cameras, b: Cameras, atol: float = 1e-6) -> None:
    for x, y in ((a.K, b.K), (a.R, b.R), (a.t, b.t), (a.size, b.size)):
        assert torch.allclose(x.double(), y.double(), atol=atol), (x - y).abs().max()


# ----------------------------------------------------------------------------- conversions


def test_r2n2_metadata_round_trip_with_roll():
    rng = np.random.default_rng(1)
    meta = r2n2_meta(rng, 10)
    meta[3, 2] = 17.0  # an in-plane roll must survive too
    cams = r2n2_cameras(meta, 137).to(torch.float64)
    back = cameras_to_r2n2_metadata(cams)
    assert np.allclose(back, meta, atol=1e-5)
    assert_same_cameras(r2n2_cameras(back, 137).to(torch.float64), cams, atol=1e-5)


def test_r2n2_metadata_refuses_non_r2n2_cameras(cams64):
    cams, _ = cams64
    off = Cameras(cams.K, cams.R, cams.t + torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64), cams.size)
    with pytest.raises(P2VError, match="does not look at the origin"):
        cameras_to_r2n2_metadata(off)
    wide = Cameras(cams.K * torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64)[:, None], cams.R, cams.t, cams.size)
    with pytest.raises(P2VError, match="not R2N2's"):
        cameras_to_r2n2_metadata(wide)


def test_r2n2_camera_projects_a_known_point():
    # Azimuth 0, elevation 30°, ratio 0.8: the camera sits at 1.4·(cos 30°, sin 30°, 0) and its
    # right axis is forward × up = world −Z. The point (0, 0, −0.1) is 0.1 to the camera's
    # right at depth 1.4, on the row through the image centre.
    cams = r2n2_cameras(np.array([[0.0, 30.0, 0.0, 0.8, 25.0]]), 137).to(torch.float64)
    assert np.allclose(cams.centers[0].numpy(), 1.4 * np.array([math.cos(math.radians(30)), 0.5, 0.0]))
    uv, z = cams.project(torch.tensor([[[0.0, 0.0, -0.1]]], dtype=torch.float64))
    f = 35 / 32 * 137
    assert uv[0, 0].tolist() == pytest.approx([68.5 + f * 0.1 / 1.4, 68.5], abs=1e-5)  # r2n2_cameras is float32
    assert z[0, 0].item() == pytest.approx(1.4, abs=1e-6)


def test_colmap_text_model_round_trip_and_pycolmap_reads_it(tmp_path, cams64):
    pycolmap = pytest.importorskip("pycolmap")
    cams, names = cams64
    pts = np.random.default_rng(2).normal(size=(5, 3))
    write_colmap_text(tmp_path, cams, names, points=pts)
    model = read_colmap_model(tmp_path, dtype=torch.float64)
    assert model.names == names and model.models == ["SIMPLE_PINHOLE"] * 8 and len(set(model.camera_ids)) == 1
    assert_same_cameras(model.cameras, cams, atol=1e-12)
    assert np.allclose(model.points, pts)
    # pycolmap reads what we wrote (cam_from_world, calibration_matrix), and its binary output reads back.
    rec = pycolmap.Reconstruction(str(tmp_path))
    rc, rnames = cameras_from_reconstruction(rec, dtype=torch.float64)
    assert rnames == names
    assert_same_cameras(rc, cams, atol=1e-12)
    (tmp_path / "bin").mkdir()
    rec.write_binary(str(tmp_path / "bin"))
    assert_same_cameras(read_colmap_model(tmp_path / "bin", dtype=torch.float64).cameras, cams, atol=1e-12)


def test_colmap_model_validation_names_the_file(tmp_path, cams64):
    cams, names = cams64
    write_colmap_text(tmp_path, cams, names)
    images = (tmp_path / "images.txt").read_text()
    (tmp_path / "points3D.txt").unlink()
    with pytest.raises(P2VError, match="points3D.txt"):
        read_colmap_model(tmp_path)
    write_colmap_text(tmp_path, cams, names)
    bad_cam = images.replace(" 1 00.png", " 7 00.png")
    (tmp_path / "images.txt").write_text(bad_cam)
    with pytest.raises(P2VError, match=r"images\.txt.*camera 7"):
        read_colmap_model(tmp_path)
    first = next(line for line in images.splitlines() if line.endswith("00.png"))
    tok = first.split()
    tok[1:5] = ["0.5", "0.5", "0.5", "0.9"]  # norm 1.16
    (tmp_path / "images.txt").write_text(images.replace(first, " ".join(tok)))
    with pytest.raises(P2VError, match=r"images\.txt.*quaternion"):
        read_colmap_model(tmp_path)
    (tmp_path / "images.txt").write_text(images)
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 137 137 100 100 68 68 0 0 0 0\n")
    with pytest.raises(P2VError, match=r"cameras\.txt.*not a pinhole"):
        read_colmap_model(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 137 137 100 100 68\n")
    with pytest.raises(P2VError, match=r"cameras\.txt.*needs 4 parameters"):
        read_colmap_model(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 SIMPLE_PINHOLE 137 137 100 68.5 68.5\n")
    (tmp_path / "points3D.txt").write_text("1 0 0 0 1 2 3 0.5 99 0\n")
    with pytest.raises(P2VError, match=r"points3D\.txt.*image 99"):
        read_colmap_model(tmp_path)


def test_colmap_binary_truncated_is_an_error(tmp_path, cams64):
    pycolmap = pytest.importorskip("pycolmap")
    cams, names = cams64
    write_colmap_text(tmp_path, cams, names)
    rec = pycolmap.Reconstruction(str(tmp_path))
    (tmp_path / "bin").mkdir()
    rec.write_binary(str(tmp_path / "bin"))
    data = (tmp_path / "bin" / "images.bin").read_bytes()
    (tmp_path / "bin" / "images.bin").write_bytes(data[:-10])
    with pytest.raises(P2VError, match=r"images\.bin.*truncated"):
        read_colmap_model(tmp_path / "bin")


def test_nerf_transforms_round_trip_and_opengl_axes(tmp_path, cams64):
    cams, names = cams64
    write_nerf_transforms(tmp_path / "transforms.json", cams, names)
    obj = json.loads((tmp_path / "transforms.json").read_text())
    assert obj["camera_angle_x"] == pytest.approx(2 * math.atan(0.5 * 32 / 35))  # Blender's 49.13°
    M = np.array(obj["frames"][0]["transform_matrix"])
    C = cams.centers[0].numpy()
    assert np.allclose(M[:3, 3], C)
    assert np.allclose(M[:3, 2], C / np.linalg.norm(C))  # OpenGL +Z points backward, away from the object
    assert M[1, 1] > 0  # +Y (camera up) has a positive world-Y component for a roll-free camera
    back, bnames = read_nerf_transforms(tmp_path / "transforms.json", dtype=torch.float64)
    assert bnames == names
    assert_same_cameras(back, cams, atol=1e-9)
    # camera_angle_x alone (the Blender synthetic-set style), with w/h given per frame.
    obj2 = {"camera_angle_x": obj["camera_angle_x"], "frames": [dict(f, w=137, h=137) for f in obj["frames"]]}
    back2, _ = cameras_from_nerf_transforms(obj2, dtype=torch.float64)
    assert_same_cameras(back2, cams, atol=1e-9)


def test_nerf_transforms_validation():
    with pytest.raises(P2VError, match=r"frames\[0\].*focal"):
        cameras_from_nerf_transforms({"w": 10, "h": 10, "frames": [{"file_path": "a", "transform_matrix": np.eye(4).tolist()}]})
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(P2VError, match=r"frames\[0\].*not a rotation"):
        cameras_from_nerf_transforms({"w": 10, "h": 10, "fl_x": 5, "frames": [{"file_path": "a", "transform_matrix": bad.tolist()}]})


def test_cameras_json_round_trip(tmp_path, cams64):
    cams, names = cams64
    write_cameras_json(tmp_path / "cameras.json", cams, names)
    back, bnames = read_cameras_json(tmp_path / "cameras.json", dtype=torch.float64)
    assert bnames == names
    assert_same_cameras(back, cams, atol=1e-12)
    assert back.K.dtype == torch.float64 and read_cameras_json(tmp_path / "cameras.json")[0].K.dtype == torch.float32


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda e: e["t"].__setitem__(0, float("nan")), r"cameras\[2\] \('02.png'\): t contains NaN"),
        (lambda e: e["R"][0].__setitem__(0, 3.0), r"cameras\[2\].*not a rotation"),
        (lambda e: e.__setitem__("R", (-np.array(e["R"])).tolist()), r"cameras\[2\].*reflection"),
        (lambda e: e["K"][0].__setitem__(0, -100.0), r"cameras\[2\].*focal lengths must be positive"),
        (lambda e: e.__setitem__("t", [1.0, 2.0]), r"cameras\[2\].*t must have shape \(3,\)"),
        (lambda e: e.pop("width"), r"cameras\[2\].*missing width"),
        (lambda e: e.__setitem__("K", "eye"), r"cameras\[2\].*must be numbers|K must have shape"),
    ],
)
def test_cameras_json_validation_names_the_entry(tmp_path, cams64, edit, match):
    cams, names = cams64
    obj = cameras_to_json_dict(cams, names)
    edit(obj["cameras"][2])
    (tmp_path / "c.json").write_text(json.dumps(obj))
    with pytest.raises(P2VError, match=match) as e:
        read_cameras_json(tmp_path / "c.json")
    assert "c.json" in str(e.value)


def test_quaternion_conversions_agree_with_kornia():
    kornia = pytest.importorskip("kornia")
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = random_rotation(rng)
        q = rotation_to_quaternion(R)
        assert np.allclose(quaternion_to_rotation(q), R, atol=1e-12)
        Rk = kornia.geometry.conversions.quaternion_to_rotation_matrix(torch.tensor(q)[None])[0].numpy()  # w, x, y, z
        assert np.allclose(Rk, R, atol=1e-9)
    # Near 180°, where the trace is -1 and the naive formula divides by ~0.
    R = np.diag([1.0, -1.0, -1.0])
    assert np.allclose(quaternion_to_rotation(rotation_to_quaternion(R)), R)


# ----------------------------------------------------------------------------- projection helpers


def test_unproject_inverts_project_batched_and_matches_kornia():
    kornia = pytest.importorskip("kornia")
    torch.manual_seed(0)
    cams = r2n2_cameras(r2n2_meta(np.random.default_rng(4), 3), 137).to(torch.float64)
    X = torch.randn(3, 50, 3, dtype=torch.float64) * 0.3
    uv, z = cams.project(X)
    assert torch.allclose(unproject_pixels(uv, z, cams.K, cams.R, cams.t), X, atol=1e-6)
    # kornia's camera-frame unprojection (with R = I, t = 0) agrees.
    eye, zero = torch.eye(3, dtype=torch.float64).expand(3, 3, 3), torch.zeros(3, 3, dtype=torch.float64)
    ours = unproject_pixels(uv, z, cams.K, eye, zero)
    theirs = kornia.geometry.camera.unproject_points(uv, z[..., None], cams.K[:, None].expand(3, 50, 3, 3), normalize=False)
    assert torch.allclose(ours, theirs, atol=1e-9)
    # Gradients flow to depth and pose.
    d = z.clone().requires_grad_(True)
    t = cams.t.clone().requires_grad_(True)
    unproject_pixels(uv, d, cams.K, cams.R, t).sum().backward()
    assert d.grad is not None and t.grad is not None and torch.isfinite(d.grad).all()


def test_grid_sample_coords_hit_pixel_centres_and_match_kornia_offset():
    kornia = pytest.importorskip("kornia")
    torch.manual_seed(0)
    H, W = 5, 7
    img = torch.randn(1, 1, H, W, dtype=torch.float64)
    jj, ii = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    centres = torch.stack([ii + 0.5, jj + 0.5], -1).double()  # (H, W, 2) pixel centres
    grid = pixel_to_grid_sample_coords(centres, W, H)[None]
    out = F.grid_sample(img, grid, mode="bilinear", align_corners=False)
    assert torch.allclose(out, img)  # the centre of pixel (i, j) reads exactly pixel (i, j)
    assert pixel_to_grid_sample_coords(torch.tensor([[0.0, 0.0], [W, H]], dtype=torch.float64), W, H).tolist() == [[-1, -1], [1, 1]]
    # kornia is corner-aligned: its coordinate p = u - 0.5 with align_corners=True samples the same values.
    uv = torch.rand(1, 9, 11, 2, dtype=torch.float64) * torch.tensor([W - 1.0, H - 1.0]) + 0.5
    ours = F.grid_sample(img, pixel_to_grid_sample_coords(uv, W, H), align_corners=False)
    k = kornia.geometry.conversions.normalize_pixel_coordinates(uv - 0.5, H, W)
    theirs = F.grid_sample(img, k, align_corners=True)
    assert torch.allclose(ours, theirs, atol=1e-9)


# ----------------------------------------------------------------------------- alignment


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(5)
    R, s, t = random_rotation(rng), 0.37, rng.normal(size=3)
    src = rng.normal(size=(12, 3))
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-10) and np.allclose(R2, R, atol=1e-10) and np.allclose(t2, t, atol=1e-10)
    # Noise does not push it into a reflection.
    s3, R3, _ = umeyama(src, dst + rng.normal(scale=0.01, size=dst.shape))
    assert np.linalg.det(R3) == pytest.approx(1.0) and s3 == pytest.approx(s, rel=0.05)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.outer(np.arange(5.0), [1.0, 2.0, 3.0]))


def test_sim3_matrix_inverse_and_cameras():
    rng = np.random.default_rng(6)
    sim = Sim3(2.0, random_rotation(rng), rng.normal(size=3))
    X = rng.normal(size=(4, 3))
    assert np.allclose(sim.inverse().apply_points(sim.apply_points(X)), X)
    assert np.allclose((np.c_[X, np.ones(4)] @ sim.matrix().T)[:, :3], sim.apply_points(X))
    assert np.allclose(Sim3.from_matrix(sim.matrix()).matrix(), sim.matrix())
    assert np.allclose((sim @ sim.inverse()).matrix(), np.eye(4))
    cams = r2n2_cameras64(r2n2_meta(rng, 4), 137)
    moved = sim.apply_cameras(cams)
    Xt = torch.tensor(X)[None].expand(4, 4, 3)
    uv, z = cams.project(Xt)
    uv2, z2 = moved.project(torch.tensor(sim.apply_points(X))[None].expand(4, 4, 3))
    assert torch.allclose(uv, uv2) and torch.allclose(z2, 2.0 * z)  # same pixels, scaled depths
    assert torch.allclose(moved.centers, torch.tensor(sim.apply_points(cams.centers.numpy())))


def test_align_cameras_undoes_a_similarity_and_reports_errors(cams64):
    cams, _ = cams64
    rng = np.random.default_rng(7)
    sim = Sim3(3.3, random_rotation(rng), rng.normal(size=3))
    _, fit, errors = align_cameras(sim.apply_cameras(cams), cams)
    assert errors["max_rotation_deg"] < 1e-6 and errors["max_center_pct"] < 1e-6 and errors["median_focal_pct"] == 0
    assert fit.s == pytest.approx(1 / 3.3)
    # A 2° error on one view shows up as 2° on that view.
    a = math.radians(2.0)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
    R = cams.R.clone()
    R[3] = Rz @ R[3]
    _, _, err2 = align_cameras(Cameras(cams.K, R, -(R @ cams.centers[..., None])[..., 0], cams.size), cams)
    assert err2["rotation_deg"][3] == pytest.approx(2.0, abs=1e-9) and err2["max_center_pct"] < 1e-9


def test_optical_axes_center_is_what_r2n2_cameras_look_at(cams64):
    cams, _ = cams64
    assert np.allclose(optical_axes_center(cams), 0.0, atol=1e-9)


@pytest.mark.parametrize("n_views", [3, 8, 24])
def test_normalize_frame_recovers_up_centre_and_distance(n_views):
    rng = np.random.default_rng(n_views)
    cams = r2n2_cameras64(r2n2_meta(rng, n_views), 137)
    sim = Sim3(rng.uniform(0.1, 10), random_rotation(rng), rng.normal(size=3) * 5)
    est = sim.apply_cameras(cams)
    assert np.allclose(estimate_up(est), sim.R @ [0.0, 1.0, 0.0], atol=1e-9)
    norm, nsim = normalize_frame(est)
    C = norm.centers
    assert C.norm(dim=-1).mean().item() == pytest.approx(1.4)
    # Up and centre are recovered exactly, so elevations and distance ratios are R2N2's; only yaw is free.
    el = torch.rad2deg(torch.asin(C[:, 1] / C.norm(dim=-1)))
    assert torch.allclose(el, torch.tensor(cams_meta_elevations(cams), dtype=torch.float64), atol=1e-6)
    ratio = C.norm(dim=-1) / cams.centers.norm(dim=-1)
    assert torch.allclose(ratio, ratio[0].expand_as(ratio), atol=1e-9)
    assert np.linalg.det(nsim.R) == pytest.approx(1.0)
    # The composed transform is a pure yaw about +Y: it maps the GT frame onto the normalized one.
    total = nsim @ sim
    assert np.allclose(total.R @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], atol=1e-9) and np.allclose(total.t, 0.0, atol=1e-9)
    # Centre from sparse points: the middle of a symmetric point cloud about the object centre.
    pts = rng.uniform(-0.3, 0.3, size=(2000, 3))
    normp, _ = normalize_frame(est, points=sim.apply_points(pts), center="points")
    assert normp.centers.norm(dim=-1).mean().item() == pytest.approx(1.4)
    assert np.allclose(optical_axes_center(normp), 0.0, atol=0.02)


def cams_meta_elevations(cams: Cameras) -> list[float]:
    C = cams.centers
    return torch.rad2deg(torch.asin(C[:, 1] / C.norm(dim=-1))).tolist()


# ----------------------------------------------------------------------------- COLMAP


def render_views(folder, category: str, seed: int, n_views: int = 12):
    """``n_views`` R2N2-distributed views at 512² of a procedural object, PNG files + GT cameras.

    The fine detail layer of the procedural textures is strengthened (contrast 0.8, 100
    cycles per unit): with the stock contrast (0.25–0.45) SIFT finds only ~150–900 features
    per view on most objects, too few for 12 views 30° apart (scripts/bench_poses.py).
    """
    synth = pytest.importorskip("p2v.synth")
    from PIL import Image

    obj = synth.make_object(category, seed)
    for tex in obj.textures:
        tex.detail, tex.detail_frequency = 0.8, 100.0
    rng = np.random.default_rng(seed)
    cams = r2n2_cameras(synth.sample_r2n2_metadata(rng, n_views), 512)
    images = []
    for v in range(n_views):
        R = cams.R[v].double().numpy()
        im = synth.render_view(obj, cams.K[v].double().numpy(), R, cams.t[v].double().numpy(), 512, 512, synth.random_light(rng, R))
        images.append(im)
        Image.fromarray(im).save(folder / f"{v:02d}.png")
    return folder, images, cams


@pytest.fixture(scope="module")
def rendered_views(tmp_path_factory):
    """12 views of a procedural car (see :func:`render_views`)."""
    pytest.importorskip("pycolmap")
    return render_views(tmp_path_factory.mktemp("views"), "car", 4)


def test_colmap_registers_all_views_of_a_textured_object(rendered_views, tmp_path):
    from calib.colmap import ColmapOptions, estimate_poses

    folder, _, gt = rendered_views
    paths = sorted(folder.glob("*.png"))
    # One thread: COLMAP is repeatable then (with several, runs differ even with a fixed seed).
    res = estimate_poses(paths, tmp_path / "out", ColmapOptions(num_threads=1, keep_database=True))
    assert res.registered == [p.name for p in paths] and res.dropped == []
    check = res.report["check"]
    assert check["passed"] and check["consistency"] > 0.97 and check["rejected"] == [] and check["connected_views"] == 12
    assert set(res.report["timings"]) == set(res.report["cpu_timings"]) == {"prepare", "extract", "match", "map"}
    _, sim, err = align_cameras(res.cameras.to(torch.float64), gt.to(torch.float64))
    assert err["median_rotation_deg"] < 1.0 and err["median_center_pct"] < 2.0, err
    assert err["median_focal_pct"] < 3.0  # the shared SIMPLE_RADIAL focal comes out close to Blender's
    assert res.points.shape[1] == 3 and len(res.points) == res.report["num_points"] > 100
    # What was written: the COLMAP model, the project's cameras.json and the report, consistent.
    out = tmp_path / "out"
    model = read_colmap_model(out / "sparse", dtype=torch.float64)
    written, names = read_cameras_json(out / "cameras.json", dtype=torch.float64)
    assert names == res.registered and sorted(model.names) == names
    order = torch.tensor([model.names.index(n) for n in names])
    assert torch.allclose(written.R, model.cameras.R[order], atol=1e-9) and torch.allclose(written.t, res.cameras.t.double(), atol=1e-5)
    report = json.loads((out / "report.json").read_text())
    assert report["registered"] == names and report["dropped"] == [] and report["mean_reprojection_error"] < 1.5 and report["seconds"] > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left behind
    # normalize_frame on the SfM cameras: up within a degree of +Y after undoing yaw only.
    _, nsim = normalize_frame(res.cameras.to(torch.float64))
    total = nsim @ sim.inverse()  # GT world → normalised world
    assert math.degrees(math.acos(np.clip((total.R @ [0.0, 1.0, 0.0])[1], -1, 1))) < 2.0
    assert total.s == pytest.approx(1.4 / gt.centers.norm(dim=-1).mean().item(), rel=0.03)

    # The model check on this result: tilt one view by 5° and it no longer explains its
    # verified matches; it is the one view rejected, and the rest pass the check again.
    pycolmap = pytest.importorskip("pycolmap")
    from calib.colmap import _reject_inconsistent_views, _ViewGraph

    graph = _ViewGraph(out / "database.db")
    rec = res.reconstruction
    image = next(im for im in rec.images.values() if im.name == "03.png")
    frame = rec.frames[image.frame_id]
    pose = frame.rig_from_world
    s = math.sin(math.radians(2.5))
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([s, 0.0, 0.0, math.sqrt(1 - s * s)])) * pose.rotation, pose.translation)
    score, per_view = graph.consistency(rec, 2.0)
    assert score < check["consistency"] - 0.02 and per_view["03.png"] == min(per_view.values()) < 0.3
    assert _reject_inconsistent_views(rec, graph, ColmapOptions()) == ["03.png"]
    assert rec.num_reg_images() == 11 and graph.consistency(rec, 2.0)[0] > 0.97
    cams11, names11 = cameras_from_reconstruction(rec)
    assert "03.png" not in names11 and len(cams11) == 11


def test_colmap_chair_that_gave_a_wrong_model_is_right(tmp_path):
    """The 12-view chair of seed 4 once came out complete but 19° wrong (DSP + guided matching)."""
    pytest.importorskip("pycolmap")
    from calib.colmap import ColmapOptions, estimate_poses

    folder, _, gt = render_views(tmp_path, "chair", 4)
    res = estimate_poses(sorted(folder.glob("*.png")), None, ColmapOptions(num_threads=1))
    assert len(res.registered) == 12 and res.report["check"]["passed"]
    idx = torch.tensor([int(n[:2]) for n in res.registered])
    _, _, err = align_cameras(res.cameras.to(torch.float64), gt[idx].to(torch.float64))
    assert err["median_rotation_deg"] < 0.5 and err["max_rotation_deg"] < 2.0, err


def test_textureless_object_raises_pose_estimation_error_via_cli(rendered_views, tmp_path, capsys):
    from p2v.cli import main

    _, images, _ = rendered_views
    from PIL import Image

    for v, im in enumerate(images[:8]):
        flat = im.copy()
        flat[..., :3][im[..., 3] > 0] = (200, 180, 40)  # one plain colour: no texture at all
        Image.fromarray(flat).save(tmp_path / f"{v:02d}.png")
    rc = main(["poses", str(tmp_path), "--out", str(tmp_path / "out")])
    assert rc == 2
    msg = capsys.readouterr().err
    assert "registered" in msg and "of 8 views" in msg and "features per image" in msg and "\n" == msg[-1] and msg.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_too_few_images_raise_pose_estimation_error(rendered_views):
    from calib.colmap import PoseEstimationError, estimate_poses

    folder, _, _ = rendered_views
    with pytest.raises(PoseEstimationError, match="at least 2 images, got 1"):
        estimate_poses([folder / "00.png"], None)
    with pytest.raises(P2VError, match="cannot read image"):
        estimate_poses([folder / "00.png", folder / "missing.png"], None)


def test_first_view_gauge_puts_camera_0_on_camera_0_and_undoes_a_similarity():
    """Cameras moved by a similarity whose origin is off their look-at point: given that point,
    the first view's camera alone gives back the similarity exactly (camera 0 onto camera 0)."""
    from calib.align import first_view_gauge, gauge_ref_to_est

    ref = r2n2_cameras(np.array([[30.0, 27.0, 0, 0.8, 25], [150.0, 25.0, 0, 0.7, 25], [260.0, 30.0, 0, 0.9, 25]]), 137)
    a = math.radians(70.0)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    sim = Sim3(0.6, Ry, np.array([0.05, -0.08, 0.02]))  # X_est = sim(X_ref): the ref origin goes to sim.t
    est = sim.apply_cameras(ref)
    s, M, L = first_view_gauge(est, ref, look_at=torch.tensor(sim.t))
    T = gauge_ref_to_est(s, M, L)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(pts @ T[:3, :3].T + T[:3, 3], sim.apply_points(pts), atol=1e-6)
    C = s * (est.centers.double().numpy() - L) @ M.T
    np.testing.assert_allclose(C, ref.centers.double().numpy(), atol=1e-6)
    # sending the estimate's origin to the reference origin instead misses by the offset
    s0, M0, L0 = first_view_gauge(est, ref)
    assert np.abs(s0 * (est.centers.double().numpy() - L0) @ M0.T - ref.centers.double().numpy()).max() > 0.05
