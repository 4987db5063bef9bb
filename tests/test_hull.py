"""Silhouette carving (calib.hull) on shapes whose visual hull is known, and its contract.

Silhouettes are ray-cast here from the analytic solid (a pixel is object when the ray through
its centre meets the solid), independently of the code under test.
"""

import math

import numpy as np
import pytest
import torch

from calib import Cameras
from calib.cameras import look_at
from calib.hull import carve, silhouette_fill, silhouette_samples, visual_hull
from p2v.grid import GridPlacement

GRID = GridPlacement(32)  # [-0.5, 0.5]³, voxel 1/32
AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


def axis_cameras(names, distance: float, size: int = 128, half_width: float = 0.5) -> Cameras:
    """Cameras on the given axes looking at the origin; ``half_width`` world units at the origin span half the image."""
    f = (size / 2) * distance / half_width
    K, R, t = [], [], []
    for name in names:
        axis = np.asarray(AXES[name], float)
        up = (0, 0, 1) if abs(axis[1]) > 0.5 else (0, 1, 0)
        r, tt = look_at(distance * axis, up=up)
        K.append([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
        R.append(r)
        t.append(tt)
    v = len(names)
    return Cameras(torch.tensor(K, dtype=torch.float64), torch.tensor(np.stack(R)), torch.tensor(np.stack(t)), torch.full((v, 2), float(size), dtype=torch.float64))


def ray_cast(cams: Cameras, hits) -> torch.Tensor:
    """``(V, H, W)`` silhouettes: ``hits(origins (N, 3), directions (N, 3)) -> bool (N,)`` at every pixel centre."""
    out = []
    for i in range(len(cams)):
        w, h = (int(x) for x in cams.size[i].tolist())
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        K, R = cams.K[i].numpy(), cams.R[i].numpy()
        d = (pix @ np.linalg.inv(K).T) @ R  # directions in the world (R⁻¹ = Rᵀ)
        o = np.broadcast_to(cams.centers[i].numpy(), d.shape)
        out.append(torch.from_numpy(hits(o, d / np.linalg.norm(d, axis=1, keepdims=True)).reshape(h, w)))
    return torch.stack(out).float()


def sphere_hits(radius: float):
    def hits(o, d):
        s = -(o * d).sum(1)  # ray parameter closest to the centre
        return (s > 0) & (np.linalg.norm(o + s[:, None] * d, axis=1) < radius)

    return hits


def box_hits(half: float, lo=None, hi=None):
    """Rays meeting the cube ``[-half, half]³`` (or the box ``[lo, hi]``)."""
    lo = np.full(3, -half) if lo is None else np.asarray(lo, float)
    hi = np.full(3, half) if hi is None else np.asarray(hi, float)

    def hits(o, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        return (far > near) & (far > 0)

    return hits


def test_cube_from_six_axis_views_is_the_cube():
    """Near-orthographic views along ±x, ±y, ±z: the hull of a cube is the cube, voxel for voxel."""
    cams = axis_cameras(AXES, distance=50.0)
    masks = ray_cast(cams, box_hits(0.25))  # the cube [-0.25, 0.25]³: 16 voxels a side, on voxel boundaries
    hull = visual_hull(masks, cams, GRID.centers())
    c = GRID.centers()
    cube = (c.abs() < 0.25).all(-1)
    assert int(cube.sum()) == 16**3
    assert torch.equal(hull, cube)


def test_perspective_hull_contains_the_cube_and_more():
    """Close perspective views: the hull still contains every voxel of the solid (an upper bound), and more:
    just outside a face's centre, the point projects inside every silhouette (hand-checked: 0.133 f < 0.143 f)."""
    cams = axis_cameras(AXES, distance=2.0, half_width=0.6)
    hull = visual_hull(ray_cast(cams, box_hits(0.25)), cams, GRID.centers())
    cube = (GRID.centers().abs() < 0.25).all(-1)
    assert bool(hull[cube].all())
    assert bool(hull[24, 16, 16]) and bool(hull[16, 24, 16])  # centres (0.2656, 0.0156, 0.0156) and its y twin
    assert int(hull.sum()) > int(cube.sum())


def test_sphere_from_three_orthogonal_views_is_three_cylinders():
    """Three near-orthographic views of a sphere (along x, y, z): the hull is the intersection of three
    cylinders (the Steinmetz solid, volume 8(2 − √2) r³, 1.119× the sphere's)."""
    r = 0.4
    cams = axis_cameras(["+x", "+y", "+z"], distance=50.0)
    hull = visual_hull(ray_cast(cams, sphere_hits(r)), cams, GRID.centers())
    c = GRID.centers().double()
    x2, y2, z2 = c[..., 0] ** 2, c[..., 1] ** 2, c[..., 2] ** 2
    expected = (y2 + z2 < r * r) & (x2 + z2 < r * r) & (x2 + y2 < r * r)
    wrong = hull ^ expected
    # Disagreement only at voxel centres within 1.5 pixels (1.5/128) of a cylinder's surface, where the
    # bilinear samples of the three views multiply to about the 0.5 threshold (measured: 234 of 10,032 voxels).
    edge = torch.stack([(p.sqrt() - r).abs() for p in (y2 + z2, x2 + z2, x2 + y2)]).amin(0) < 1.5 / 128
    assert bool(edge[wrong].all()) and int(wrong.sum()) < 0.03 * int(expected.sum())
    sphere = c.norm(dim=-1) < r
    assert bool(hull[c.norm(dim=-1) < r - 1.5 / 128].all())  # the sphere is inside its hull
    ratio = int(hull.sum()) / int(sphere.sum())
    assert abs(ratio - (16 - 8 * math.sqrt(2)) / (4 * math.pi / 3)) < 0.03, ratio


def test_voxels_project_into_their_silhouettes_from_any_camera():
    """Every voxel inside the solid lies inside every silhouette: with random perspective cameras the sphere's
    voxels sample 1 in every view and are all kept."""
    rng = np.random.default_rng(0)
    Ks, Rs, ts = [], [], []
    for _ in range(5):
        d = rng.normal(size=3)
        centre = 1.6 * d / np.linalg.norm(d)
        R, t = look_at(centre, up=(0, 1, 0) if abs(d[1]) < 0.9 * np.linalg.norm(d) else (1, 0, 0))
        Ks.append([[150.0, 0, 64], [0, 150.0, 64], [0, 0, 1]])
        Rs.append(R)
        ts.append(t)
    cams = Cameras(torch.tensor(Ks), torch.tensor(np.stack(Rs)), torch.tensor(np.stack(ts)), torch.full((5, 2), 128.0, dtype=torch.float64))
    masks = ray_cast(cams, sphere_hits(0.3))
    centres = GRID.centers()
    inside = centres.norm(dim=-1) < 0.3 - 1.0 / 32  # a voxel away from the surface: a pixel or more inside
    s = silhouette_samples(masks[:, None], cams.K, cams.R, cams.t, cams.size, centres.reshape(1, -1, 3).double())
    assert s.shape == (5, 32**3)
    assert float(s[:, inside.reshape(-1)].min()) > 1 - 1e-6
    hull = visual_hull(masks, cams, centres)
    assert bool(hull[inside].all())
    # Five views carve a sphere to within a few voxels of itself (measured: 3,982 voxels against its 3,648,
    # none farther than 0.371 from the centre).
    assert int(hull.sum()) < 1.15 * int((centres.norm(dim=-1) < 0.3).sum()) and float(centres[hull].norm(dim=-1).max()) < 0.4


def test_behind_the_camera_and_outside_the_image_are_outside():
    cams = axis_cameras(["+z"], distance=2.0)
    masks = torch.ones(1, 1, 128, 128)  # object everywhere in the image
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [5.0, 0.0, 0.0], [0.1, -0.1, 0.2]]], dtype=torch.float64)
    s = silhouette_samples(masks, cams.K, cams.R, cams.t, cams.size, pts)
    assert s[0].tolist() == [1.0, 0.0, 0.0, 1.0]  # centre; behind the camera; off the image; inside


