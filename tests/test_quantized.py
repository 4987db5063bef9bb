"""The int8 image encoder (p2v.models.quantized): same features up to quantization, chosen per CPU kind, stored scales."""

from __future__ import annotations

import contextlib
import copy
import json
import shutil
from pathlib import Path

import pytest
import torch

from p2v.cpu import int8_available, use_int8
from p2v.models import build_model
from p2v.models import quantized as Q
from p2v.models.encoder import Encoder

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not int8_available(), reason="no quantized CPU kernels in this PyTorch")


@pytest.fixture(scope="module")
def images():
    return Q.example_images(4)


@pytest.fixture(scope="module")
def bundled():
    from p2v.checkpoint import load_checkpoint, resolve_model

    return load_checkpoint(resolve_model(None, "uncalibrated"))[0]


@pytest.mark.parametrize("variant", ["F", "A"])
def test_quantizable_form_computes_what_the_encoder_does(variant):
    """BatchNorm folded, ReLUs fused, residual additions as FloatFunctional: the float form is the encoder (ResNet-18 and -50 blocks)."""
    torch.manual_seed(0)
    enc = build_model(variant, 32).encoder.eval()
    for m in enc.modules():  # non-trivial statistics, so that folding has work to do
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    x = torch.randn(2, 3, 96, 96)
    with torch.no_grad():
        torch.testing.assert_close(Q.quantizable(enc)(x), enc(x), atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="eval mode"):
        Q.quantizable(copy.deepcopy(enc).train())


def test_int8_encoder_is_close_and_rebuilds_exactly_from_its_scales(bundled, images):
    enc = bundled.encoder
    scales = Q.calibrate(enc, images)
    assert all(s[0] > 0 and 0 <= s[1] <= 127 for s in scales.values())
    with torch.no_grad():
        ref = enc(images)
        a = Q.int8_encoder(enc, scales)(images)
        b = Q.int8_encoder(enc, json.loads(json.dumps(scales)))(images)  # stored as JSON and read back
    assert a.shape == ref.shape and a.dtype == torch.float32 and a.is_contiguous()
    assert float((a - ref).norm() / ref.norm()) < 0.05
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="do not fit"):
        Q.int8_encoder(enc, {k: v for k, v in list(scales.items())[1:]})


def test_bundled_checkpoint_carries_its_scales_and_the_fast_path_uses_them(bundled, monkeypatch):
    """The bundled Pix2Vox++/F stores its int8 ranges; with int8 forced the reconstruction stays within
    quantization noise of fp32 (same occupancy at 0.3 for almost every voxel)."""
    from p2v.models.inference import inference_model

    assert isinstance(bundled.encoder, Encoder) and len(bundled.encoder.int8_scales) == 18
    monkeypatch.setenv("P2V_PRECISION", "int8")
    fast = inference_model(bundled, "cpu")
    assert isinstance(fast.encoder, Q.Int8Encoder) and fast.p2v_inference["int8_encoder"] and fast.p2v_inference["int8_decoder_gemm"]
    monkeypatch.setenv("P2V_PRECISION", "fp32")
    exact = inference_model(bundled, "cpu")
    assert isinstance(exact.encoder, Encoder)
    x = Q.example_images(2).reshape(3, 2, 3, 224, 224)  # three objects, two views each
    with torch.inference_mode():
        p, q = fast(x).volume, exact(x).volume
    assert float((p - q).abs().max()) < 0.15
    assert float(((p >= 0.3) == (q >= 0.3)).float().mean()) > 0.995


