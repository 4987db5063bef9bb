"""The Pix2Vox++ networks (p2v.models) against the paper's architecture and numbers."""

from pathlib import Path

import pytest
import torch
import torchvision

from p2v.errors import P2VError
from p2v.models import (
    AverageFusion,
    ContextFusion,
    ModelConfig,
    MultiScaleContextFusion,
    Refiner,
    build_model,
    count_parameters,
    load_backbone_weights,
    make_fusion,
)
from p2v.models.decoder import Sigmoid32


def _images(b: int, v: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, v, 3, 224, 224, generator=g) * 2 - 1  # normalised to [-1, 1] like the data


@pytest.fixture(scope="module")
def model_a32():
    torch.manual_seed(0)
    return build_model("A", 32).eval()


# ---------------------------------------------------------------- parameter counts (paper tables)


@pytest.mark.parametrize(
    ("variant", "resolution", "paper_millions", "tolerance"),
    [("F", 32, 4.83, 0.01), ("A", 32, 96.31, 0.01), ("A", 128, 96.57, 0.01), ("F", 128, 5.02, 0.015)],
)
def test_parameter_counts_match_paper(variant, resolution, paper_millions, tolerance):
    """#Params of the paper's Tables (32³: 4.83 M / 96.31 M; 128³: 5.02 M / 96.57 M).

    F at 128³: the text (ResNet-18 through layer2, three conv blocks, decoder 128, 64, 32, 32,
    32, 8, 1 from a 392×2³ grid, mctx fusion, no refiner) gives 4,966,399 parameters, 1.07 %
    under the table's 5.02 M (FACTS §4); we follow the text, hence the 1.5 % tolerance there.
    The other three agree within 0.05 %.
    """
    model = build_model(variant, resolution)
    n = count_parameters(model)
    assert n == model.parameter_counts()["total"]
    assert abs(n / 1e6 - paper_millions) / paper_millions < tolerance


def test_exact_parameter_counts_of_the_text():
    """The counts the paper's text implies, exactly (guards against silent architecture drift)."""
    expected = {("F", 32): 4_835_199, ("F", 64): 4_859_807, ("F", 128): 4_966_399}
    for (variant, resolution), n in expected.items():
        counts = build_model(variant, resolution).parameter_counts()
        assert counts["total"] == n
        assert counts["encoder"] == 941_888 and counts["fusion"] == 9_831 and counts["refiner"] == 0


def test_variant_a_parts(model_a32):
    counts = model_a32.parameter_counts()
    assert counts == {
        "encoder": 5_576_768,
        "decoder": 55_854_424,
        "fusion": 9_831,
        "refiner": 34_880_352,
        "total": 96_321_375,
    }
    # The refiner's two FC layers, 8192 -> 2048 -> 8192, dominate it.
    assert count_parameters(model_a32.refiner.fc) == 8192 * 2048 + 2048 + 2048 * 8192 + 8192


# ---------------------------------------------------------------- configuration


def test_config_defaults_and_round_trip():
    f = ModelConfig("F")
    a = ModelConfig("A", 128)
    assert (f.refiner, f.backbone) == (False, "resnet18")
    assert (a.refiner, a.backbone) == (True, "resnet50")
    assert ModelConfig.from_dict(a.to_dict()) == a
    assert ModelConfig.from_dict(ModelConfig("F", 64, "ctx", refiner=True).to_dict()).refiner is True
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({**f.to_dict(), "depth": 3})
    for bad in ({"variant": "B"}, {"resolution": 48}, {"fusion": "gru"}, {"backbone": "vgg16"}, {"image_size": 128}):
        with pytest.raises(ValueError):
            ModelConfig(**bad)
    assert build_model("F", 32, refiner=True).refiner is not None
    assert build_model("A", 32, refiner=False).refiner is None


# ---------------------------------------------------------------- shapes


@torch.no_grad()
@pytest.mark.parametrize("resolution", [32, 64, 128])
def test_output_shapes_f(resolution):
    model = build_model("F", resolution).eval()
    views = 2 if resolution < 128 else 1
    out = model(_images(1, views))
    r = resolution
    assert out.volume.shape == (1, r, r, r) and out.fused.shape == (1, r, r, r)
    assert out.coarse.shape == (1, views, r, r, r) and out.weights.shape == (1, views, r, r, r)
    assert 0.0 <= out.volume.min() and out.volume.max() <= 1.0


