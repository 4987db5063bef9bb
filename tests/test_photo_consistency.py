"""Photo-consistency (calib.photo_consistency) and what it tells silhouette coherence: the half turn of a box."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from calib.cameras import Cameras, r2n2_cameras
from calib.coherence_poses import estimate_coherence_poses, r2n2_coherence_options, relative_rotation_deg, silhouette_coherence
from calib.photo_consistency import PhotoConsistencyOptions, PhotoScorer, photo_consistency

HALF = torch.tensor([0.4, 0.2, 0.28])  # a box 2 : 1 : 1.4, the same silhouettes after a half turn about +Y
FACES = torch.tensor([[1.0, 0.1, 0.1], [0.1, 1.0, 0.1], [1.0, 1.0, 0.1], [0.1, 1.0, 1.0], [0.1, 0.1, 1.0], [1.0, 0.1, 1.0]])  # -x +x -y +y -z +z


def cameras(azimuths, size: int = 137) -> Cameras:
    return r2n2_cameras(np.array([[az, 27.0, 0, 0.8, 25] for az in azimuths]), size)


def render_box(cams: Cameras, faces: torch.Tensor = FACES) -> tuple[torch.Tensor, torch.Tensor]:
    """``(V, S, S, 3)`` uint8 images and ``(V, S, S)`` masks of the box centred at the origin, each face its colour (ray casting, slabs)."""
    size = int(cams.size[0, 0])
    v, u = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3).double()
    images, masks = [], []
    for i in range(len(cams)):
        K, R = cams.K[i].double(), cams.R[i].double()
        d = pix @ torch.linalg.inv(K).T @ R  # world directions (rows: Rᵀ K⁻¹ p)
        o = cams.centers[i].double()
        inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        t0, t1 = (-HALF.double() - o) * inv, (HALF.double() - o) * inv
        near, far = torch.minimum(t0, t1), torch.maximum(t0, t1)
        t_in, axis = near.max(dim=1)
        hit = t_in < far.min(dim=1).values
        side = (d[torch.arange(len(d)), axis] < 0).long()  # entering against the ray: the + face
        colour = faces[2 * axis + side]
        img = torch.where(hit[:, None], colour, torch.ones(3))
        images.append((img.reshape(size, size, 3) * 255).round().to(torch.uint8))
        masks.append(hit.reshape(size, size).float())
    return torch.stack(images), torch.stack(masks)


def turned(cams: Cameras, views, deg: float) -> Cameras:
    """The cameras ``views`` turned about +Y through the origin by ``deg``."""
    a = math.radians(deg)
    Y = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=cams.R.dtype)
    R, t = cams.R.clone(), cams.t.clone()
    for i in views:
        C = Y @ cams.centers[i]
        R[i] = cams.R[i] @ Y.T
        t[i] = -R[i] @ C
    return Cameras(cams.K, R, t, cams.size)


@pytest.fixture(scope="module")
def box():
    cams = cameras([20.0, 110.0, 200.0, 290.0])
    images, masks = render_box(cams)
    return images, masks, cams


def test_the_true_cameras_of_a_coloured_box_are_the_consistent_ones(box):
    """Views 1-3 turned half-way round: the silhouettes agree as well (coherence the same), the colours do not."""
    images, masks, cams = box
    wrong = turned(cams, [1, 2, 3], 180.0)
    assert float(silhouette_coherence(masks, wrong).mean()) > float(silhouette_coherence(masks, cams).mean()) - 0.01
    true, bad = photo_consistency(images, masks, cams), photo_consistency(images, masks, wrong)
    # (the hull of four views is a third larger than the box: its surface off the box's disagrees under any cameras)
    assert true < 0.5 and bad > true + 0.1, (true, bad)
    # A quarter turn of one view is wrong too, and the batched scorer gives each camera set its own score.
    quarter = turned(cams, [2], 90.0)
    scorer = PhotoScorer(images, masks, cams.K, options=PhotoConsistencyOptions())
    both = scorer.score(torch.stack([cams.R, quarter.R]), torch.stack([cams.t, quarter.t]))
    assert float(both[0]) == pytest.approx(true, abs=1e-4) and float(both[1]) == pytest.approx(photo_consistency(images, masks, quarter), abs=1e-4)
    assert float(both[1]) > true + 0.02, both


def test_a_box_of_one_colour_cannot_tell_and_moves_nothing(box):
    _, masks, cams = box
    grey, _ = render_box(cams, torch.full((6, 3), 0.6))
    assert math.isnan(photo_consistency(grey, masks, cams))
    res = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(), images=grey)
    assert res.report["photo"]["views_moved"] == 0 and all(s is None for s in res.report["photo"]["scores"])


def test_the_colours_tell_the_half_turn_the_silhouettes_cannot(box):
    """Silhouettes alone: the box's half turns are equally good. With the images the estimate is the true one."""
    images, masks, cams = box
    blind = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options())
    assert blind.report["ambiguous"]
    res = estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(), images=images)
    err = relative_rotation_deg(res.cameras.R, cams.R)
    assert float(err.max()) < 10.0, err
    photos = [h.photo for h in res.hypotheses]
    assert res.report["photo"]["weight"] > 0 and photos[0] == min(photos), photos  # the chosen hypothesis is the most consistent
    assert [h.photo for h in res.hypotheses] == pytest.approx([s for s in res.report["photo"]["scores"]], nan_ok=True)


def test_images_that_do_not_match_the_masks_are_a_one_line_error(box):
    from calib.coherence_poses import CoherencePoseError

    images, masks, cams = box
    with pytest.raises(CoherencePoseError, match="images must be"):
        estimate_coherence_poses(masks, cams.K, r2n2_coherence_options(), images=images[:, :50])