def test_int8_fusion_scores_as_the_float_one_and_the_fast_path_uses_its_stored_ranges(bundled, monkeypatch):
    """The bundled Pix2Vox++/F stores its fusion's int8 ranges (scripts/calibrate_int8.py); the int8
    scoring network is within 5 % of the float one on the example's contexts, leaves the global
    quantized engine as it was, and the fast path uses it where int8 is chosen (AVX2), not with fp32."""
    from p2v.models.inference import FastMultiScaleContextFusion, inference_model

    ranges = bundled.fusion.int8_ranges
    assert len(ranges["inputs"]) == len(ranges["outputs"]) == 5
    monkeypatch.setenv("P2V_PRECISION", "fp32")
    exact = inference_model(bundled, "cpu")
    assert isinstance(exact.fusion, FastMultiScaleContextFusion) and exact.fusion.int8 is None
    x = Q.example_images(2).reshape(3, 2, 3, 224, 224)  # three objects, two views each
    with torch.inference_mode():
        _, context = exact.encode_decode(x.flatten(0, 1))
        engine = torch.backends.quantized.engine
        score8 = Q.Int8FusionScore(exact.fusion, ranges)
        assert torch.backends.quantized.engine == engine
        ref, out = exact.fusion.score(context), score8(context)
        # the share riding along with zero weights: the same bits as the pipeline on the cut-down convolutions
        plain = [Q._onednn_conv3d(w, b, Q._affine(*o)) for (w, b), o in zip(Q._fusion_convs(exact.fusion), ranges["outputs"])]
        same = Q._fusion_pipeline(score8.shape, context, lambda k, x: plain[k](Q._quantize_cl(x, score8.inputs[k])).dequantize())[0]
    assert out.shape == ref.shape and float((out - ref).norm() / ref.norm()) < 0.05
    assert torch.equal(out, same)
    with pytest.raises(ValueError, match="do not fit"):
        Q.Int8FusionScore(exact.fusion, {"inputs": ranges["inputs"][1:], "outputs": ranges["outputs"]})
    monkeypatch.setenv("P2V_PRECISION", "int8")
    fast = inference_model(bundled, "cpu")
    assert fast.p2v_inference["int8_fusion"] and isinstance(fast.fusion.int8, Q.Int8FusionScore)
    with torch.inference_mode():
        p, q = fast(x).volume, exact(x).volume
    assert float(((p >= 0.3) == (q >= 0.3)).float().mean()) > 0.995


def test_int8_is_chosen_per_cpu_kind_and_by_precision(monkeypatch):
    monkeypatch.delenv("P2V_PRECISION", raising=False)
    monkeypatch.setenv("P2V_CPU_KIND", "avx2")
    assert use_int8("cpu") and not use_int8("cpu", "fp32") and not use_int8("cpu", False)
    monkeypatch.setenv("P2V_CPU_KIND", "amx")
    assert not use_int8("cpu") and use_int8("cpu", "int8")
    assert not use_int8("cuda", "int8")
    monkeypatch.setenv("P2V_PRECISION", "int8")
    assert use_int8("cpu")


def test_amx_runs_pix2vox_32_in_int8_and_the_rest_in_bf16(monkeypatch):
    """Where bf16 is the row's choice (AMX), Pix2Vox++ 32³ with stored ranges takes its int8 forms (float32
    around them: no bf16 autocast), a 64³ one and the calibrated route keep bf16; forcing a precision
    overrides it; a row without the resolutions (AVX-512-BF16, unmeasured) keeps bf16."""
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.cpu import int8_over_bf16
    from p2v.models.inference import inference_autocast, inference_model, prefers_int8

    monkeypatch.delenv("P2V_PRECISION", raising=False)
    monkeypatch.setenv("P2V_CPU_KIND", "amx")
    bundled = load_checkpoint(resolve_model(None, "uncalibrated"))[0]
    assert int8_over_bf16("cpu", 32) and not int8_over_bf16("cpu", 64) and not int8_over_bf16("cpu", 32, "bf16")
    assert prefers_int8(bundled) and not prefers_int8(bundled, "cpu", "bf16") and not prefers_int8(bundled, "cuda")
    fast = inference_model(bundled, "cpu")
    assert fast.p2v_inference["int8_encoder"] and fast.p2v_inference["int8_fusion"] and not fast.p2v_inference["bf16"]
    assert isinstance(inference_autocast(fast), contextlib.nullcontext)
    half = inference_model(bundled, "cpu", bf16="bf16")
    assert half.p2v_inference["bf16"] and not half.p2v_inference.get("int8_encoder")
    big = build_model("F", 64)
    big.encoder.int8_scales = bundled.encoder.int8_scales
    assert not prefers_int8(big) and inference_model(big, "cpu").p2v_inference["bf16"]
    calibrated = load_checkpoint(resolve_model(None, "calibrated"))[0]
    assert not prefers_int8(calibrated) and inference_model(calibrated, "cpu").p2v_inference["bf16"]
    monkeypatch.setenv("P2V_CPU_KIND", "avx512_bf16")
    assert not prefers_int8(bundled) and inference_model(bundled, "cpu").p2v_inference["bf16"]


