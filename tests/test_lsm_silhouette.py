"""The calibrated route's silhouette, hull and prior inputs (lsm_fusion.LSMConfig: silhouette_input, hull_input, prior_input)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from calib.cameras import r2n2_cameras
from lsm_fusion import LSMConfig, LSMFusionNet
from lsm_fusion.unproject import grid_centers
from p2v.data.augment import AugmentParams, CropBox, Preprocess, preprocess_masks, preprocess_views
from p2v.routes import CalibratedRoute, PriorRoute
from p2v.train.state import _expand_input_channels

SMALL = dict(encoder="resnet", feature_channels=8, fusion="mctx", grid_channels=8, unet3d_channels=(8, 16), mctx_hidden=4, image_size=64)


def _cameras(views: int, size: int = 64):
    meta = np.array([[360.0 * i / views + 20, 27.0, 0.0, 0.8, 25.0] for i in range(views)])
    return r2n2_cameras(meta, size, size)


def _batch(b: int = 2, v: int = 3, size: int = 64, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    cams = _cameras(v, size)
    return {
        "images": torch.randn(b, v, 3, size, size, generator=g),
        "masks": (torch.rand(b, v, 1, size, size, generator=g) > 0.5).float(),
        "K": cams.K[None].expand(b, v, 3, 3).float(),
        "R": cams.R[None].expand(b, v, 3, 3).float(),
        "t": cams.t[None].expand(b, v, 3).float(),
        "image_size": cams.size[None].expand(b, v, 2).float(),
        "grid_translate": torch.full((b, 3), -0.5),
        "grid_scale": torch.ones(b),
        "voxels": (torch.rand(b, 32, 32, 32, generator=g) > 0.7).float(),
    }



def _forward_args(b: dict) -> list:
    """The positional inputs of ``LSMFusionNet.forward`` from a :func:`_batch`."""
    return [b[key] for key in ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")]


def _with_weights_of(model: LSMFusionNet, cfg: LSMConfig) -> LSMFusionNet:
    """An eval-mode model of ``cfg`` with ``model``'s weights (configs that differ in inference choices only)."""
    other = LSMFusionNet(cfg).eval()
    other.load_state_dict(model.state_dict())
    return other


def test_preprocess_masks_follow_crop_flip_and_resize():
    rng = np.random.default_rng(0)
    views = np.zeros((2, 137, 137, 4), np.uint8)
    views[:, 30:90, 20:60, :3] = rng.integers(0, 255, (2, 60, 40, 3))
    views[:, 30:90, 20:60, 3] = 255  # an opaque block left of centre
    cfg = Preprocess(train=False)
    params = AugmentParams(np.full(3, 240 / 255.0), flips=np.array([False, True]))
    _, geometry = preprocess_views(views, cfg, params=params)
    masks = preprocess_masks(views, geometry)
    assert masks.shape == (2, 1, 224, 224) and masks.dtype == torch.float32
    assert 0.0 <= float(masks.min()) and float(masks.max()) <= 1.0
    # The crop is the centre 128 of 137 (offset 4), the resize 224/128: the block spans
    # x in [16, 56) of the crop -> [28, 98) of the output; the flipped view mirrors it.
    box = CropBox.centre(137, 137, 128, 128)
    x0, x1 = (20 - box.left) * 224 / 128, (60 - box.left) * 224 / 128
    cols = masks[0, 0].amax(dim=0) > 0.5
    assert abs(int(cols.nonzero().min()) - x0) <= 1 and abs(int(cols.nonzero().max()) + 1 - x1) <= 1
    torch.testing.assert_close(masks[1, 0], masks[0, 0].flip(-1), atol=1e-4, rtol=0)


def test_new_inputs_start_as_the_old_model():
    """Grown input channels at zero + a zero skip: the extended model computes what the old one did."""
    torch.manual_seed(0)
    old = LSMFusionNet(LSMConfig(**SMALL)).eval()
    new = LSMFusionNet(LSMConfig(**SMALL, silhouette_input=True, hull_input=True, prior_input=True)).eval()
    own = new.state_dict()
    state = {}
    for k, v in old.state_dict().items():
        state[k] = v if own[k].shape == v.shape else _expand_input_channels(v, own[k])
        assert state[k] is not None, k
    missing, unexpected = new.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith("grid_skip") for k in missing)
    b = _batch()
    args = _forward_args(b)
    with torch.no_grad():
        ref = old(*args).logits
        out = new(*args, masks=b["masks"], prior=torch.rand(2, 32, 32, 32)).logits
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_expand_input_channels_refuses_other_shape_changes():
    assert _expand_input_channels(torch.ones(4, 3, 3, 3), torch.zeros(4, 2, 3, 3)) is None
    assert _expand_input_channels(torch.ones(4, 3, 3, 3), torch.zeros(5, 4, 3, 3)) is None
    assert _expand_input_channels(torch.ones(4), torch.zeros(5)) is None
    grown = _expand_input_channels(torch.ones(4, 3, 3, 3), torch.zeros(4, 5, 3, 3))
    assert grown.shape == (4, 5, 3, 3) and float(grown[:, :3].min()) == 1 and float(grown[:, 3:].abs().max()) == 0


