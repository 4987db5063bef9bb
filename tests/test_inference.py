"""The inference fast path (p2v.models.inference): same results as the plain model, original untouched."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from p2v.models import MultiScaleContextFusion, build_model
from p2v.models.inference import (
    FastMultiScaleContextFusion,
    GemmConvTranspose3d,
    fold_batchnorm,
    inference_autocast,
    inference_model,
    is_prepared,
    pool_before_relu,
    prepare_for_inference,
    to_channels_last,
    use_fast_fusion,
)


def _randomise_batchnorm(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial running statistics and affine parameters, so that folding has work to do."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) * 0.5 + 0.75)
            m.weight.data.copy_(torch.rand(n, generator=g) * 0.5 + 0.75)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)
    return model


def _norms(model: nn.Module) -> int:
    return sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())


@pytest.fixture(scope="module")
def f32_model():
    torch.manual_seed(0)
    return _randomise_batchnorm(build_model("F", 32)).eval()


def test_fold_batchnorm_keeps_the_output_and_removes_every_norm(f32_model):
    x = torch.randn(1, 2, 3, 224, 224)
    with torch.inference_mode():
        ref = f32_model(x).volume
        folded = copy.deepcopy(f32_model)
        n = fold_batchnorm(folded)
        out = folded(x).volume
    assert n == _norms(f32_model) and _norms(folded) == 0
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())
    with pytest.raises(RuntimeError, match="eval mode"):
        fold_batchnorm(copy.deepcopy(f32_model).train())


def test_pool_before_relu_is_exact_and_finds_the_encoder_pools(f32_model):
    x = torch.randn(2, 3, 224, 224)
    swapped = copy.deepcopy(f32_model)
    # the ResNet stem (relu, maxpool) and the encoder's two pooled conv blocks
    assert pool_before_relu(swapped) == 3
    with torch.inference_mode():
        assert torch.equal(swapped.encoder(x), f32_model.encoder(x))
    stem = list(swapped.encoder.backbone.children())
    assert isinstance(stem[2], nn.MaxPool2d) and isinstance(stem[3], nn.ReLU)


@pytest.mark.parametrize("size", [2, 3])  # 2³: the matrix product; 3³ > max_voxels: the convolution fallback
def test_gemm_conv_transpose_equals_the_convolution(size):
    torch.manual_seed(1)
    conv = nn.ConvTranspose3d(16, 8, kernel_size=4, stride=2, padding=1, bias=True).eval()
    gemm = GemmConvTranspose3d(conv)
    x = torch.randn(3, 16, size, size, size)
    with torch.inference_mode():
        ref, out = conv(x), gemm(x)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())
    assert torch.equal(gemm.weight, conv.weight.detach())


@pytest.mark.parametrize("channels_last", [False, True])
def test_shuffle_conv_transpose_equals_the_convolution(channels_last):
    """The 3-D U-Net's 2³ stride-2 upsampling as a 1³ convolution and a shuffle: same values, channels-last out."""
    from p2v.models.inference import ShuffleConvTranspose3d, use_mkldnn_conv3d

    torch.manual_seed(3)
    conv = nn.ConvTranspose3d(12, 5, kernel_size=2, stride=2, bias=True).eval()
    x = torch.randn(2, 12, 4, 6, 5)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    holder = nn.Sequential(conv, nn.ConvTranspose3d(5, 3, kernel_size=4, stride=2, padding=1))
    with torch.inference_mode():
        ref = conv(x)
        assert use_mkldnn_conv3d(holder) == 1
        out = holder[0](x)
    assert isinstance(holder[0], ShuffleConvTranspose3d) and type(holder[1]) is nn.ConvTranspose3d  # overlapping kernels stay
    assert out.shape == ref.shape and out.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())


