"""Meshes, voxel files and pictures written by p2v.export, and the plots of p2v.plots."""

import logging
import os

import numpy as np
import pytest
import trimesh
from PIL import Image

from p2v.data.binvox import read_binvox
from p2v.errors import P2VError
from p2v.export import (
    load_voxels,
    preview_size,
    render_volume_views,
    save_mesh,
    save_preview,
    save_reconstruction,
    save_voxels,
    transform_mesh,
    volume_to_mesh,
)
from p2v.grid import GridPlacement
from p2v.plots import markdown_table, plot_iou_vs_views

PLACEMENT = GridPlacement(32, (1.0, -2.0, 0.5), 2.0)  # a cube [1, 3] × [-2, 0] × [0.5, 2.5]
CENTER = np.array([2.1, -1.0, 1.4])
RADIUS = 0.6


def sphere_volume(placement: GridPlacement = PLACEMENT, center=CENTER, radius=RADIUS) -> np.ndarray:
    """Probabilities that fall linearly from 1 to 0 across one voxel at the sphere's surface,
    so that the 0.5 iso-surface is the sphere to well under a voxel."""
    d = np.linalg.norm(placement.centers().numpy() - center, axis=-1)
    return np.clip(0.5 + (radius - d) / placement.voxel_size, 0.0, 1.0).astype(np.float32)


@pytest.fixture(scope="module")
def sphere_mesh():
    return volume_to_mesh(sphere_volume(), PLACEMENT, level=0.5)


def test_sphere_mesh_has_its_radius_in_world_units(sphere_mesh):
    r = np.linalg.norm(sphere_mesh.vertices - CENTER, axis=1)
    assert abs(r.mean() - RADIUS) < 0.05 * PLACEMENT.voxel_size
    assert r.max() - r.min() < 0.2 * PLACEMENT.voxel_size
    assert sphere_mesh.is_watertight
    assert sphere_mesh.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.02)  # > 0: outward normals


def test_mesh_closes_at_the_grid_border():
    prob = np.ones((4, 4, 4), np.float32)  # everything occupied
    mesh = volume_to_mesh(prob, GridPlacement(4), level=0.3)
    assert mesh.is_watertight
    # The 0.3 crossing between the last centre (value 1) and the zero padding is 0.7 voxel out.
    assert np.allclose(mesh.bounds, [[-0.5 - 0.2 / 4] * 3, [0.5 + 0.2 / 4] * 3])


def test_empty_volume_gives_empty_mesh_and_a_warning(caplog, tmp_path):
    with caplog.at_level(logging.WARNING, logger="p2v.export"):
        mesh = volume_to_mesh(np.full((8, 8, 8), 0.1, np.float32), GridPlacement(8))
    assert len(mesh.faces) == 0 and "empty" in caplog.text and "0.3" in caplog.text
    save_mesh(mesh, tmp_path / "empty.obj")  # writes, does not crash
    assert (tmp_path / "empty.obj").exists()


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_numpy_written_meshes_reload_as_the_same_surface(tmp_path, ext):
    """SurfaceMesh writes (what ``p2v reconstruct`` saves, no trimesh import): trimesh reads back
    the same vertices, faces and winding; an empty surface is still a valid file."""
    from p2v.export import volume_to_surface

    surf = volume_to_surface(sphere_volume(), PLACEMENT, level=0.5)
    path = save_mesh(surf, tmp_path / f"sphere{ext}")
    back = trimesh.load(path, force="mesh", process=False)
    np.testing.assert_array_equal(back.faces, surf.faces)
    np.testing.assert_allclose(back.vertices, surf.vertices, atol=1e-6)
    assert back.is_watertight and back.volume == pytest.approx(surf.to_trimesh().volume, rel=1e-5) and back.volume > 0
    empty = save_mesh(volume_to_surface(np.zeros((8, 8, 8), np.float32), GridPlacement(8)), tmp_path / f"empty{ext}")
    assert len(trimesh.load(empty, force="mesh", process=False).faces) == 0


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_saved_meshes_reload(sphere_mesh, tmp_path, ext):
    path = save_mesh(sphere_mesh, tmp_path / f"sphere{ext}")
    back = trimesh.load(path, force="mesh", process=False)
    assert len(back.faces) == len(sphere_mesh.faces)
    assert np.allclose(back.bounds, sphere_mesh.bounds, atol=1e-5)
    assert [p.name for p in tmp_path.iterdir()] == [f"sphere{ext}"]  # no temporary left behind


def test_save_mesh_rejects_unknown_format(sphere_mesh, tmp_path):
    with pytest.raises(P2VError, match="unsupported mesh format"):
        save_mesh(sphere_mesh, tmp_path / "sphere.stl")


def test_interrupted_write_leaves_no_file(tmp_path):
    class BrokenMesh:
        def export(self, path, file_type=None):
            with open(path, "w") as f:
                f.write("v 0 0 0\n")  # half a file ...
            raise RuntimeError("disk full")  # ... then the writer fails

    with pytest.raises(RuntimeError, match="disk full"):
        save_mesh(BrokenMesh(), tmp_path / "out.obj")
    assert list(tmp_path.iterdir()) == []
    target = tmp_path / "keep.ply"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        save_mesh(BrokenMesh(), target)
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["keep.ply"]