def test_points_shared_by_the_views_of_a_sample():
    """``(B, P, 3)`` points shared by the V = N / B views of each sample equal the same points repeated per view."""
    torch.manual_seed(0)
    cams = axis_cameras(["+x", "+y", "+z", "-x"], distance=2.0)
    masks = torch.rand(4, 1, 128, 128)
    pts = torch.rand(2, 50, 3, dtype=torch.float64) - 0.5
    shared = silhouette_samples(masks, cams.K, cams.R, cams.t, cams.size, pts)
    repeated = silhouette_samples(masks, cams.K, cams.R, cams.t, cams.size, pts.repeat_interleave(2, dim=0))
    assert torch.equal(shared, repeated)


def test_carve_fraction_counts_views_and_hull_needs_all():
    """A voxel inside 2 of 3 silhouettes: fraction 2/3, hull 0; carve and visual_hull agree."""
    cams = axis_cameras(["+x", "+y", "+z"], distance=2.0)
    masks = torch.ones(3, 128, 128)
    masks[2] = 0.0
    centres = GRID.centers()
    grids = carve(masks[None, :, None], cams.K[None], cams.R[None], cams.t[None], cams.size[None], centres[None])
    assert grids.fraction.shape == grids.hull.shape == (1, 32, 32, 32)
    assert torch.allclose(grids.fraction[0, 16, 16, 16], torch.tensor(2 / 3, dtype=grids.fraction.dtype))
    assert float(grids.hull.max()) == 0.0 and not bool(visual_hull(masks, cams, centres).any())