def test_lsm_resnet_stem_has_an_int8_form_and_the_unet_none(monkeypatch):
    """The calibrated route's ResNet stem (RGB + silhouette in): its quantizable form is the stem before the
    upsampling, its int8 form close to it; LSM's U-Net encoder has none and stays float."""
    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v.models.inference import has_int8_form, inference_model

    torch.manual_seed(0)
    cfg = dict(feature_channels=8, grid_channels=8, unet3d_channels=(8, 16), image_size=64, silhouette_input=True)
    net = LSMFusionNet(LSMConfig(encoder="resnet", **cfg)).eval()
    assert has_int8_form(net) and Q.input_channels(net.encoder) == 4
    x = torch.cat([torch.randn(3, 3, 64, 64), torch.sign(torch.randn(3, 1, 64, 64))], dim=1)
    with torch.no_grad():
        ref = net.encoder(x)
        torch.testing.assert_close(torch.nn.functional.interpolate(Q.quantizable(net.encoder)(x), size=(32, 32), mode="bilinear"), ref, atol=1e-4, rtol=1e-4)
        q = Q.int8_encoder(net.encoder, images=x)(x)
    assert q.shape == ref.shape == (3, 8, 32, 32) and float((q - ref).norm() / ref.norm()) < 0.1
    monkeypatch.setenv("P2V_PRECISION", "int8")
    assert inference_model(net, "cpu").p2v_inference.get("int8_encoder")
    unet = LSMFusionNet(LSMConfig(encoder="unet", **cfg)).eval()
    assert not has_int8_form(unet) and not inference_model(unet, "cpu").p2v_inference.get("int8_encoder")
    with pytest.raises(TypeError, match="no int8 form"):
        Q.quantizable(unet.encoder)