def test_hull_channels_reach_the_logits_and_learn():
    torch.manual_seed(0)
    model = LSMFusionNet(LSMConfig(**SMALL, silhouette_input=True, hull_input=True))
    b = _batch()
    out = CalibratedRoute().forward(model, b, views=3, with_loss=True)
    out.loss.backward()
    # The skip starts at zero but gets a gradient, and every new input channel does too.
    assert float(model.grid_skip.weight.detach().abs().max()) == 0.0 and float(model.grid_skip.weight.grad.abs().max()) > 0
    conv1 = model.encoder.backbone.conv1.weight
    assert conv1.shape[1] == 4 and float(conv1.grad[:, 3].abs().max()) > 0
    assert model.view_block[0][0].weight.shape[1] == model.config.unprojected_channels == 8 + 3


def test_silhouette_model_needs_masks():
    from p2v.errors import P2VError

    model = LSMFusionNet(LSMConfig(**SMALL, hull_input=True))
    b = _batch()
    b.pop("masks")
    with pytest.raises(P2VError, match="silhouettes"):
        CalibratedRoute().forward(model, b, views=2)


def test_prior_is_optional_and_absent_means_one_half():
    torch.manual_seed(0)
    model = LSMFusionNet(LSMConfig(**SMALL, prior_input=True)).eval()
    torch.nn.init.normal_(model.grid_skip.weight)
    b = _batch()
    args = _forward_args(b)
    with torch.no_grad():
        none = model(*args).logits
        half = model(*args, prior=torch.full((2, 32, 32, 32), 0.5)).logits
        some = model(*args, prior=torch.rand(2, 32, 32, 32)).logits
    torch.testing.assert_close(none, half)
    assert float((some - none).abs().max()) > 1e-3


class _FixedPrior:
    """A stand-in for UncalibratedPrior: a fixed, asymmetric volume (a block in the +x, +z corner)."""

    def __call__(self, images, max_views=0):
        p = torch.zeros(images.shape[0], 32, 32, 32)
        p[:, 20:, 10:20, 24:] = 1.0
        return p


def test_prior_route_drops_and_rotates_the_prior():
    seen = {}

    class Spy(CalibratedRoute):
        def forward(self, model, batch, views, with_loss=False):
            seen["prior"] = batch["prior"]
            return super().forward(model, batch, views, with_loss)

    model = LSMFusionNet(LSMConfig(**SMALL, prior_input=True))
    b = _batch(b=4)
    route = PriorRoute(Spy(), _FixedPrior(), dropout=1.0)
    route.forward(model, b, 2, with_loss=True)
    assert torch.equal(seen["prior"], torch.full((4, 32, 32, 32), 0.5))  # all dropped in training
    route.forward(model, b, 2, with_loss=False)
    assert torch.equal(seen["prior"], _FixedPrior()(b["images"]))  # never dropped in evaluation
    # After the random-yaw augmentation the prior turns with the voxels.
    from lsm_fusion.augment import rotate_voxels_yaw

    yaw = torch.tensor([0.0, math.pi / 2, math.pi, 3 * math.pi / 2], dtype=torch.float64)
    route.forward(model, {**b, "yaw": yaw}, 2, with_loss=False)
    expected = rotate_voxels_yaw(_FixedPrior()(b["images"]), yaw, quarter_turns=True)
    assert torch.equal(seen["prior"], expected) and not torch.equal(seen["prior"][1], seen["prior"][0])


def test_prior_views_computes_the_prior_from_evenly_spaced_views(monkeypatch):
    """``prior_views``: the prior of a model that takes one comes from at most that many views, evenly
    spaced, wherever it is computed for the model alone (PriorRoute: p2v eval, the benchmarks)."""
    from p2v.routes import UncalibratedPrior, prior_view_indices

    assert prior_view_indices(8, 3) == [0, 3, 5] and prior_view_indices(4, 2) == [0, 2]
    assert prior_view_indices(3, 0) == prior_view_indices(3, 3) == prior_view_indices(3, 5) == [0, 1, 2]
    for bad in (dict(prior_views=2), dict(prior_input=True, prior_views=-1), dict(prior_input=True, prior_views=1.5)):
        with pytest.raises(ValueError, match="prior_views"):
            LSMConfig(**SMALL, **bad)
    cfg = LSMConfig(**SMALL, prior_input=True, prior_views=2)
    assert LSMConfig.from_dict(cfg.to_dict()).prior_views == 2
    seen, got = [], {}
    prior = UncalibratedPrior()
    monkeypatch.setattr(prior.net, "encode_decode", lambda x, _f=prior.net.encode_decode: (seen.append(x.clone()), _f(x))[1])

    class Spy(CalibratedRoute):  # the model itself is not run: the prior is what is tested
        def forward(self, model, batch, views, with_loss=False):
            got["prior"] = batch["prior"]

    images = torch.randn(1, 5, 3, 224, 224)
    PriorRoute(Spy(), prior).forward(LSMFusionNet(cfg).eval(), {"images": images}, 5)
    assert len(seen) == 1 and torch.equal(seen[0], images[0, [0, 2]])
    assert torch.equal(got["prior"], prior(images[:, [0, 2]])) and got["prior"].shape == (1, 32, 32, 32)