def test_gradients_reach_masks_and_cameras():
    """Bilinear sampling is differentiable in the camera translation (gradcheck, float64) and linear in the
    masks: a point whose four taps lie inside the image spreads a gradient of exactly 1 over them."""
    cams = axis_cameras(["+x", "+z"], distance=2.0, size=16)
    yy, xx = torch.meshgrid(torch.arange(16.0) + 0.5, torch.arange(16.0) + 0.5, indexing="ij")
    blob = torch.exp(-((xx - 8) ** 2 + (yy - 8) ** 2) / 20.0).double()
    masks = torch.stack([blob, blob])[:, None].requires_grad_(True)
    t = cams.t.clone().requires_grad_(True)
    pts = (torch.rand(1, 6, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 0.5) * 0.4

    def f(tt):
        return silhouette_samples(masks.detach(), cams.K, cams.R, tt, cams.size, pts)

    assert torch.autograd.gradcheck(f, (t,), eps=1e-6, atol=1e-6)
    silhouette_samples(masks, cams.K, cams.R, t, cams.size, pts).sum().backward()
    assert float(t.grad.abs().sum()) > 0
    assert torch.allclose(masks.grad.sum(dim=(1, 2, 3)), torch.full((2,), 6.0, dtype=torch.float64))  # 6 points per view


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda c: silhouette_samples(torch.ones(2, 128, 128), c.K, c.R, c.t, c.size, torch.zeros(2, 4, 3)), "masks must be"),
        (lambda c: silhouette_samples(torch.ones(2, 1, 8, 8), c.K, c.R, c.t, c.size, torch.zeros(3, 4, 3)), "points must be"),
        (lambda c: silhouette_samples(torch.ones(2, 1, 8, 8), c.K, c.R, c.t, c.size, torch.zeros(2, 4, 2)), "points must be"),
        (lambda c: carve(torch.ones(2, 1, 8, 8), c.K, c.R, c.t, c.size, GRID.centers()[None]), "masks must be"),
        (lambda c: carve(torch.ones(1, 2, 1, 8, 8), c.K[None], c.R[None], c.t[None], c.size[None], GRID.centers()), "centers must be"),
        (lambda c: visual_hull(torch.ones(3, 8, 8), c, GRID.centers()), "3 masks need 3 cameras"),
        (lambda c: visual_hull(torch.ones(2, 1, 8, 8), c, GRID.centers()), "masks must be"),
    ],
)
def test_bad_shapes_are_named(call, message):
    cams = axis_cameras(["+x", "+z"], distance=2.0)
    with pytest.raises(ValueError, match=message):
        call(cams)


@pytest.mark.parametrize("r", [1, 2, 3, 5, 8, 13])
def test_the_sparse_table_max_filter_equals_max_pooling(r):
    import torch.nn.functional as F

    from calib.hull import _max_filter_1d

    torch.manual_seed(r)
    x = (torch.rand(3, 1, 40, 57) > 0.95).float() * torch.rand(3, 1, 40, 57)
    for dim, kernel, pad in ((-2, (2 * r + 1, 1), (r, 0)), (-1, (1, 2 * r + 1), (0, r))):
        assert torch.equal(_max_filter_1d(x, r, dim), F.max_pool2d(x, kernel, stride=1, padding=pad))


def _fill_inputs(cams: Cameras, masks: torch.Tensor):
    """``silhouette_fill``'s camera, grid and touching-hull arguments for one sample."""
    centres = GRID.centers()[None]
    args = [x[None].float() for x in (cams.K, cams.R, cams.t, cams.size)]
    hull = carve(masks[None, :, None], *args, centres, footprint=True).hull
    return hull, masks[None, :, None], args, centres