@torch.no_grad()
def test_output_shapes_a(model_a32):
    out = model_a32(_images(1, 2))
    assert out.volume.shape == (1, 32, 32, 32) and out.coarse.shape == (1, 2, 32, 32, 32)
    # The refiner is used: the final volume differs from the fused one.
    assert not torch.equal(out.volume, out.fused)


@torch.no_grad()
def test_encoder_and_decoder_feature_sizes(model_a32):
    f = build_model("F", 32).eval()
    x = _images(1, 1)[:, 0]
    assert f.encoder.backbone(x).shape == (1, 128, 28, 28)
    assert f.encoder(x).shape == (1, 64, 7, 7)
    assert model_a32.encoder.backbone(x).shape == (1, 512, 28, 28)
    assert model_a32.encoder(x).shape == (1, 256, 7, 7)
    assert f.decoder.grid_channels == 392 and model_a32.decoder.grid_channels == 1568
    coarse, context = f.encode_decode(x)
    # Context = last two decoder layers: 8 feature channels, then the coarse volume itself.
    assert context.shape == (1, 9, 32, 32, 32) and torch.equal(context[:, 8:], coarse)


def test_views_are_folded_into_one_batch():
    """One encoder call for all B·V views (no Python loop over views)."""
    model = build_model("F", 32).eval()
    batches = []
    model.encoder.register_forward_hook(lambda m, inp, out: batches.append(inp[0].shape[0]))
    with torch.no_grad():
        model(_images(2, 3))
    assert batches == [6]


# ---------------------------------------------------------------- fusion


@torch.no_grad()
@pytest.mark.parametrize(("fusion", "refiner"), [("mctx", True), ("ctx", False), ("avg", False)])
def test_permutation_invariance(fusion, refiner):
    torch.manual_seed(1)
    model = build_model("F", 32, fusion=fusion, refiner=refiner).eval()
    images = _images(1, 5, seed=2)
    perm = torch.tensor([3, 0, 4, 1, 2])
    out = model(images)
    out_p = model(images[:, perm])
    assert (out.volume - out_p.volume).abs().max() <= 1e-5
    assert (out.weights[:, perm] - out_p.weights).abs().max() <= 1e-5
    # Not trivially invariant: the views do differ.
    assert (out.coarse[:, 0] - out.coarse[:, 1]).abs().max() > 1e-4


@pytest.mark.parametrize("fusion", [MultiScaleContextFusion(), ContextFusion(clamp=True), AverageFusion()])
def test_fusion_weights_sum_to_one(fusion):
    """The generic interface, also on multi-channel values (feature grids, as lsm_fusion uses it)."""
    torch.manual_seed(3)
    n, v, d = 2, 4, 6
    context = torch.randn(n * v, 9, d, d, d)
    values = torch.rand(n * v, 5, d, d, d)
    for train in (True, False):
        fusion.train(train)
        fused, weights = fusion(context, values, v)
        assert fused.shape == (n, 5, d, d, d) and weights.shape == (n, v, 1, d, d, d)
        assert torch.allclose(weights.sum(dim=1), torch.ones(n, 1, d, d, d), atol=1e-6)
        assert weights.min() >= 0
        manual = (weights * values.reshape(n, v, 5, d, d, d)).sum(1)
        assert torch.allclose(fused, manual.clamp(0, 1), atol=1e-6)