def test_soft_hull_of_true_silhouettes_contains_the_object():
    """The hull channels: every occupied voxel projects inside every view's silhouette (fraction = product = 1)."""
    from calib.hull import carve
    from p2v.synth.categories import make_object
    from p2v.synth.raycast import render_view

    obj = make_object("chair", 3)
    cams = _cameras(3, 96)
    masks = []
    for i in range(3):
        rgba = render_view(obj, cams.K[i].numpy(), cams.R[i].numpy(), cams.t[i].numpy(), 96, 96, supersample=1)
        masks.append(torch.from_numpy(rgba[..., 3].astype(np.float32) / 255.0))
    centers = grid_centers(torch.full((1, 3), -0.5), torch.ones(1), 32)
    occ = torch.from_numpy(obj.sdf(centers.reshape(-1, 3).numpy()) <= 0).reshape(32, 32, 32)
    grids = carve(torch.stack(masks)[None, :, None], cams.K[None].float(), cams.R[None].float(), cams.t[None].float(), cams.size[None].float(), centers)
    assert occ.sum() > 50
    inside = grids.fraction[0][occ]
    assert float((inside > 0.5).float().mean()) > 0.97
    assert float(grids.hull[0][~occ].mean()) < float(grids.hull[0][occ].mean())


def test_freeze_per_view_trains_only_the_3d_part():
    from p2v.train.config import default_stages
    from p2v.train.loop import set_stage_mode

    (stage,) = default_stages("calibrated", 0, 2, 4, freeze=True, freeze_per_view=True)
    assert stage.freeze_encoder_decoder
    model = LSMFusionNet(LSMConfig(**SMALL, hull_input=True))
    trainable = {id(p) for p in set_stage_mode(model, stage)}
    for name in ("encoder", "view_block", "fusion"):
        part = getattr(model, name)
        assert not part.training and all(id(p) not in trainable for p in part.parameters())
    assert all(id(p) in trainable for p in model.unet3d.parameters()) and id(model.grid_skip.weight) in trainable
    (free,) = default_stages("calibrated", 0, 2, 4, freeze=True)
    assert not free.freeze_encoder_decoder  # the calibrated route trains end to end unless asked


def test_visual_hull_route_evaluates_without_a_network(tmp_path):
    """The hull row of the accuracy tables: p2v.evaluate with model=None and VisualHullRoute on the example objects."""
    from pathlib import Path

    from p2v.data.r2n2 import R2N2Dataset
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.routes import VisualHullRoute

    root = Path(__file__).resolve().parents[1] / "p2v" / "examples" / "sample"
    ds = R2N2Dataset(root, split="test", n_views=8, random_views=False, preprocess=Preprocess(train=False))
    summary = evaluate(None, VisualHullRoute(), ds, EvalConfig(view_counts=(1, 2, 8), workers=0), progress=False)
    iou = {n: summary["results"][str(n)]["mean_over_samples"]["iou@0.3"] for n in (1, 2, 8)}
    # Carving only removes: more views, a tighter hull and a higher IoU; one view is a cone.
    assert iou[1] < 0.3 < iou[8] and iou[1] < iou[2] < iou[8]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=__import__("p2v.data.r2n2", fromlist=["collate"]).collate)))
    occ = VisualHullRoute().forward(None, batch, 8).volume.bool()
    gt = batch["voxels"].bool()
    # The hull contains (almost all of) the voxelised object: voxels are kept where their projection touches every silhouette.
    assert float((occ & gt).sum() / gt.sum()) > 0.95


def test_footprint_hull_contains_the_voxelised_object():
    """Centre carving drops voxels the object only partly fills; footprint carving keeps them (recall ~1) at little cost in IoU."""
    from pathlib import Path

    from calib.hull import carve
    from p2v.data.r2n2 import R2N2Dataset, collate

    root = Path(__file__).resolve().parents[1] / "p2v" / "examples" / "sample"
    ds = R2N2Dataset(root, split="test", n_views=8, random_views=False, preprocess=Preprocess(train=False))
    b = collate([ds[i] for i in range(len(ds))])
    centers = grid_centers(b["grid_translate"], b["grid_scale"], 32)
    gt = b["voxels"].bool()
    args = (b["masks"], b["K"], b["R"], b["t"], b["image_size"], centers)
    recall = {}
    for fp in (False, True):
        occ = carve(*args, footprint=fp).occupancy()
        recall[fp] = float((occ & gt).sum() / gt.sum())
    assert recall[False] < 0.85 < 0.97 < recall[True]


def test_prior_containment_measures_the_mass_inside_the_hull():
    from lsm_fusion.model import prior_containment

    hull = torch.zeros(3, 32, 32, 32)
    hull[:, 8:24, 8:24, 8:24] = 1.0
    prior = torch.zeros(3, 32, 32, 32)
    prior[0, 10:20, 10:20, 10:20] = 0.9  # inside
    prior[1, 0:4, 0:4, 0:4] = 1.0  # outside
    prior[2, 4:12, 8:24, 8:24] = 1.0  # half in: x 4..8 out, 8..12 in
    c = prior_containment(prior, hull)
    torch.testing.assert_close(c, torch.tensor([1.0, 0.0, 0.5]))
    assert float(prior_containment(torch.zeros(1, 32, 32, 32), hull[:1])) == 1.0  # no mass: nothing contradicts