def test_fill_puts_back_a_thin_rod_the_reconstruction_missed():
    """A rod one voxel thick (x from 4 to 27 at y = z = 16), seen from far along +y, +z and −x (the rays
    parallel to the axes: a perspective ray that clips an end voxel's corner between two samples of
    the march lands in the next voxel, which the touching hull holds too): a reconstruction
    that believes in it only at 0.2 (below the 0.3 it is read at; 0.1 elsewhere in the hull) explains
    none of its silhouettes; filled, every rod voxel is raised to 0.5 and nothing else is, and the
    result explains every silhouette (a second fill raises nothing)."""
    cams = axis_cameras(["+y", "+z", "-x"], distance=50.0, size=128, half_width=0.6)
    lo, hi = np.array([4, 16, 16]) / 32 - 0.5, np.array([28, 17, 17]) / 32 - 0.5
    masks = ray_cast(cams, box_hits(0, lo, hi))
    hull, m, args, centres = _fill_inputs(cams, masks)
    rod = torch.zeros(32, 32, 32, dtype=torch.bool)
    rod[4:28, 16, 16] = True
    assert bool(hull[0][rod].ge(0.5).all())
    volume = torch.where(rod, 0.2, 0.1 * hull[0])[None]
    out, filled = silhouette_fill(volume, hull, m, *args, centres)
    assert bool(out[0][rod].ge(0.5).all())
    assert int(filled[0]) == int(rod.sum()) == int((out > volume).sum())
    again, more = silhouette_fill(out, hull, m, *args, centres)
    assert int(more[0]) == 0 and torch.equal(again, out)


def test_fill_leaves_a_reconstruction_that_explains_its_silhouettes():
    """The cube [-0.25, 0.25]³ from six axis views, reconstructed exactly (1 inside, 0 outside): every
    silhouette ray passes through an occupied voxel, nothing is raised."""
    cams = axis_cameras(AXES, distance=2.0, half_width=0.6)
    masks = ray_cast(cams, box_hits(0.25))
    hull, m, args, centres = _fill_inputs(cams, masks)
    volume = (GRID.centers().abs() < 0.25).all(-1).float()[None]
    out, filled = silhouette_fill(volume, hull, m, *args, centres)
    assert int(filled[0]) == 0 and torch.equal(out, volume)


def test_fill_raises_the_likeliest_voxel_on_the_ray_inside_the_hull():
    """One view straight down −z onto a single voxel's silhouette column: of the voxels on that ray, the
    one the reconstruction finds likeliest (0.25 at z = 20, against 0.2 at z = 10 and 0.28 outside the
    hull) is the one raised; a batch of two samples is filled each on its own."""
    cams = axis_cameras(["+z"], distance=50.0, size=128, half_width=0.5)
    lo, hi = np.array([16, 16, 0]) / 32 - 0.5, np.array([17, 17, 32]) / 32 - 0.5
    masks = ray_cast(cams, box_hits(0, lo, hi))
    hull, m, args, centres = _fill_inputs(cams, masks)
    hull = hull.clone()
    hull[0, 16, 16, 25] = 0.0  # this voxel outside the hull
    volume = torch.zeros(1, 32, 32, 32)
    volume[0, 16, 16, 10], volume[0, 16, 16, 20], volume[0, 16, 16, 25] = 0.2, 0.25, 0.28
    two = [torch.cat([x, x]) for x in (volume, hull, m, *args, centres)]
    two[0] = torch.cat([volume, torch.zeros_like(volume)])
    out, filled = silhouette_fill(*two)
    assert filled.tolist() == [1, 1]
    assert out[0, 16, 16, [10, 20, 25]].tolist() == pytest.approx([0.2, 0.5, 0.28])
    assert torch.equal(out[0] > volume[0], torch.nn.functional.one_hot(torch.tensor(16 * 1024 + 16 * 32 + 20), 32**3).view(32, 32, 32).bool())
    assert int((out[1] > 0).sum()) == 1  # the empty sample: some voxel of the column raised, nothing else


def test_fill_contract():
    cams = axis_cameras(["+z"], distance=2.0, size=16)
    hull, m, args, centres = _fill_inputs(cams, torch.ones(1, 16, 16))
    with pytest.raises(ValueError, match="value must be above threshold"):
        silhouette_fill(hull, hull, m, *args, centres, threshold=0.5, value=0.5)
    with pytest.raises(ValueError, match="masks must be"):
        silhouette_fill(hull, hull, m[:, :, 0], *args, centres)