def test_fusion_architecture():
    mctx = MultiScaleContextFusion()
    convs = [m for m in mctx.modules() if isinstance(m, torch.nn.Conv3d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(9, 9)] * 4 + [(36, 1)]
    assert all(c.kernel_size == (3, 3, 3) and c.padding == (1, 1, 1) for c in convs)
    assert sum(isinstance(m, torch.nn.LeakyReLU) and m.negative_slope == 0.2 for m in mctx.modules()) == 5
    ctx = ContextFusion()
    assert [(c.in_channels, c.out_channels) for c in ctx.modules() if isinstance(c, torch.nn.Conv3d)] == [
        (9, 16),
        (16, 8),
        (8, 4),
        (4, 2),
        (2, 1),
    ]
    assert count_parameters(AverageFusion()) == 0
    assert isinstance(make_fusion("mctx", 9), MultiScaleContextFusion)
    with pytest.raises(ValueError):
        make_fusion("gru", 9)


def test_context_fusion_clamps_probabilities():
    values = torch.full((2, 1, 2, 2, 2), 1.0 + 1e-3)
    fused, _ = ContextFusion(clamp=True).eval()(torch.randn(2, 9, 2, 2, 2), values, 2)
    assert fused.max() == 1.0
    fused, _ = ContextFusion(clamp=False).eval()(torch.randn(2, 9, 2, 2, 2), values, 2)
    assert fused.max() > 1.0


@torch.no_grad()
@pytest.mark.parametrize("fusion", ["mctx", "ctx", "avg"])
def test_single_view_fused_equals_coarse(fusion):
    model = build_model("F", 32, fusion=fusion).eval()
    images = _images(2, 1)
    out = model(images)
    assert torch.equal(out.fused, out.coarse[:, 0])
    assert torch.equal(out.weights, torch.ones_like(out.weights))
    model.fusion_enabled = False
    off = model(images)
    assert off.weights is None and torch.equal(off.fused, out.fused)
    # Fusion off with several views: the plain mean.
    off = model(_images(1, 3))
    assert torch.allclose(off.fused, off.coarse.mean(1), atol=1e-7)


@torch.no_grad()
def test_chunked_encode_decode_equals_one_batch():
    torch.manual_seed(4)
    model = build_model("F", 32, refiner=True).eval()
    b, v = 2, 3
    images = _images(b, v, seed=5)
    full = model(images)
    flat = images.flatten(0, 1)
    parts = [model.encode_decode(flat[i : i + 4]) for i in range(0, b * v, 4)]  # chunks straddle samples
    coarse = torch.cat([p[0] for p in parts])
    context = torch.cat([p[1] for p in parts])
    chunked = model.fuse_and_refine(coarse, context, v)
    for name in ("volume", "fused", "coarse", "weights"):
        assert torch.allclose(getattr(chunked, name), getattr(full, name), atol=1e-6), name


# ---------------------------------------------------------------- refiner


@torch.no_grad()
@pytest.mark.parametrize(("resolution", "encoder_channels"), [(32, [32, 64, 128]), (64, [16, 32, 64, 128]), (128, [8, 16, 32, 64, 128])])
def test_refiner_structure_and_residual(resolution, encoder_channels):
    refiner = Refiner(resolution).eval()
    assert [s[0].out_channels for s in refiner.encoder] == encoder_channels
    assert [s[0].out_channels for s in refiner.decoder] == [*reversed(encoder_channels[:-1]), 1]
    assert all(s[0].stride == (2, 2, 2) and s[0].padding == (1, 1, 1) for s in refiner.decoder)
    x = torch.rand(1, 1, resolution, resolution, resolution)
    y = refiner(x)
    assert y.shape == x.shape and 0 <= y.min() and y.max() <= 1
    # Output = (input + refined) / 2: with the last layer zeroed, refined = sigmoid(0) = 1/2.
    refiner.decoder[-1][0].weight.zero_()
    assert torch.allclose(refiner(x), (x + 0.5) * 0.5, atol=1e-6)


# ---------------------------------------------------------------- training signal


def test_gradients_reach_the_first_conv():
    torch.manual_seed(6)
    model = build_model("F", 32, refiner=True).train()
    target = (torch.rand(1, 32, 32, 32) > 0.7).float()
    out = model(_images(1, 2))
    loss = torch.nn.functional.binary_cross_entropy(out.volume, target)
    loss.backward()
    for p in (model.encoder.backbone.conv1.weight, model.fusion.score_layer[0].weight, model.refiner.fc[0].weight):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    # Stage 1: fusion off, its parameters get no gradient.
    model.zero_grad(set_to_none=True)
    model.fusion_enabled = False
    out = model(_images(1, 1))
    torch.nn.functional.binary_cross_entropy(out.volume, target).backward()
    assert model.fusion.score_layer[0].weight.grad is None
    assert model.encoder.backbone.conv1.weight.grad.abs().sum() > 0


@torch.no_grad()
def test_bf16_autocast_keeps_probabilities_float32():
    """Under bf16 autocast a bf16 sigmoid would round p to exactly 1 and BCE would see log(0)."""
    logits = torch.full((4,), 8.0, dtype=torch.bfloat16)
    assert torch.sigmoid(logits).max() == 1.0  # the hazard
    assert Sigmoid32()(logits).dtype == torch.float32 and Sigmoid32()(logits).max() < 1.0
    model = build_model("F", 32, refiner=True).eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):  # one view: bf16 is emulated (slow) on AVX2 CPUs
        out = model(_images(1, 1))
    assert out.volume.dtype == out.fused.dtype == out.coarse.dtype == out.weights.dtype == torch.float32


# ---------------------------------------------------------------- backbone weights