def test_gemm_conv_transpose_in_int8_is_close():
    """to_int8: the product with per-column int8 weights stays within quantization noise of float32."""
    torch.manual_seed(1)
    conv = nn.ConvTranspose3d(64, 32, kernel_size=4, stride=2, padding=1, bias=True).eval()
    gemm = GemmConvTranspose3d(conv)
    x = torch.randn(3, 64, 2, 2, 2).relu()
    with torch.inference_mode():
        ref = gemm(x)
        gemm.to_int8()
        out = gemm(x)
    assert out.shape == ref.shape and not torch.equal(out, ref)
    rel = float((out - ref).abs().mean() / ref.abs().mean())
    assert rel < 0.02, rel


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("block", [1, 8])  # 1: the share rides along (AVX-512); 8: outputs padded to 16 (AVX2)
@pytest.mark.parametrize("views", [1, 3])
def test_fast_fusion_equals_the_multi_scale_context_fusion(views, block, channels_last):
    torch.manual_seed(2)
    fusion = _randomise_batchnorm(MultiScaleContextFusion(9, 9, clamp=True)).eval()
    fold_batchnorm(fusion)
    holder = nn.Sequential(fusion)
    assert use_fast_fusion(holder, block) == 1
    fast = holder[0]
    assert isinstance(fast, FastMultiScaleContextFusion)
    assert all(c.out_channels % block == 0 for c in [fast.first, *fast.merged])
    context, values = torch.randn(2 * views, 9, 8, 8, 8), torch.rand(2 * views, 1, 8, 8, 8)
    if channels_last:
        to_channels_last(fast)
        context = context.contiguous(memory_format=torch.channels_last_3d)
    with torch.inference_mode():
        ref_v, ref_w = fusion(context, values, views)
        out_v, out_w = fast(context, values, views)
    assert torch.allclose(out_v, ref_v, atol=1e-5)
    assert torch.allclose(out_w, ref_w, atol=1e-5)
    if views > 1:
        assert float((out_w - 1 / views).abs().max()) > 0.01  # the scores do differ between views


def test_decoder_context_is_channels_last_and_the_same(f32_model):
    """The prepared decoder hands the fusion a channels-last context (its convolutions' layout),
    with the values of the plain decoder's."""
    feats = torch.randn(2, 64, 7, 7)
    fast = prepare_for_inference(copy.deepcopy(f32_model), bf16=False)
    with torch.inference_mode():
        ref_c, ref_ctx = f32_model.decoder(feats)
        c, ctx = fast.decoder(feats)
    assert ctx.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.allclose(ctx, ref_ctx, atol=1e-5) and torch.allclose(c, ref_c, atol=1e-5)


def test_prepared_model_matches_fp32_and_bf16_stays_close(f32_model):
    x = torch.randn(1, 2, 3, 224, 224)  # two views: the fusion runs; bf16 is emulated (slow) on AVX2 CPUs
    with torch.inference_mode():
        ref = f32_model(x).volume
        fp32 = prepare_for_inference(copy.deepcopy(f32_model), bf16=False)
        out = fp32(x).volume
        bf16 = prepare_for_inference(copy.deepcopy(f32_model), bf16=True)
        with inference_autocast(bf16):
            low = bf16(x).volume.float()
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())
    assert float((low - ref).abs().max()) < 0.05
    agree = ((low >= 0.3) == (ref >= 0.3)).float().mean()
    assert agree > 0.99


def test_inference_model_copies_and_leaves_the_original_trainable(f32_model):
    original = copy.deepcopy(f32_model).train()
    before = {k: v.clone() for k, v in original.state_dict().items()}
    fast = inference_model(original, "cpu", bf16=False)
    assert fast is not original and is_prepared(fast) and not is_prepared(original)
    assert original.training and all(p.requires_grad for p in original.parameters())
    assert _norms(original) == _norms(f32_model) and _norms(fast) == 0
    after = original.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert inference_model(fast, "cpu") is fast  # already prepared: used as it is
    assert isinstance(inference_autocast(fast), type(inference_autocast(nn.Linear(1, 1))))  # fp32: a no-op context


def test_reconstruct_fast_path_matches_the_plain_model(f32_model):
    from p2v.reconstruct import reconstruct_uncalibrated

    images = torch.randn(4, 3, 224, 224)
    fast = reconstruct_uncalibrated(f32_model, images, chunk=3, bf16=False).probabilities
    plain = reconstruct_uncalibrated(f32_model, images, chunk=4, bf16=False, fast=False).probabilities
    assert np.abs(fast - plain).max() < 1e-5


def test_lsm_prepared_matches_fp32():
    from calib.cameras import r2n2_cameras
    from lsm_fusion import LSMConfig, LSMFusionNet

    torch.manual_seed(3)
    model = _randomise_batchnorm(LSMFusionNet(LSMConfig(encoder="resnet", fusion="mctx", grid_channels=8, unet3d_channels=(8, 16, 32)))).eval()
    meta = np.array([[90.0 * i, 27, 0, 0.8, 25] for i in range(3)])
    c = r2n2_cameras(meta, 224)
    args = (torch.randn(1, 3, 3, 224, 224), c.K[None].float(), c.R[None].float(), c.t[None].float(), c.size[None].float(), torch.full((1, 3), -0.5), torch.ones(1))
    with torch.inference_mode():
        ref = model(*args).volume
        out = prepare_for_inference(copy.deepcopy(model), bf16=False)(*args).volume
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())