def test_prior_gate_drops_a_prior_that_contradicts_the_silhouettes():
    """Gated model: a prior outside the hull is treated as absent, one inside as given; the flags say which."""
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="prior_gate needs"):
        LSMConfig(**SMALL, prior_input=True, prior_gate=0.5)
    with pytest.raises(ValueError, match="prior_gate must be"):
        LSMConfig(**SMALL, prior_input=True, hull_input=True, prior_gate=1.5)
    cfg = LSMConfig(**SMALL, prior_input=True, hull_input=True)
    model = LSMFusionNet(cfg).eval()
    torch.nn.init.normal_(model.grid_skip.weight)
    gated = _with_weights_of(model, LSMConfig(**{**cfg.to_dict(), "prior_gate": 0.8}))
    b = _batch(b=2)
    b["masks"] = torch.ones_like(b["masks"])
    b["masks"][..., :24, :] = 0.0  # the hull leaves out what projects into the upper part of every view
    args = _forward_args(b)
    with torch.no_grad():
        prior = torch.zeros(2, 32, 32, 32)
        prior[0, 12:20, 12:20, 12:20] = 1.0  # the middle of the grid: inside every view's silhouette
        prior[1] = 1.0  # everything: much of it outside the hull
        plain = model(*args, masks=b["masks"], prior=prior)
        none = model(*args, masks=b["masks"])
        out = gated(*args, masks=b["masks"], prior=prior)
        ungated = gated(*args, masks=b["masks"], prior=prior, gate_prior=False)  # shape-prior poses: no gate
    assert float(plain.prior_containment[0]) > 0.99 and float(plain.prior_containment[1]) < 0.8
    assert plain.prior_used.tolist() == [True, True] and out.prior_used.tolist() == [True, False]
    assert none.prior_used.tolist() == [False, False] and none.prior_containment is None
    torch.testing.assert_close(out.logits[0], plain.logits[0])
    torch.testing.assert_close(out.logits[1], none.logits[1])
    torch.testing.assert_close(ungated.logits, plain.logits)
    assert ungated.prior_used.tolist() == [True, True]
    assert float((plain.logits[1] - none.logits[1]).abs().max()) > 1e-3


def test_prior_blend_averages_the_output_with_the_prior_where_it_is_used():
    """``prior_blend``: per view count the prior's weight in the output, only where the gate lets it in."""
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="prior_blend needs"):
        LSMConfig(**SMALL, prior_blend=(0.5,))
    with pytest.raises(ValueError, match="prior_blend weights"):
        LSMConfig(**SMALL, prior_input=True, prior_blend=(1.5,))
    cfg = LSMConfig(**SMALL, prior_input=True, hull_input=True, prior_gate=0.8)
    blend = LSMConfig(**{**cfg.to_dict(), "prior_blend": [0.5, 0.25]})
    assert blend.prior_blend == (0.5, 0.25) and LSMConfig.from_dict(blend.to_dict()) == blend
    assert [blend.blend_weight(v) for v in (1, 2, 3, 8)] == [0.5, 0.25, 0.25, 0.25] and cfg.blend_weight(2) == 0.0
    model = LSMFusionNet(cfg).eval()
    blended = _with_weights_of(model, blend)
    b = _batch(b=2, v=2)
    b["masks"] = torch.ones_like(b["masks"])
    b["masks"][..., :24, :] = 0.0
    args = _forward_args(b)
    prior = torch.zeros(2, 32, 32, 32)
    prior[0, 12:20, 12:20, 12:20] = 1.0  # inside the hull: used
    prior[1] = 1.0  # gated out
    with torch.no_grad():
        plain, out = model(*args, masks=b["masks"], prior=prior), blended(*args, masks=b["masks"], prior=prior)
        none = blended(*args, masks=b["masks"])
    assert out.prior_used.tolist() == [True, False]
    torch.testing.assert_close(out.volume[0], 0.75 * plain.volume[0] + 0.25 * prior[0])  # 2 views: weight 0.25
    torch.testing.assert_close(torch.sigmoid(out.logits), out.volume, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out.volume[1], plain.volume[1])  # gated out: the network's own output
    torch.testing.assert_close(none.volume, model(*args, masks=b["masks"]).volume)  # no prior: nothing to blend