def test_bundled_calibrated_checkpoint_carries_its_scales_and_stays_within_noise(monkeypatch):
    """The bundled LSM-Ctx-Fusion stores its stem's int8 ranges; the int8 fast path reconstructs the
    example object (8 views, its cameras and masks) as the fp32 one does, up to quantization noise."""
    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.models.inference import inference_model

    net = load_checkpoint(resolve_model(None, "calibrated"))[0]
    assert len(net.encoder.int8_scales) == 9
    monkeypatch.delenv("P2V_PRECISION", raising=False)
    monkeypatch.setenv("P2V_CPU_KIND", "avx2")
    fast = inference_model(net, "cpu")
    assert isinstance(fast.encoder, Q.Int8Encoder)
    exact = inference_model(net, "cpu", bf16="fp32")
    b = collate([R2N2Dataset(Q.CALIBRATION_ROOT, split="test", n_views=8, preprocess=Preprocess(train=False), random_views=False)[0]])
    args = [b[k] for k in ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")]
    assert fast.p2v_inference["int8_conv3d"] and fast.p2v_inference["int8_fusion"]
    assert sum(isinstance(m, Q.Int8Conv3d) for m in fast.modules()) == len(net.int8_conv3d_ranges) == 12
    assert not any(isinstance(m, Q.Int8Conv3d) for m in exact.modules()) and exact.fusion.int8 is None
    with torch.inference_mode():
        p, q = (m(*args, masks=b["masks"]).volume for m in (fast, exact))
    assert float(((p >= 0.3) == (q >= 0.3)).float().mean()) > 0.99


def test_int8_conv3d_computes_the_float_convolution_up_to_quantization():
    """A 3³ convolution (stride 1 and 2) in oneDNN's int8: within 3 % of the float one over the measured
    ranges, channels-last float out; ranges are the inputs' and raw outputs' extremes; a name the
    model lacks is refused."""
    from p2v.models.inference import MkldnnConv3d

    torch.manual_seed(0)
    for stride in (1, 2):
        conv = MkldnnConv3d(12, 16, 3, stride=stride, padding=1).eval()
        x = torch.randn(2, 12, 16, 16, 16).contiguous(memory_format=torch.channels_last_3d)
        model = torch.nn.Sequential(torch.nn.Sequential(conv))
        ranges = Q.conv3d_ranges(model, ["0.0"], lambda model=model, x=x: model(x))
        with torch.no_grad():
            ref = conv(x)
        assert ranges["0.0"] == [[float(x.min()), float(x.max())], [float(ref.min()), float(ref.max())]]
        engine = torch.backends.quantized.engine
        q = Q.Int8Conv3d(conv, *ranges["0.0"])
        assert torch.backends.quantized.engine == engine
        with torch.inference_mode():
            out = q(x)
        assert out.shape == ref.shape and out.dtype == torch.float32
        # 7-bit input codes: 2.3 % here; 8-bit ones saturate AVX2's int16 pair sums (8.9 %)
        assert float((out - ref).norm() / ref.norm()) < 0.03
    with pytest.raises(ValueError, match="never ran"):
        Q.conv3d_ranges(model, ["0.0"], lambda: None)
    with pytest.raises(ValueError, match="lacks"):
        Q.use_int8_conv3d(model, {"unet3d.down.9.0.0": [[0.0, 1.0], [0.0, 1.0]]})


def test_calibrate_script_writes_the_scales_into_the_checkpoint(tmp_path, capsys, load_script):
    stem = tmp_path / "pix2voxpp-F-32"
    for suffix in (".json", ".safetensors"):
        shutil.copy(ROOT / "p2v" / "weights" / f"pix2voxpp-F-32{suffix}", stem.with_suffix(suffix))
    meta = json.loads(stem.with_suffix(".json").read_text())
    del meta["int8_encoder"]
    stem.with_suffix(".json").write_text(json.dumps(meta))
    script = load_script("calibrate_int8")
    assert script.main(["--checkpoint", str(stem), "--views", "2"]) == 0
    stored = json.loads(stem.with_suffix(".json").read_text())["int8_encoder"]
    assert len(stored["scales"]) == 18 and stored["relative_error"] < 0.05 and "6 views" in stored["calibration"]
    decoder = json.loads(stem.with_suffix(".json").read_text())["int8_decoder"]
    assert len(decoder["ranges"]) == 3 and decoder["relative_error"] < 0.05
    fusion = json.loads(stem.with_suffix(".json").read_text())["int8_fusion"]
    assert len(fusion["ranges"]["inputs"]) == len(fusion["ranges"]["outputs"]) == 5 and fusion["relative_error"] < 0.05
    assert script.main(["--checkpoint", str(tmp_path / "missing")]) == 2
    lsm = tmp_path / "lsm-ctx-fusion-32"
    for suffix in (".json", ".safetensors"):
        shutil.copy(ROOT / "p2v" / "weights" / f"lsm-ctx-fusion-32{suffix}", lsm.with_suffix(suffix))
    assert script.main(["--checkpoint", str(lsm), "--route", "calibrated", "--views", "2"]) == 0
    stored = json.loads(lsm.with_suffix(".json").read_text())
    assert len(stored["int8_encoder"]["scales"]) == 9 and stored["int8_encoder"]["relative_error"] < 0.08
    # the 3-D convolutions and the fusion, measured on the example objects at 1 and 2 views with their cameras
    assert len(stored["int8_conv3d"]["ranges"]) == 12 and stored["int8_conv3d"]["agreement"] > 0.99
    assert "1/2 views" in stored["int8_conv3d"]["calibration"] and len(stored["int8_fusion"]["ranges"]["inputs"]) == 5
    err = capsys.readouterr().err
    assert err.startswith("error:") and "Traceback" not in err


def test_int8_transposed_convolution_is_the_subpixel_convolution(bundled, monkeypatch):
    """Kernel 4, stride 2, padding 1 as one 2³ convolution to every output parity and an interleave:
    the same values in float; in int8 within 3 % (the ReLU after it fused into the output range);
    the bundled Pix2Vox++/F stores its decoder's ranges and the int8 fast path uses them."""
    from p2v.models.inference import inference_model

    torch.manual_seed(0)
    for cin, cout, n in ((16, 8, 6), (32, 4, 3)):
        conv = torch.nn.ConvTranspose3d(cin, cout, 4, stride=2, padding=1).eval()
        x = torch.relu(torch.randn(2, cin, n, n, n))
        with torch.no_grad():
            ref = conv(x)
            w, b = Q.subpixel_weights(conv)
            y = torch.nn.functional.conv3d(x, w, b, padding=1)
            torch.testing.assert_close(Q.interleave_parities(y, cout), ref, atol=1e-5, rtol=1e-5)
        q = Q.Int8ConvTranspose3d(conv, [0.0, float(x.max())], [float(ref.min()), float(ref.max())], relu=True)
        with torch.inference_mode():
            out = q(x)
        assert out.shape == ref.shape and out.is_contiguous(memory_format=torch.channels_last_3d)
        assert float(out.min()) >= 0.0 and float((out - ref.relu()).norm() / ref.relu().norm()) < 0.03
    with pytest.raises(ValueError, match="kernel 4"):
        Q.Int8ConvTranspose3d(torch.nn.ConvTranspose3d(4, 4, 2, stride=2), [0.0, 1.0], [0.0, 1.0])
    assert len(bundled.int8_decoder_ranges) == 3
    monkeypatch.setenv("P2V_PRECISION", "int8")
    fast = inference_model(bundled, "cpu")
    assert fast.p2v_inference["int8_decoder"] and sum(isinstance(m, Q.Int8ConvTranspose3d) for m in fast.modules()) == 3
    monkeypatch.setenv("P2V_PRECISION", "fp32")
    exact = inference_model(bundled, "cpu")
    assert not any(isinstance(m, Q.Int8ConvTranspose3d) for m in exact.modules())
    x = Q.example_images(2).reshape(3, 2, 3, 224, 224)
    with torch.inference_mode():
        p, r = fast(x).volume, exact(x).volume
    assert float(((p >= 0.3) == (r >= 0.3)).float().mean()) > 0.995