def test_cpu_table_puts_bf16_only_where_it_pays(monkeypatch, capsys):
    """Every CPU kind has a row; bf16 only on the kinds with native bf16; "fp32" and "bf16"
    override the table, and bf16 forced where it was measured slower says so (one line, once)."""
    from p2v import cpu

    monkeypatch.delenv("P2V_PRECISION", raising=False)
    cpu.set_precision(None)
    assert set(cpu.CHOICES) == set(cpu.KINDS)
    for kind in cpu.KINDS:
        monkeypatch.setenv("P2V_CPU_KIND", kind)
        row = cpu.choices("cpu")
        assert row.kind == kind
        native = kind in ("amx", "avx512_bf16")
        assert cpu.use_bf16("cpu") is native and cpu.use_bf16("cpu", training=True) is native
        assert cpu.use_bf16("cpu", "fp32") is False and cpu.use_bf16("cpu", False) is False
        assert (row.fusion_channel_block == 8) is (kind == "avx2")
    monkeypatch.setenv("P2V_CPU_KIND", "avx2")
    cpu._warned.clear()
    capsys.readouterr()
    assert cpu.use_bf16("cpu", "bf16") and cpu.use_bf16("cpu", "bf16")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "17x slower" in err
    monkeypatch.setenv("P2V_PRECISION", "bf16")
    assert cpu.use_bf16("cpu") and cpu.requested_precision() == "bf16"
    cpu.set_precision("fp32")  # the command-line flag wins over the environment
    try:
        assert not cpu.use_bf16("cpu")
    finally:
        cpu.set_precision(None)
    monkeypatch.setenv("P2V_CPU_KIND", "pentium")
    from p2v.errors import P2VError

    with pytest.raises(P2VError, match="not a CPU kind"):
        cpu.choices("cpu")


def test_onednn_isa_cap_lowers_the_kind(monkeypatch):
    from p2v import cpu

    monkeypatch.delenv("P2V_CPU_KIND", raising=False)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    cpu.detected_kind.cache_clear()
    try:
        assert cpu.cpu_kind() in ("avx2", "default")
    finally:
        monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
        cpu.detected_kind.cache_clear()
    info = cpu.describe("cpu")
    assert info["cpu_model"] and info["cpu_kind"] in cpu.KINDS and info["choices"]["kind"] == info["cpu_kind"]


@pytest.mark.parametrize("kind", ["avx2", "amx"])
def test_inference_model_applies_the_cpu_row(f32_model, monkeypatch, kind):
    """inference_model builds what the CPU kind's row says: the padded fusion and fp32 on AVX2,
    the unpadded fusion and bf16 weights on AMX (built only, not run: bf16 is slow on AVX2)."""
    monkeypatch.delenv("P2V_PRECISION", raising=False)
    monkeypatch.setenv("P2V_CPU_KIND", kind)
    from p2v.cpu import int8_available
    from p2v.models.quantized import Int8Encoder

    fast = inference_model(f32_model, "cpu")
    assert fast.fusion.channel_block == (8 if kind == "avx2" else 1)
    assert fast.p2v_inference["bf16"] is (kind == "amx")
    assert not isinstance(fast.encoder, Int8Encoder)  # no stored int8 ranges: the fp32 encoder
    assert fast.encoder.layer1[0].weight.is_contiguous(memory_format=torch.channels_last)
    int8 = kind == "avx2" and int8_available()  # AVX2: the int8 encoder (p2v.models.quantized) where ranges are stored
    if int8:
        from p2v.models.quantized import calibrate, example_images

        f32_model.encoder.int8_scales = calibrate(f32_model.encoder, example_images(1))
        try:
            fast = inference_model(f32_model, "cpu")
        finally:
            del f32_model.encoder.int8_scales
    assert isinstance(fast.encoder, Int8Encoder) is int8
    if kind == "avx2":
        x = torch.randn(1, 2, 3, 224, 224)
        with torch.inference_mode():
            out, ref = fast(x).volume, f32_model(x).volume
        assert float((out - ref).abs().max()) < (0.15 if int8 else 1e-5)
        exact = inference_model(f32_model, "cpu", "fp32")  # --precision fp32: the float encoder, exact
        with torch.inference_mode():
            assert torch.allclose(exact(x).volume, ref, atol=1e-5)