def test_hull_levels_start_as_the_model_without_them_and_get_gradients():
    """hull_levels add per-view and hull channels after every other one: a model trained without them loads
    with them at zero and computes what it did, and each new channel gets a gradient."""
    torch.manual_seed(0)
    base = dict(SMALL, silhouette_input=True, hull_input=True, prior_input=True, hull_footprint=True)
    old = LSMFusionNet(LSMConfig(**base)).eval()
    torch.nn.init.normal_(old.grid_skip.weight)  # a trained skip: the old channels must keep their weights
    new = LSMFusionNet(LSMConfig(**base, hull_levels=(0.0, 0.25)))
    assert new.config.unprojected_channels == old.config.unprojected_channels + 2
    assert new.config.grid_extras == old.config.grid_extras + 2
    own = new.state_dict()
    state = {k: v if own[k].shape == v.shape else _expand_input_channels(v, own[k]) for k, v in old.state_dict().items()}
    assert sum(own[k].shape != v.shape for k, v in old.state_dict().items()) == 3  # view block, 3D U-Net input, skip
    new.load_state_dict(state)
    new.eval()
    b = _batch()
    args = _forward_args(b)
    prior = torch.rand(2, 32, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(new(*args, masks=b["masks"], prior=prior).logits, old(*args, masks=b["masks"], prior=prior).logits, atol=1e-5, rtol=1e-5)
    new.train()
    out = CalibratedRoute().forward(new, b, views=3, with_loss=True)
    out.loss.backward()
    assert float(new.grid_skip.weight.grad[0, -2:].abs().min()) > 0
    assert float(new.view_block[0][0].weight.grad[:, -2:].abs().max()) > 0


def test_hull_levels_sample_between_the_centre_and_the_touching_hull():
    """Growing the silhouettes by a quarter footprint carves a hull between centre carving and footprint carving."""
    from calib.hull import dilate_to_footprint, grid_center_and_voxel

    b = _batch(b=1, v=4, size=224)  # a voxel's footprint is ~6 pixels here
    masks = torch.zeros(4, 1, 224, 224)
    masks[..., 80:140, 100:124] = 1
    centers = grid_centers(b["grid_translate"], b["grid_scale"], 32)
    args = (b["K"][0], b["R"][0], b["t"][0], b["image_size"][0], *grid_center_and_voxel(centers, 4))
    areas = [float(dilate_to_footprint(masks, *args, fraction=f).sum()) if f else float(masks.sum()) for f in (0.0, 0.25, 0.5)]
    assert areas[0] < areas[1] < areas[2]
    torch.testing.assert_close(dilate_to_footprint(masks, *args), dilate_to_footprint(masks, *args, fraction=0.5))
    with pytest.raises(ValueError, match="fraction"):
        dilate_to_footprint(masks, *args, fraction=-0.1)
    with pytest.raises(ValueError, match="hull_levels"):
        LSMConfig(**SMALL, hull_levels=(0.25,))
    with pytest.raises(ValueError, match="hull_levels"):
        LSMConfig(**SMALL, hull_input=True, hull_levels=(1.5,))
    assert LSMConfig.from_dict(LSMConfig(**SMALL, hull_input=True, hull_levels=(0, 0.25)).to_dict()).hull_levels == (0.0, 0.25)


def test_footprint_samples_are_each_grown_silhouette_sampled_on_its_own():
    """One projection and one sampling for all levels, the larger growths from the smaller ones with
    separable max filters: the very values of a square max filter per level and per view, then
    :func:`silhouette_samples`, in the order asked (repeats included)."""
    from calib.hull import _footprint_radius, footprint_samples, grid_center_and_voxel, silhouette_samples

    b = _batch(b=1, v=4, size=224)
    g = torch.Generator().manual_seed(0)
    masks = (torch.nn.functional.avg_pool2d(torch.rand(4, 1, 224, 224, generator=g), 9, 1, 4) > 0.52).float()
    centers = grid_centers(b["grid_translate"], b["grid_scale"], 32)
    cams = (b["K"][0], b["R"][0], b["t"][0], b["image_size"][0])
    foot = grid_center_and_voxel(centers, 4)
    points = centers.reshape(1, -1, 3)
    fractions = (0.5, 0.0, 0.25, 0.5)
    got = footprint_samples(masks, *cams, points, *foot, fractions=fractions)
    assert got.shape == (4, 4, 32**3)
    for i, f in enumerate(fractions):
        radius = _footprint_radius(masks, *cams, *foot, f)
        assert f == 0 or int(radius.max()) > 0
        grown = torch.stack([torch.nn.functional.max_pool2d(m, 2 * int(r) + 1, stride=1, padding=int(r)) for m, r in zip(masks, radius)])
        torch.testing.assert_close(got[:, i], silhouette_samples(grown, *cams, points), atol=0, rtol=0)
    with pytest.raises(ValueError, match="fractions"):
        footprint_samples(masks, *cams, points, *foot, fractions=())


def test_hull_blend_averages_the_hull_in_where_the_prior_is_not():
    """``hull_blend``: per view count the weight of the hull carved at ``hull_blend_level`` in the output,
    for the samples whose output was not averaged with the prior (here: the gated-out one)."""
    from calib.hull import dilate_to_footprint, grid_center_and_voxel, silhouette_samples

    torch.manual_seed(0)
    with pytest.raises(ValueError, match="hull_blend needs"):
        LSMConfig(**SMALL, hull_blend=(0.5,))
    with pytest.raises(ValueError, match="hull_blend weights"):
        LSMConfig(**SMALL, hull_input=True, hull_blend=(1.5,))
    cfg = LSMConfig(**SMALL, prior_input=True, hull_input=True, prior_gate=0.8, prior_blend=(0.5,))
    both = LSMConfig(**{**cfg.to_dict(), "hull_blend": [0.0, 0.4]})
    assert LSMConfig.from_dict(both.to_dict()) == both and [both.hull_blend_weight(v) for v in (1, 2, 5)] == [0.0, 0.4, 0.4]
    model = LSMFusionNet(cfg).eval()
    blended = _with_weights_of(model, both)
    b = _batch(b=2, v=2, size=224)
    b["masks"] = torch.zeros_like(b["masks"])
    b["masks"][..., 60:170, 50:180] = 1.0
    # cameras of 224-pixel images (a footprint of a few pixels), the network's input at 64 pixels
    small = dict(b, images=torch.randn(2, 2, 3, 64, 64), masks=torch.nn.functional.interpolate(b["masks"].flatten(0, 1), size=64).reshape(2, 2, 1, 64, 64))
    args = [small[k] for k in ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")]
    prior = torch.zeros(2, 32, 32, 32)
    prior[0, 14:18, 14:18, 14:18] = 1.0  # inside the hull: used and averaged in
    prior[1] = 1.0  # gated out: the hull is averaged in instead
    with torch.no_grad():
        plain, out = model(*args, masks=small["masks"], prior=prior), blended(*args, masks=small["masks"], prior=prior)
        one_view = blended(*[a[:, :1] if a.ndim > 2 and a.shape[1] == 2 else a for a in args], masks=small["masks"][:, :1], prior=prior)
    assert out.prior_blended.tolist() == [True, False] and out.hull_blended.tolist() == [False, True]
    torch.testing.assert_close(out.volume[0], plain.volume[0])  # the prior's average (the same in both models)
    centers = grid_centers(small["grid_translate"], small["grid_scale"], 32)
    cams = [small[k][1] for k in ("K", "R", "t", "image_size")]
    grown = dilate_to_footprint(small["masks"][1], *cams, *grid_center_and_voxel(centers[1:], 2), fraction=0.25)
    hull = silhouette_samples(grown, *cams, centers[1].reshape(1, -1, 3)).reshape(2, 32, 32, 32).prod(0)
    assert 0 < float(hull.mean()) < 1
    torch.testing.assert_close(out.volume[1], 0.6 * plain.volume[1] + 0.4 * hull, atol=1e-5, rtol=1e-4)
    assert one_view.hull_blended is None  # weight 0 at one view


def test_bench_prior_gate_chooses_the_hull_weight_where_the_prior_is_not_averaged_in(load_script):
    """scripts/bench_prior_gate.py: on records where averaging with the hull helps the objects that
    contradict the prior (and would hurt the others), the hull weight is chosen for those alone."""
    bpg = load_script("bench_prior_gate")
    hw = bpg.HULL_BLEND_GRID

    def rec(containment, without, hull_gain):
        row = {"containment": containment, "with": 0.8, "without": without, "blend": [0.8 + 0.01 * k for k in range(6)] + [0.85] * 5,
               "hull_with": [0.8 - w for w in hw], "hull_without": [without + hull_gain * w * (1.2 - w) for w in hw]}
        return {"views": {8: row}}

    records = [rec(0.95, 0.6, 0.0) for _ in range(5)] + [rec(0.2, 0.5, 0.5) for _ in range(5)]
    choice = bpg.choose(records, [8])
    assert choice["threshold"] > 0.2 and choice["blend"]["weights"]["8"] > 0  # category-like objects: the prior
    assert choice["hull_blend"]["weights"]["8"] == 0.6  # the rest: the hull, at the weight that maximises w (1.2 - w)
    tau, blend, blend_from, hull = bpg._summary_args(choice)
    s = bpg.summarise(records, [8], tau, blend, blend_from, hull)[8]
    assert s["gated_blend_hull"] > s["gated_blend"] and s["share_hull_blended"] == 0.5
    old = [{"views": {8: {k: v for k, v in r["views"][8].items() if not k.startswith("hull_")}}} for r in records]
    assert bpg.choose(old, [8])["hull_blend"]["weights"]["8"] == 0.0  # records of older runs: no hull average


def test_hull_clip_multiplies_the_output_with_the_touching_hull_last():
    """``hull_clip``: per view count, ``output·(1 − c + c·hull)`` after both averages, for every sample;
    a factor, so it commutes with them; the logits follow the volume."""
    from calib.hull import carve

    torch.manual_seed(0)
    with pytest.raises(ValueError, match="hull_clip needs"):
        LSMConfig(**SMALL, hull_clip=(0.5,))
    cfg = LSMConfig(**SMALL, hull_input=True, prior_input=True, prior_blend=(0.5,))
    clipped = LSMConfig(**{**cfg.to_dict(), "hull_clip": [0.0, 0.6]})
    assert LSMConfig.from_dict(clipped.to_dict()) == clipped and [clipped.hull_clip_weight(v) for v in (1, 2, 3)] == [0.0, 0.6, 0.6]
    model = LSMFusionNet(cfg).eval()
    other = _with_weights_of(model, clipped)
    b = _batch(b=2, v=2)
    args = _forward_args(b)
    prior = torch.rand(2, 32, 32, 32)
    with torch.no_grad():
        plain, out = model(*args, masks=b["masks"], prior=prior), other(*args, masks=b["masks"], prior=prior)
        one = other(*[a[:, :1] if a.ndim > 2 and a.shape[1] == 2 else a for a in args], masks=b["masks"][:, :1], prior=prior)
    centers = grid_centers(b["grid_translate"], b["grid_scale"], 32)
    hull = carve(b["masks"], *[b[k] for k in ("K", "R", "t", "image_size")], centers).hull
    assert 0 < float(hull.mean()) < 1 and out.hull_clip == 0.6 and plain.hull_clip == 0.0 and one.hull_clip == 0.0
    torch.testing.assert_close(out.volume, plain.volume * (0.4 + 0.6 * hull), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(torch.sigmoid(out.logits), out.volume, atol=1e-4, rtol=1e-3)


def test_silhouette_fill_makes_the_output_explain_every_silhouette_last():
    """``silhouette_fill``: per view count, :func:`calib.hull.silhouette_fill` of the output (after the
    factor with the hull) with the model's own hull, at the threshold reconstructions are read at; the
    logits follow the volume and ``filled`` counts the voxels raised (``None`` where it is off)."""
    from calib.hull import carve, silhouette_fill
    from lsm_fusion.model import FILL_THRESHOLD, FILL_VALUE

    torch.manual_seed(0)
    with pytest.raises(ValueError, match="silhouette_fill needs"):
        LSMConfig(**SMALL, silhouette_fill=(True,))
    with pytest.raises(ValueError, match="true/false per view count"):
        LSMConfig(**SMALL, hull_input=True, silhouette_fill=(0.5,))
    cfg = LSMConfig(**SMALL, hull_input=True, hull_clip=(0.5,))
    filling = LSMConfig(**{**cfg.to_dict(), "silhouette_fill": [False, True]})
    assert LSMConfig.from_dict(filling.to_dict()) == filling and [filling.fills(v) for v in (1, 2, 3)] == [False, True, True]
    model = LSMFusionNet(cfg).eval()
    with torch.no_grad():
        model.unet3d.head.bias -= 2.0  # an output well below the threshold: much to fill
    other = _with_weights_of(model, filling)
    b = _batch(b=2, v=2)
    b["masks"] = torch.zeros_like(b["masks"])
    b["masks"][..., 16:48, 28:36] = 1.0  # a bar the untrained model does not explain
    args = _forward_args(b)
    with torch.no_grad():
        plain, out = model(*args, masks=b["masks"]), other(*args, masks=b["masks"])
        one = other(*[a[:, :1] if a.ndim > 2 and a.shape[1] == 2 else a for a in args], masks=b["masks"][:, :1])
    centers = grid_centers(b["grid_translate"], b["grid_scale"], 32)
    cams = [b[k] for k in ("K", "R", "t", "image_size")]
    hull = carve(b["masks"], *cams, centers).hull
    expected, filled = silhouette_fill(plain.volume, hull, b["masks"], *cams, centers, threshold=FILL_THRESHOLD, value=FILL_VALUE)
    assert one.filled is None and plain.filled is None and int(filled.min()) > 0
    assert torch.equal(out.filled, filled)
    torch.testing.assert_close(out.volume, expected)
    assert bool((out.volume >= plain.volume).all())
    torch.testing.assert_close(torch.sigmoid(out.logits), out.volume, atol=1e-4, rtol=1e-3)


def test_bench_prior_gate_chooses_the_fill_with_the_clip_jointly(load_script):
    bpg = load_script("bench_prior_gate")
    grid = np.array(bpg.CLIP_GRID)
    records = [
        {"views": {1: {"clip": list(0.5 + 0.1 * grid), "clip_fill": list(0.45 + 0.1 * grid)}, 8: {"clip": list(0.8 - 0.2 * (grid - 0.3) ** 2), "clip_fill": list(0.82 - 0.2 * (grid - 0.6) ** 2)}}}
        for _ in range(3)
    ]
    clip, fill = bpg.choose_final(records, [1, 8])
    assert clip == {1: 1.0, 8: 0.6} and fill == {1: False, 8: True}
    assert bpg.per_view_flags(fill) == (False,) * 7 + (True,) and bpg.per_view_flags({1: False}) == ()
    assert bpg.choose_final([{"views": {1: {"clip": [0.5, 0.6]}}}], [1]) == ({1: 0.1}, {1: False})  # older records: no fill
    s = bpg.summarise([{"views": {8: {"with": 0.5, "without": 0.4, "containment": 0.9, "blend": [0.5] * 11, **records[0]["views"][8]}}}], [8], 0.5, clip={8: 0.6}, fill={8: True})
    assert s[8]["fill"] and s[8]["final"] == s[8]["final_filled"] == pytest.approx(0.82) and s[8]["final_no_fill"] == pytest.approx(0.8 - 0.2 * 0.09)


def test_bench_prior_gate_chooses_the_hull_clip_last_and_spreads_weights_over_view_counts(load_script):
    bpg = load_script("bench_prior_gate")
    grid = np.array(bpg.CLIP_GRID)
    records = [{"views": {1: {"clip": list(0.5 + 0.1 * grid)}, 8: {"clip": list(0.8 - 0.2 * (grid - 0.3) ** 2)}}} for _ in range(3)]
    assert bpg.choose_clip(records, [1, 8]) == {1: 1.0, 8: 0.3}
    assert bpg.choose_clip([{"views": {1: {"with": 0.5}}}], [1]) == {1: 0.0}  # older records: none
    assert bpg.per_view({1: 0.7, 2: 0.5, 4: 0.2, 8: 0.1}) == (0.7, 0.5, 0.35, 0.2, 0.175, 0.15, 0.125, 0.1) and bpg.per_view({}) == ()
    cfg = bpg.chosen_config(LSMConfig(**SMALL, hull_input=True, prior_input=True), {"threshold": 0.6, "blend": {"containment": 0.7, "weights": {"1": 0.7, "2": 0.5}}, "hull_blend": {"weights": {"1": 0.0, "2": 0.2}}})
    assert (cfg.prior_gate, cfg.prior_blend, cfg.prior_blend_containment, cfg.hull_blend, cfg.hull_clip) == (0.6, (0.7, 0.5), 0.7, (0.0, 0.2), ())


def test_prior_blend_logit_averages_logits_where_the_prior_is_averaged_in():
    """``prior_blend_logit``: ``σ((1 − w)·logit(output) + w·logit(prior))`` on the samples ``prior_blend``
    would average; one of the two per view count."""
    from lsm_fusion.model import _LOGIT_EPS

    with pytest.raises(ValueError, match="one average per view count"):
        LSMConfig(**SMALL, prior_input=True, prior_blend=(0.5, 0.2), prior_blend_logit=(0.0, 0.4))
    with pytest.raises(ValueError, match="prior_blend_logit"):
        LSMConfig(**SMALL, prior_blend_logit=(0.5,))
    base = LSMConfig(**SMALL, prior_input=True)
    cfg = LSMConfig(**{**base.to_dict(), "prior_blend": [0.5, 0.0], "prior_blend_logit": [0.0, 0.4]})
    assert LSMConfig.from_dict(cfg.to_dict()) == cfg and (cfg.blend_weight(2), cfg.blend_logit_weight(2), cfg.blend_logit_weight(5)) == (0.0, 0.4, 0.4)
    torch.manual_seed(0)
    model = LSMFusionNet(base).eval()
    mixed = _with_weights_of(model, cfg)
    b = _batch(b=1, v=2)
    args = _forward_args(b)
    prior = torch.rand(1, 32, 32, 32)
    with torch.no_grad():
        plain, out = model(*args, prior=prior), mixed(*args, prior=prior)
    odds = lambda x: torch.logit(x.clamp(_LOGIT_EPS, 1 - _LOGIT_EPS))  # noqa: E731
    torch.testing.assert_close(out.volume, torch.sigmoid(0.6 * odds(plain.volume) + 0.4 * odds(prior)), atol=1e-5, rtol=1e-4)
    assert bool(out.prior_blended[0])


def test_aligned_prior_blend_logit_raises_the_priors_weight_only_for_cameras_aligned_to_it():
    """``aligned_prior_blend_logit``: with ``gate_prior=False`` (shape-prior poses) the prior's logit weight
    is at least it; with any other cameras the output is the model's without it."""
    from lsm_fusion.model import _LOGIT_EPS

    with pytest.raises(ValueError, match="aligned_prior_blend_logit needs"):
        LSMConfig(**SMALL, aligned_prior_blend_logit=0.5)
    with pytest.raises(ValueError, match="aligned_prior_blend_logit must be"):
        LSMConfig(**SMALL, prior_input=True, aligned_prior_blend_logit=1.5)
    base = LSMConfig(**SMALL, prior_input=True, prior_blend_logit=(0.7, 0.2))
    cfg = LSMConfig(**{**base.to_dict(), "aligned_prior_blend_logit": 0.6})
    assert LSMConfig.from_dict(cfg.to_dict()) == cfg
    assert (cfg.blend_logit_weight(1, aligned=True), cfg.blend_logit_weight(2, aligned=True), cfg.blend_logit_weight(2)) == (0.7, 0.6, 0.2)
    torch.manual_seed(0)
    model = LSMFusionNet(LSMConfig(**SMALL, prior_input=True)).eval()
    before, after = _with_weights_of(model, base), _with_weights_of(model, cfg)
    b = _batch(b=1, v=2)
    args = _forward_args(b)
    prior = torch.rand(1, 32, 32, 32)
    with torch.no_grad():
        raw = model(*args, prior=prior)
        torch.testing.assert_close(after(*args, prior=prior).volume, before(*args, prior=prior).volume)  # other cameras: as without it
        aligned = after(*args, prior=prior, gate_prior=False)
    odds = lambda x: torch.logit(x.clamp(_LOGIT_EPS, 1 - _LOGIT_EPS))  # noqa: E731
    torch.testing.assert_close(aligned.volume, torch.sigmoid(0.4 * odds(raw.volume) + 0.6 * odds(prior)), atol=1e-5, rtol=1e-4)


def test_bench_prior_gate_chooses_logits_where_they_average_better(load_script):
    bpg = load_script("bench_prior_gate")
    grid = np.array(bpg.BLEND_GRID)

    def rec(v_best_logit: bool):
        prob, logit = list(0.6 + 0.1 * grid * (1 - grid)), list(0.6 + (0.2 if v_best_logit else 0.05) * grid * (1 - grid))
        return {"containment": 0.9, "with": 0.6, "without": 0.5, "blend": prob, "blend_logit": logit, "hull_with": [0.6] * 9, "hull_without": [0.5] * 9}

    records = [{"views": {1: rec(False), 2: rec(True)}} for _ in range(4)]
    choice = bpg.choose(records, [1, 2])
    assert choice["blend"]["space"] == {"1": "probability", "2": "logit"} and choice["blend"]["weights"] == {"1": 0.5, "2": 0.5}
    assert bpg.per_view_blend({1: 0.7, 2: 0.5, 4: 0.3, 8: 0.1}, {1: "probability", 2: "logit", 4: "logit", 8: "probability"}) == (
        (0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1),
        (0.0, 0.5, 0.4, 0.3, 0.3, 0.3, 0.3, 0.0),
    )
    cfg = bpg.chosen_config(LSMConfig(**SMALL, hull_input=True, prior_input=True), choice)
    assert cfg.prior_blend == (0.5, 0.0) and cfg.prior_blend_logit == (0.0, 0.5)
    old = [{"views": {v: {k: x for k, x in r["views"][v].items() if k != "blend_logit"} for v in (1, 2)}} for r in records]
    assert bpg.choose(old, [1, 2])["blend"]["space"] == {"1": "probability", "2": "probability"}  # older records: probabilities only


def test_bench_prior_gate_pools_several_select_sets_with_a_cap_each(load_script):
    bpg = load_script("bench_prior_gate")
    assert bpg.select_sets(["data/mix:val", "data/val_clusters"], [3, 16]) == [("data/mix", "val", 3), ("data/val_clusters", "val", 16)]
    assert bpg.select_sets(["a:train", "b"], [6]) == [("a", "train", 6), ("b", "val", 6)]
    with pytest.raises(SystemExit, match="one per --select set"):
        bpg.select_sets(["a", "b", "c"], [1, 2])