def test_backbone_weights_from_a_torchvision_file(tmp_path):
    torch.manual_seed(7)
    resnet = torchvision.models.resnet18(weights=None)
    state = {k: v + 0.01 * torch.randn_like(v) if v.is_floating_point() else v for k, v in resnet.state_dict().items()}
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}  # as torchvision's files
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    model = build_model("F", 32, backbone_weights=path)
    kept = model.encoder.backbone.state_dict()
    assert torch.equal(kept["conv1.weight"], state["conv1.weight"])
    assert torch.equal(kept["layer2.1.bn2.running_var"], state["layer2.1.bn2.running_var"])
    assert "layer3.0.conv1.weight" in state and not any(k.startswith("layer3") for k in kept)
    # The Encoder itself is accepted too (its truncated ResNet is loaded).
    other = build_model("F", 32)
    load_backbone_weights(other.encoder, path)
    assert torch.equal(other.encoder.backbone.conv1.weight, state["conv1.weight"])

    from safetensors.torch import save_file

    st_path = tmp_path / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, st_path)
    model = build_model("F", 32, backbone_weights=st_path)
    assert torch.equal(model.encoder.backbone.state_dict()["layer1.0.conv2.weight"], state["layer1.0.conv2.weight"])


def test_backbone_weights_errors(tmp_path):
    resnet_state = torchvision.models.resnet18(weights=None).state_dict()
    with pytest.raises(P2VError, match="not found"):
        build_model("F", backbone_weights=tmp_path / "missing.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(P2VError, match=r"garbage\.pth"):
        build_model("F", backbone_weights=garbage)
    # ResNet-18 weights for the ResNet-50 of /A.
    r18 = tmp_path / "r18.pth"
    torch.save(resnet_state, r18)
    with pytest.raises(P2VError, match=r"missing keys|shape"):
        build_model("A", refiner=False, backbone_weights=r18)
    # A kept key missing.
    incomplete = tmp_path / "incomplete.pth"
    torch.save({k: v for k, v in resnet_state.items() if k != "layer2.0.downsample.0.weight"}, incomplete)
    with pytest.raises(P2VError, match="missing keys"):
        build_model("F", backbone_weights=incomplete)
    # A wrong shape.
    wrong = tmp_path / "wrong.pth"
    torch.save({**resnet_state, "conv1.weight": torch.zeros(64, 3, 3, 3)}, wrong)
    with pytest.raises(P2VError, match=r"conv1\.weight"):
        build_model("F", backbone_weights=wrong)


@pytest.mark.parametrize("name", ["resnet18", "resnet50"])
def test_own_resnet_is_torchvisions(name):
    """p2v.models.resnet: torchvision's keys, shapes, module types and outputs, and its initialisation's statistics."""
    from p2v.models.resnet import resnet_layers

    tv = getattr(torchvision.models, name)(weights=None).eval()
    own = torch.nn.Sequential(resnet_layers(name)).eval()
    tv_state = {k: v for k, v in tv.state_dict().items() if not k.startswith("fc.")}
    assert {k: tuple(v.shape) for k, v in own.state_dict().items()} == {k: tuple(v.shape) for k, v in tv_state.items()}
    own_types = {k: type(m).__name__ for k, m in own.named_modules() if k}
    tv_types = {k: type(m).__name__ for k, m in tv.named_modules() if k and not k.startswith(("avgpool", "fc"))}
    assert own_types == tv_types
    for k, v in own.state_dict().items():  # Kaiming fan-out init: the same spread
        if k.endswith("conv1.weight") or k.endswith("conv2.weight"):
            assert abs(float(v.std()) / float(tv_state[k].std()) - 1) < 0.15, k
    own.load_state_dict(tv_state)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        ref = torch.nn.Sequential(*[getattr(tv, k) for k in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")])(x)
        torch.testing.assert_close(own(x), ref)
    with pytest.raises(ValueError, match="prefix"):
        resnet_layers(name, stages=("layer2",))


def test_commands_start_without_torchvision():
    """A reconstruction (both bundled networks, the self-assessment's pose search, meshes, preview)
    imports no torchvision, torch._dynamo or open3d: seconds of every command's start."""
    import subprocess
    import sys

    code = (
        "import sys, tempfile, glob; import p2v; from p2v.checkpoint import load_checkpoint, bundled_weights; "
        "load_checkpoint(bundled_weights('calibrated')); "
        "views = sorted(glob.glob('p2v/examples/sample/ShapeNetRendering/02958343/*/rendering/*.png'))[:1]; "
        "rec = p2v.reconstruct(views); rec.save(tempfile.mkdtemp()); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torchvision', 'open3d') or m.startswith('torch._dynamo')))"
    )
    repo = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True, cwd=repo)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout[-500:]