def test_transform_mesh_moves_vertices_and_keeps_normals_outward(sphere_mesh):
    m = np.diag([2.0, 2.0, 2.0, 1.0])
    m[:3, 3] = [10.0, 0.0, -1.0]
    moved = transform_mesh(sphere_mesh, m)
    assert np.allclose(moved.vertices, 2 * sphere_mesh.vertices + [10.0, 0.0, -1.0])
    assert np.allclose(sphere_mesh.vertices.mean(0), CENTER, atol=0.05)  # the input is untouched
    mirrored = transform_mesh(sphere_mesh, np.diag([-1.0, 1.0, 1.0, 1.0]))
    assert mirrored.volume > 0
    with pytest.raises(ValueError, match="4x4"):
        transform_mesh(sphere_mesh, np.eye(3))


def test_voxels_round_trip_binvox_and_npz(tmp_path):
    prob = sphere_volume()
    paths = save_voxels(prob, PLACEMENT, tmp_path / "out", "car", threshold=0.4)
    occ, placement = read_binvox(paths["binvox"])
    assert np.array_equal(occ, prob >= 0.4)
    assert placement == PLACEMENT
    back, placement2, t = load_voxels(paths["npz"])
    assert placement2 == PLACEMENT and t == 0.4
    assert np.allclose(back, prob, atol=1e-3)  # float16 storage
    with pytest.raises(P2VError, match="not found"):
        load_voxels(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(P2VError, match="bad.npz"):
        load_voxels(tmp_path / "bad.npz")


def test_save_reconstruction_writes_everything_in_the_requested_frame(tmp_path):
    m = np.eye(4)
    m[:3, 3] = [0.0, 5.0, 0.0]
    paths = save_reconstruction(sphere_volume(), PLACEMENT, tmp_path, "r", 0.5, (".obj", "ply"), transform=m)
    assert sorted(paths) == ["binvox", "npz", "obj", "ply"]
    mesh = trimesh.load(paths["ply"], force="mesh")
    assert np.allclose(mesh.vertices.mean(0), CENTER + [0.0, 5.0, 0.0], atol=0.05)


def test_render_views_show_the_object_with_y_up():
    placement = GridPlacement(32)
    prob = sphere_volume(placement, center=np.array([0.0, 0.25, 0.0]), radius=0.2)
    prob += sphere_volume(placement, center=np.array([0.0, -0.3, 0.0]), radius=0.05)  # a small ball below
    imgs = render_volume_views(prob, placement, views=((0.0, 0.0), (90.0, 10.0)), size=96)
    assert len(imgs) == 2 and all(im.shape == (96, 96, 3) and im.dtype == np.uint8 for im in imgs)
    for im in imgs:
        obj = im.min(-1) < 250  # grey object on white
        rows = np.flatnonzero(obj.any(1))
        # The big sphere (above the centre, +Y) shows in the upper half of the picture.
        big_rows = rows[rows < 48]
        assert obj[:48].sum() > 4 * obj[48:].sum() > 0 and len(big_rows) > 10
        assert (im[~obj] == 255).all()
        shade = im[obj].astype(float)
        assert shade.std() > 5  # Lambert shading, not a flat silhouette
    blank = render_volume_views(np.zeros((8, 8, 8), np.float32), GridPlacement(8), size=32)
    assert all((b == 255).all() for b in blank)


def test_preview_png_is_written_with_the_expected_size(tmp_path):
    rng = np.random.default_rng(0)
    inputs = [rng.integers(0, 255, (137, 137, 4), dtype=np.uint8), rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)]
    gt = sphere_volume() >= 0.5
    path = save_preview(tmp_path / "p.png", inputs, sphere_volume(), PLACEMENT, gt=gt, title="car — 2 views", tile=96)
    w, h = preview_size(2, 4, True, tile=96, title=True)
    # 4 reconstruction columns of 96 px with 8 px margins; title, 3 rows of caption + tile.
    assert (w, h) == (8 + 4 * 104, 30 + 3 * (20 + 96 + 8) + 8) == (424, 410)
    with Image.open(path) as im:
        assert im.size == (w, h) and im.mode == "RGB"
    assert [p.name for p in tmp_path.iterdir()] == ["p.png"]


def test_preview_without_inputs_or_gt_and_with_many_inputs(tmp_path):
    empty = np.zeros((8, 8, 8), np.float32)
    save_preview(tmp_path / "a.png", [], empty, GridPlacement(8), tile=48, views=((0, 20), (180, 20), (90, 20)))
    with Image.open(tmp_path / "a.png") as im:
        assert im.size == preview_size(0, 3, False, tile=48) == (8 + 3 * 56, 20 + 48 + 8 + 8)
    many = [np.full((20, 30), 128, np.uint8)] * 12
    save_preview(tmp_path / "b.png", many, empty, GridPlacement(8), tile=48, max_inputs=8)
    with Image.open(tmp_path / "b.png") as im:
        assert im.size == preview_size(12, 4, False, tile=48) == (8 + 8 * 56, 2 * 76 + 8)


def test_plot_iou_vs_views_and_markdown_table(tmp_path):
    res = {"Pix2Vox++/F": {1: 0.645, 2: 0.669, 4: 0.682, 20: 0.694}, "LSM": {1: 0.615, 8: 0.816}}
    path = plot_iou_vs_views(res, tmp_path / "iou.png", "ShapeNet 32³")
    with Image.open(path) as im:
        assert im.size == (960, 630)
    assert os.listdir(tmp_path) == ["iou.png"]
    table = markdown_table([["F", 0.6451, None], {"model": "A", "1 view": 0.67, "2 views": float("nan")}], ["model", "1 view", "2 views"])
    assert table == "| model | 1 view | 2 views |\n| :--- | ---: | ---: |\n| F | 0.645 | – |\n| A | 0.670 | – |\n"
    with pytest.raises(ValueError, match="3 columns"):
        markdown_table([[1, 2]], ["a", "b", "c"])
