"""Int8 image encoders (Pix2Vox++'s encoder, the calibrated route's ResNet stem), the fusions and the calibrated route's 3-D convolutions in 8-bit integers, for CPUs where int8 pays and bf16 does not.

On an AVX2 CPU without AVX-512/AMX, bf16 is emulated (6× slower than fp32 in inference) and
the fp32 fast path is bound by the encoder's FLOPs (docs/performance.md). fbgemm's int8
convolutions run there at 1.6× the speed of oneDNN's fp32 ones on the same encoder (2 cores:
15.9 → 10.0 ms per image at 1 view, 122 → 75 ms at 8), and the reconstructions do not move:
IoU@0.3 0.6441 / 0.6809 in fp32 against 0.6443 / 0.6805 in int8 at 1 / 4 views (39 objects of
the 13 categories, a data-set seed no model saw). The convolutions are now packed for oneDNN's
int8 kernels (:data:`ENGINE`; fbgemm's where a PyTorch has none), 1.4–1.8× fbgemm's per 3×3
convolution on AVX2. :data:`p2v.cpu.CHOICES` says where it is used (``int8_encoder_inference``);
``--precision fp32`` turns it off.

What is quantized: every convolution of :class:`p2v.models.encoder.Encoder` (the truncated
ResNet-18/50 and the three conv blocks), with its BatchNorm folded in and its ReLU fused:
weights per output channel (symmetric int8), activations per tensor (unsigned, 7 bits: the
range AVX2's int8 kernels accumulate without overflow), residual additions as int8
``add_relu``; max pooling works on the int8 values as they are. The input is quantized once
and the 7×7 feature map dequantized at the end, so the decoder and everything after it run as
before. The calibrated route's :class:`~lsm_fusion.unet2d.ResNetStem` (``conv1 … layer1`` and its
1×1 projection; RGB and the silhouette in) is quantized the same way, its 2× bilinear upsampling
left in float: 1.4× faster on AVX2 (2 cores: 9.0 → 6.5 ms per view at 1 view, 67 → 49 ms at 8),
IoU@0.3 within ±0.0005 of fp32 (39 objects of the categories and 15 of the held-out ones at
1 / 4 / 8 views).

Static quantization needs each activation's range. :func:`calibrate` measures them on images
(HistogramObserver: the range that minimises the quantization error, not the raw min/max)
and returns them as ``{name: [scale, zero_point]}``; a checkpoint stores them under
``"int8_encoder"`` (``scripts/calibrate_int8.py``), :func:`p2v.checkpoint.load_checkpoint`
hands them to the encoder (``Encoder.int8_scales``) and :func:`int8_encoder` builds from them
with no calibration pass. The fast path uses int8 only for a checkpoint that carries them
(a calibration pass, 0.7 s, would pay only after about a hundred views), unless int8 is forced
(``P2V_PRECISION=int8``): then a checkpoint without them is calibrated on the bundled
example's views (:func:`example_images`, two per object) when first built.

Pix2Vox++'s multi-scale context fusion has an int8 form too (:class:`Int8FusionScore`): its
scoring network's 3-D convolutions on 9-channel 32³ grids, packed for oneDNN's int8 kernels
(fbgemm's are 4× slower than oneDNN's fp32 ones there, oneDNN's int8 ones about 2× faster),
each input quantized and each output dequantized, the activations and the score shares in
float; ranges from :func:`fusion_ranges`, stored under ``"int8_fusion"`` by the same script and
used wherever the int8 encoder is (IoU@0.3 within 0.0006 of fp32 on 128 objects at 1–8 views).

The calibrated route's 3³ convolutions (its per-view block and 3-D U-Net: 16–64 channels at
32³–8³) run the same way (:class:`Int8Conv3d`, oneDNN, BatchNorm folded, inputs in 7-bit codes so
that AVX2's int16 pair sums cannot saturate), and its multi-scale context fusion as
:class:`Int8FusionScore`; ranges from :func:`calibrated_ranges` (the whole model run on the
example objects with their cameras at 1/2/4/8 views), stored under ``"int8_conv3d"`` and
``"int8_fusion"``. 49 → 40 ms at 1 view and 279 → 215 ms at 8 (2 AVX2 cores), IoU@0.3 within
0.0025 of fp32 on 168 objects (categories, held-out categories, knots) at 1/2/4/8 views.

Pix2Vox++'s decoder's transposed convolutions (kernel 4, stride 2) run as :class:`Int8ConvTranspose3d`:
the equivalent 2³ convolution to every output parity on oneDNN's int8 kernels and one strided
interleave, inputs in 7-bit codes up to their 99.99th percentile; ranges under ``"int8_decoder"``
(:func:`decoder_ranges`). 3.5 → 2.2 ms at 1 view, 29 → 17 ms at 8; IoU@0.3 within 0.0003 of fp32.

Eager-mode quantization (``torch.ao.quantization.prepare`` / ``convert``) on an explicit
quantizable copy: FX graph mode would trace the model through ``torch._dynamo``, whose import
alone costs more than a second per command.
"""

from __future__ import annotations

import contextlib
import copy
import warnings
from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.ao.nn import intrinsic as nni
from torch.ao.nn.quantized import FloatFunctional
from torch.ao.quantization import DeQuantStub, QConfig, QuantStub, convert, prepare
from torch.ao.quantization.observer import HistogramObserver, MinMaxObserver, PerChannelMinMaxObserver
from torch.nn.utils.fusion import fuse_conv_bn_eval

from p2v.models.resnet import BasicBlock, Bottleneck

# The engine the image encoders' int8 convolutions are packed for: oneDNN's int8 2-D convolutions
# run 1.4-1.8x faster than fbgemm's on AVX2 (8 x 64 -> 64 at 56², 2 threads: 6.7 against 9.7 ms;
# 8 x 128 -> 128 at 28²: 5.4 against 9.9), the whole Pix2Vox++/F 0-10 % faster (more with more
# views), the same IoU; fbgemm ("x86") where this PyTorch has no oneDNN engine.
ENGINE = "onednn"
LINEAR_ENGINE = "x86"  # fbgemm's dynamic int8 linear (GemmConvTranspose3d.to_int8), 7-bit rows


def engine_for(preferred: str) -> str:
    """``preferred`` where this PyTorch has that quantized engine, else fbgemm's ``x86``."""
    return preferred if preferred in torch.backends.quantized.supported_engines else "x86"


@contextlib.contextmanager
def quantized_engine(name: str):
    """Pack quantized weights for engine ``name`` inside the block (packed weights keep the engine
    they were packed with); the global engine is as it was afterwards."""
    before = torch.backends.quantized.engine
    torch.backends.quantized.engine = engine_for(name)
    try:
        yield
    finally:
        torch.backends.quantized.engine = before
CALIBRATION_ROOT = Path(__file__).resolve().parents[1] / "examples" / "sample"


def _weight_observer():
    return PerChannelMinMaxObserver.with_args(dtype=torch.qint8, qscheme=torch.per_channel_symmetric)


# Activations: quint8 in [0, 127] (7 bits): on CPUs without VNNI the int8 kernels (fbgemm's and oneDNN's)
# multiply u8 by s8 in int16 pairs, which 8-bit codes can saturate.
_ACTIVATION = dict(dtype=torch.quint8, quant_min=0, quant_max=127)
CALIBRATION_QCONFIG = QConfig(activation=HistogramObserver.with_args(**_ACTIVATION), weight=_weight_observer())
PLACEHOLDER_QCONFIG = QConfig(activation=MinMaxObserver.with_args(**_ACTIVATION), weight=_weight_observer())


@contextlib.contextmanager
def _quiet():
    """PyTorch warns that quantized tensors and ``torch.ao.quantization`` are deprecated (pytorch#184982,
    in favour of torchao); :func:`p2v.cpu.int8_available` falls back to fp32 where they are gone."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*quantized tensor creation functions.*")
        warnings.filterwarnings("ignore", message=".*torch.ao.quantization is deprecated.*")
        yield


def _conv(conv: nn.Conv2d, bn: nn.Module, relu: bool) -> nn.Module:
    """The convolution with ``bn`` folded in, fused with a ReLU if ``relu`` (eval mode)."""
    folded = fuse_conv_bn_eval(conv, bn) if isinstance(bn, nn.BatchNorm2d) else conv
    return nni.ConvReLU2d(folded, nn.ReLU()) if relu else folded


class _Residual(nn.Module):
    """A ResNet block as convolutions (BN folded, ReLUs fused) and a quantizable ``add_relu``."""

    def __init__(self, block: nn.Module):
        super().__init__()
        if isinstance(block, BasicBlock):
            convs = [_conv(block.conv1, block.bn1, True), _conv(block.conv2, block.bn2, False)]
        elif isinstance(block, Bottleneck):
            convs = [_conv(block.conv1, block.bn1, True), _conv(block.conv2, block.bn2, True), _conv(block.conv3, block.bn3, False)]
        else:
            raise TypeError(f"no int8 form for {type(block).__name__}")
        self.body = nn.Sequential(*convs)
        self.downsample = None if block.downsample is None else _conv(block.downsample[0], block.downsample[1], False)
        self.skip = FloatFunctional()

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        return self.skip.add_relu(self.body(x), identity)


def _conv_block(seq: nn.Sequential) -> nn.Sequential:
    """``conv_bn_relu`` (Conv2d, BN, ReLU, optional MaxPool2d) as one fused convolution (+ the pool)."""
    layers = [_conv(seq[0], seq[1], True)] + [m for m in list(seq)[3:] if isinstance(m, nn.MaxPool2d)]
    return nn.Sequential(*layers)


def has_int8_form(encoder: nn.Module) -> bool:
    """Whether :func:`quantizable` takes ``encoder``: Pix2Vox++'s :class:`~p2v.models.encoder.Encoder` or the
    calibrated route's :class:`~lsm_fusion.unet2d.ResNetStem`."""
    from lsm_fusion.unet2d import ResNetStem
    from p2v.models.encoder import Encoder

    return isinstance(encoder, (Encoder, ResNetStem))


def quantizable(encoder: nn.Module) -> nn.Sequential:
    """A float copy of ``encoder`` (eval) in the form eager quantization takes: fused convolutions,
    quantizable residual additions, a quant stub in front and a dequant stub behind. Computes
    what ``encoder`` computes (up to rounding; for a ``ResNetStem``, before its 2× upsampling,
    which :class:`Int8Encoder` does in float)."""
    from lsm_fusion.unet2d import ResNetStem

    if encoder.training:
        raise ValueError("quantize an encoder in eval mode (its BatchNorm statistics are folded)")
    if not has_int8_form(encoder):
        raise TypeError(f"no int8 form for {type(encoder).__name__}")
    bb = encoder.backbone
    parts: list[tuple[str, nn.Module]] = [("quant", QuantStub()), ("stem", _conv(bb.conv1, bb.bn1, True)), ("maxpool", bb.maxpool)]
    if isinstance(encoder, ResNetStem):
        # conv1 … layer1 of ResNet-18, then the 1×1 projection to the feature channels
        parts += [(f"layer1_{i}", _Residual(block)) for i, block in enumerate(bb.layer1)]
        parts.append(("project", copy.deepcopy(encoder.project)))
    else:
        for stage in ("layer1", "layer2"):
            parts += [(f"{stage}_{i}", _Residual(block)) for i, block in enumerate(getattr(bb, stage))]
        parts += [(name, _conv_block(getattr(encoder, name))) for name in ("layer1", "layer2", "layer3")]
    parts.append(("dequant", DeQuantStub()))
    return nn.Sequential(OrderedDict(parts))


def input_channels(encoder: nn.Module) -> int:
    """Channels of the images ``encoder`` takes: 3 (RGB) or 4 (RGB + silhouette)."""
    return int(encoder.backbone.conv1.in_channels)


def _observed(encoder: nn.Module, qconfig: QConfig) -> nn.Sequential:
    q = quantizable(copy.deepcopy(encoder))
    q.qconfig = qconfig
    return prepare(q.eval(), inplace=False)


def _quantized_modules(q: nn.Module):
    for name, m in q.named_modules():
        if name and hasattr(m, "scale") and hasattr(m, "zero_point"):
            yield name, m


def scales_of(q: nn.Module) -> dict[str, list[float]]:
    """``{module name: [scale, zero_point]}`` of every quantized output of a converted encoder."""
    return {name: [float(m.scale), int(m.zero_point)] for name, m in _quantized_modules(q)}


@torch.no_grad()
def calibrate(encoder: nn.Module, images: Tensor) -> dict[str, list[float]]:
    """Measure the activation ranges of ``encoder`` on ``images`` ``(N, 3, H, W)`` (normalised, as the model takes them)."""
    with _quiet():
        obs = _observed(encoder, CALIBRATION_QCONFIG)
        for chunk in images.float().split(8):
            obs(chunk)
        with quantized_engine(ENGINE):
            return scales_of(convert(obs, inplace=False))


class Int8Encoder(nn.Module):
    """An int8 image encoder: float images in, float features out (NCHW, contiguous). ``upsample``: the
    features bilinearly to half the image size, as :class:`~lsm_fusion.unet2d.ResNetStem` ends."""

    def __init__(self, quantized: nn.Module, out_channels: int, upsample: bool = False):
        super().__init__()
        self.quantized = quantized
        self.out_channels = out_channels
        self.upsample = upsample

    def forward(self, images: Tensor) -> Tensor:
        with _quiet():
            x = self.quantized(images.float().contiguous())
        if self.upsample:
            x = F.interpolate(x, size=(images.shape[-2] // 2, images.shape[-1] // 2), mode="bilinear", align_corners=False)
        return x.contiguous()


@torch.no_grad()
def int8_encoder(encoder: nn.Module, scales: dict[str, list[float]] | None = None, images: Tensor | None = None) -> Int8Encoder:
    """``encoder`` in int8, from stored ``scales`` (:func:`calibrate`; default ``encoder.int8_scales``),
    else calibrated on ``images`` (default: :func:`example_images`, with the silhouettes where the
    encoder takes them)."""
    from lsm_fusion.unet2d import ResNetStem

    scales = scales if scales is not None else getattr(encoder, "int8_scales", None)
    if scales is None:
        # A checkpoint without stored ranges: measured here (0.8 s on 2 AVX2 cores for the 6
        # example views; the features then differ from fp32 by 1.8 %, as with the 24 stored
        # from), and kept on the encoder for the next build.
        scales = calibrate(encoder, example_images(2, input_channels(encoder)) if images is None else images)
        encoder.int8_scales = scales
    with _quiet():
        obs = _observed(encoder, PLACEHOLDER_QCONFIG)
        obs(torch.zeros(1, input_channels(encoder), 64, 64))  # every observer needs a value; the scales are replaced below
        with quantized_engine(ENGINE):
            q = convert(obs, inplace=False)
    found = dict(_quantized_modules(q))
    if set(found) != set(scales):
        raise ValueError(f"int8 scales do not fit this encoder (missing {sorted(set(found) - set(scales))[:3]}, unknown {sorted(set(scales) - set(found))[:3]})")
    for name, m in found.items():
        scale, zero_point = scales[name]
        if isinstance(m.scale, Tensor):  # the input's Quantize keeps them as buffers
            m.scale.fill_(float(scale))
            m.zero_point.fill_(int(zero_point))
        else:
            m.scale, m.zero_point = float(scale), int(zero_point)
    return Int8Encoder(q.eval(), int(encoder.out_channels), upsample=isinstance(encoder, ResNetStem))


# ----------------------------------------------------------------------------- the fusion

FUSION_ENGINE = "onednn"  # packs the fusion's 3-D convolutions: oneDNN's int8 kernels are ~2x its fp32 ones there, fbgemm's 4x slower


def _fusion_convs(fusion: nn.Module) -> list[tuple[Tensor, Tensor]]:
    """The (weight, bias) of each convolution of a :class:`~p2v.models.inference.FastMultiScaleContextFusion`
    as its int8 form runs them: the first ``C -> h``, the merged ``h -> h + 1`` (hidden channels and
    the score share), the last ``h -> 1``; zero filters and zero-weight share inputs cut away."""
    h = fusion.hidden
    first = fusion.first
    out = [(first.weight.detach().float()[:h].contiguous(), first.bias.detach().float()[:h])]
    for conv in fusion.merged:
        out.append((conv.weight.detach().float()[: h + 1, :h].contiguous(), conv.bias.detach().float()[: h + 1]))
    out.append((fusion.last.weight.detach().float()[:, :h].contiguous(), fusion.last.bias.detach().float()))
    return out


def _fusion_shape(fusion: nn.Module) -> tuple[int, int, float, float]:
    """``(hidden channels, merged convolutions, hidden slope, score slope)`` of a fast fusion: what its scoring network's pipeline needs."""
    return fusion.hidden, len(fusion.merged), fusion.negative_slope, fusion.score_slope


def _fusion_pipeline(shape: tuple[int, int, float, float], context: Tensor, conv) -> tuple[Tensor, list[Tensor], list[Tensor]]:
    """The scoring network of the int8 form (:func:`_fusion_shape`) with ``conv(k, x)`` for its k-th
    convolution: the scores, and each convolution's input and raw output."""
    h, merged, slope, score_slope = shape
    ins, outs = [context], []
    y = conv(0, context)
    outs.append(y)
    x = F.leaky_relu(y, slope)
    total = None
    for k in range(1, 1 + merged):
        ins.append(x)
        y = conv(k, x)
        outs.append(y)
        x = F.leaky_relu(y[:, :h].contiguous(memory_format=torch.channels_last_3d), slope)
        total = y[:, h : h + 1] if total is None else total + y[:, h : h + 1]
    ins.append(x)
    y = conv(merged + 1, x)
    outs.append(y)
    return F.leaky_relu(total + y, score_slope), ins, outs


@torch.no_grad()
def fusion_ranges(fusion: nn.Module, contexts: Tensor) -> dict[str, list[list[float]]]:
    """``{"inputs": [[min, max], …], "outputs": …}`` of each convolution of the int8 form of
    ``fusion`` (a :class:`~p2v.models.inference.FastMultiScaleContextFusion`) on ``contexts``
    ``(N, C, R, R, R)`` (the decoder's, views folded), measured in float."""
    weights = _fusion_convs(fusion)
    lo_hi = lambda ts: [[float(min(t.min() for t in col)), float(max(t.max() for t in col))] for col in ts]  # noqa: E731
    ins, outs = [[] for _ in weights], [[] for _ in weights]
    for chunk in contexts.float().split(8):
        chunk = chunk.contiguous(memory_format=torch.channels_last_3d)
        _, i, o = _fusion_pipeline(_fusion_shape(fusion), chunk, lambda k, x: F.conv3d(x, *weights[k], padding=1))
        for k in range(len(weights)):
            ins[k].append(i[k])
            outs[k].append(o[k])
    return {"inputs": lo_hi(ins), "outputs": lo_hi(outs)}


@torch.no_grad()
def calibrate_fusion(fast: nn.Module, images: Tensor) -> dict[str, list[list[float]]]:
    """:func:`fusion_ranges` of a prepared Pix2Vox++ ``fast`` on the decoder's contexts of ``images`` ``(N, 3, H, W)``."""
    with torch.inference_mode():
        _, context = fast.encode_decode(images)
        return fusion_ranges(fast.fusion, context)


def _affine(lo: float, hi: float, levels: int = 255) -> tuple[float, int]:
    """quint8 ``(scale, zero_point)`` covering ``[lo, hi]`` (and 0) with the codes ``0 … levels``."""
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    scale = max(hi - lo, 1e-8) / levels
    return scale, int(round(-lo / scale))


def _onednn_conv3d(w: Tensor, b: Tensor | None, output_affine: tuple[float, int], stride: int = 1, padding: int = 1) -> nn.Module:
    """A quantized 3-D convolution packed for oneDNN's int8 kernels: float weights ``w`` per output channel
    (symmetric int8), ``b`` in float, the output at ``output_affine`` (quint8 ``(scale, zero_point)``)."""
    import torch.ao.nn.quantized as nnq

    with quantized_engine(FUSION_ENGINE):
        w = w.float().contiguous()
        scale = (w.abs().amax(dim=(1, 2, 3, 4)) / 127.0).clamp_min(1e-12)
        qw = torch.quantize_per_channel(w, scale.double(), torch.zeros(w.shape[0], dtype=torch.long), 0, torch.qint8)
        q = nnq.Conv3d(w.shape[1], w.shape[0], tuple(w.shape[2:]), stride=stride, padding=padding)
        q.set_weight_bias(qw, b)
        q.scale, q.zero_point = output_affine
    return q


def _quantize_cl(x: Tensor, affine: tuple[float, int]) -> Tensor:
    """``x`` as a channels-last quint8 tensor at ``affine``."""
    return torch.quantize_per_tensor(x.float().contiguous(memory_format=torch.channels_last_3d), affine[0], affine[1], torch.quint8)


class Int8FusionScore(nn.Module):
    """The scoring network of a :class:`~p2v.models.inference.FastMultiScaleContextFusion` with its
    3-D convolutions in int8 (oneDNN's kernels; weights per output channel, activations per tensor
    from :func:`fusion_ranges`); each convolution's input is quantized and its output dequantized,
    the Leaky ReLUs and the score shares stay in float. Float contexts in, float scores out.

    It computes :func:`_fusion_pipeline` with these convolutions, but the score share rides along
    into the next convolution as an input channel with zero weights (the quantized product of a
    zero weight is exactly zero, so the result is the same bit for bit): the activation runs in
    place on each whole output instead of on a copy of its hidden channels (8 views at 32³: 81.5
    → 53.2 ms for the scoring network).
    """

    def __init__(self, fusion: nn.Module, ranges: dict[str, list[list[float]]]):
        super().__init__()
        weights = _fusion_convs(fusion)
        if len(ranges.get("inputs", ())) != len(weights) or len(ranges.get("outputs", ())) != len(weights):
            raise ValueError(f"int8 fusion ranges do not fit this fusion ({len(weights)} convolutions)")
        self.shape = _fusion_shape(fusion)
        self.inputs = [_affine(*r) for r in ranges["inputs"]]
        # from the second merged convolution on, the input has the share channel after the h hidden ones
        padded = [(F.pad(w, (0, 0, 0, 0, 0, 0, 0, 1)) if k >= 2 else w, b) for k, (w, b) in enumerate(weights)]
        self.convs = nn.ModuleList(_onednn_conv3d(w, b, _affine(*out_range)) for (w, b), out_range in zip(padded, ranges["outputs"]))

    def _conv(self, k: int, x: Tensor) -> Tensor:
        return self.convs[k](_quantize_cl(x, self.inputs[k])).dequantize()

    def forward(self, context: Tensor) -> Tensor:
        h, merged, slope, score_slope = self.shape
        with _quiet():
            x = F.leaky_relu(self._conv(0, context), slope)
            total = None
            for k in range(1, 1 + merged):
                y = self._conv(k, x)  # h hidden channels and the share
                share = y[:, h : h + 1]
                total = share.clone() if total is None else total + share
                x = F.leaky_relu_(y, slope)
            return F.leaky_relu(total + self._conv(merged + 1, x), score_slope)


# ----------------------------------------------------------------------------- 3-D convolutions

CONV3D_PARTS = ("view_block", "unet3d")  # the calibrated route's per-view block and 3-D U-Net
# Input codes 0 … 127: oneDNN's int8 kernels on AVX2 without VNNI multiply u8 by s8 in pairs into
# int16 (vpmaddubsw), which saturates once two products pass 32767; with 7-bit inputs it cannot
# (a 3³ convolution of Gaussian inputs: 8.9 % error with 8-bit codes, 2.3 % with 7-bit, 1.1 % simulated in float).
CONV3D_INPUT_LEVELS = 127


def int8_conv3d_names(fast: nn.Module, parts: tuple[str, ...] = CONV3D_PARTS) -> list[str]:
    """The names of the 3³ convolutions under ``parts`` of a prepared model (``MkldnnConv3d``, BatchNorm
    folded): those :func:`use_int8_conv3d` runs in int8. The 1³ ones (the U-Net's upsampling and head,
    the hull's skip to the logits) stay in float."""
    from p2v.models.inference import MkldnnConv3d

    return [
        name
        for name, m in fast.named_modules()
        if isinstance(m, MkldnnConv3d) and tuple(m.kernel_size) == (3, 3, 3) and name.split(".")[0] in parts and m.groups == 1
    ]


@torch.no_grad()
def conv3d_ranges(fast: nn.Module, names: list[str], run, input_quantile: float | None = None) -> dict[str, list[list[float]]]:
    """``{name: [[input min, max], [output min, max]]}`` of each named convolution of ``fast`` over the
    forward passes ``run()`` makes (float, the output before its activation). ``input_quantile``:
    the inputs' upper end at that quantile instead of their maximum (of every 7th value), for
    inputs whose largest values are rare outliers (post-ReLU activations): finer codes for the rest."""
    stats: dict[str, list[list[float]]] = {}
    seen: dict[str, list[Tensor]] = {}

    def hook(name: str):
        def record(module: nn.Module, args: tuple, out: Tensor) -> None:
            r = stats.setdefault(name, [[float("inf"), float("-inf")], [float("inf"), float("-inf")]])
            for lo_hi, t in zip(r, (args[0], out)):
                lo_hi[0] = min(lo_hi[0], float(t.min()))
                lo_hi[1] = max(lo_hi[1], float(t.max()))
            if input_quantile is not None:
                seen.setdefault(name, []).append(args[0].detach().flatten()[::7].float())

        return record

    handles = [fast.get_submodule(n).register_forward_hook(hook(n)) for n in names]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    missing = [n for n in names if n not in stats]
    if missing:
        raise ValueError(f"the calibration passes never ran {missing[:2]}")
    for name, values in seen.items():
        v = torch.cat(values)
        v = v[torch.randperm(v.numel(), generator=torch.Generator().manual_seed(0))[: 1 << 24]] if v.numel() > 1 << 24 else v
        stats[name][0][1] = float(torch.quantile(v, input_quantile))
    return stats


class Int8Conv3d(nn.Module):
    """A float 3-D convolution (BatchNorm folded) run by oneDNN's int8 kernels: the input quantized
    per tensor over its measured range, the weights per output channel (symmetric), the output
    dequantized from its measured range. Float in, float out (channels-last)."""

    def __init__(self, conv: nn.Conv3d, input_range: list[float], output_range: list[float]):
        super().__init__()
        if len(set(conv.stride)) != 1 or len(set(conv.padding)) != 1 or tuple(conv.dilation) != (1, 1, 1) or conv.groups != 1:
            raise ValueError("Int8Conv3d needs equal strides and paddings along the axes, no dilation, one group")
        b = conv.bias.detach().float() if conv.bias is not None else None
        self.input_affine = _affine(*input_range, levels=CONV3D_INPUT_LEVELS)
        self.conv = _onednn_conv3d(conv.weight.detach(), b, _affine(*output_range), stride=conv.stride[0], padding=conv.padding[0])

    def forward(self, x: Tensor) -> Tensor:
        with _quiet():
            return self.conv(_quantize_cl(x, self.input_affine)).dequantize()


def _replace(fast: nn.Module, name: str, make) -> None:
    """Put ``make(module)`` where the submodule ``name`` of ``fast`` is."""
    parent, _, child = name.rpartition(".")
    owner = fast.get_submodule(parent) if parent else fast
    setattr(owner, child, make(owner.get_submodule(child)))


def use_int8_conv3d(fast: nn.Module, ranges: dict[str, list[list[float]]]) -> int:
    """Replace each convolution of a prepared model named in ``ranges`` (:func:`conv3d_ranges`) by its
    :class:`Int8Conv3d`; returns how many. A name the model lacks is a ValueError (ranges of other weights)."""
    names = set(int8_conv3d_names(fast))
    unknown = sorted(set(ranges) - names)
    if unknown:
        raise ValueError(f"int8 3-D convolution ranges name convolutions this model lacks: {unknown[:2]}")
    for name, (input_range, output_range) in ranges.items():
        _replace(fast, name, lambda conv, i=input_range, o=output_range: Int8Conv3d(conv, i, o))
    return len(ranges)


# ----------------------------------------------------------------------------- the decoder's transposed convolutions

# Transposed 3-D convolution, kernel 4, stride 2, padding 1: output 2m + p (parity p) takes input
# m - 1 + t (t = 0, 1 over a 2-tap window) with kernel tap _SUBPIXEL_TAPS[p][t].
_SUBPIXEL_TAPS = ((3, 1), (2, 0))


def subpixel_form(conv: nn.ConvTranspose3d) -> bool:
    """Whether ``conv`` is a transposed 3-D convolution :class:`Int8ConvTranspose3d` can run: kernel 4,
    stride 2, padding 1 (Pix2Vox++'s decoder layers), no output padding, groups and dilation 1."""
    return (
        isinstance(conv, nn.ConvTranspose3d)
        and tuple(conv.kernel_size) == (4, 4, 4)
        and tuple(conv.stride) == (2, 2, 2)
        and tuple(conv.padding) == (1, 1, 1)
        and not any(conv.output_padding)
        and conv.groups == 1
        and tuple(conv.dilation) == (1, 1, 1)
    )


def subpixel_weights(conv: nn.ConvTranspose3d) -> tuple[Tensor, Tensor | None]:
    """The weights ``(8·C_out, C_in, 2, 2, 2)`` (output channels ordered parity d, h, w, then C_out) and
    bias of the 2³ convolution over the input padded by one that computes ``conv`` (kernel 4, stride 2,
    padding 1) for every output parity at once; the same FLOPs up to the padded border."""
    w = conv.weight.detach().float()  # (C_in, C_out, 4, 4, 4)
    taps = torch.tensor(_SUBPIXEL_TAPS)
    blocks = []
    for pd in (0, 1):
        for ph in (0, 1):
            for pw in (0, 1):
                k = w[:, :, taps[pd]][:, :, :, taps[ph]][:, :, :, :, taps[pw]]  # (C_in, C_out, 2, 2, 2)
                blocks.append(k.transpose(0, 1))
    bias = None if conv.bias is None else conv.bias.detach().float().repeat(8)
    return torch.cat(blocks).contiguous(), bias


def interleave_parities(y: Tensor, out_channels: int) -> Tensor:
    """``(N, 8·C, n + 1, n + 1, n + 1)`` channels-last outputs of :func:`subpixel_weights`' convolution →
    ``(N, C, 2n, 2n, 2n)`` channels-last: output ``2m + p`` along each axis is window ``m + p`` of parity
    ``p``, a strided view of ``y`` (linear in m and p) copied once."""
    y = y.contiguous(memory_format=torch.channels_last_3d)
    n_, _, d1, h1, w1 = y.shape
    d, h, w, c = d1 - 1, h1 - 1, w1 - 1, out_channels
    sn, _, sd, sh, sw = y.stride()  # channels-last: channel stride 1, parity (pd, ph, pw) blocks of c
    spd, sph, spw = 4 * c, 2 * c, c
    view = y.as_strided((n_, d, 2, h, 2, w, 2, c), (sn, sd, sd + spd, sh, sh + sph, sw, sw + spw, 1), y.storage_offset())
    out = torch.empty((n_, 2 * d, 2 * h, 2 * w, c), dtype=y.dtype, device=y.device)
    out.view(n_, d, 2, h, 2, w, 2, c).copy_(view)
    return out.permute(0, 4, 1, 2, 3)


class Int8ConvTranspose3d(nn.Module):
    """A transposed 3-D convolution of kernel 4, stride 2, padding 1 (BatchNorm folded) run by oneDNN's
    int8 kernels as the equivalent 2³ convolution to every output parity at once
    (:func:`subpixel_weights`) and an interleave (:func:`interleave_parities`). oneDNN's own int8
    transposed convolution computes wrong values in this PyTorch and fbgemm's is 10× slower than fp32.
    Inputs in 7-bit codes over their measured range; ``relu``: the ReLU that follows is fused into
    the output's range (``[0, max]``). Float in, float out (channels-last)."""

    def __init__(self, conv: nn.ConvTranspose3d, input_range: list[float], output_range: list[float], relu: bool = False):
        super().__init__()
        if not subpixel_form(conv):
            raise ValueError("Int8ConvTranspose3d needs kernel 4, stride 2, padding 1")
        self.out_channels = conv.out_channels
        self.input_affine = _affine(*input_range, levels=CONV3D_INPUT_LEVELS)
        lo, hi = output_range
        self.conv = _onednn_conv3d(*subpixel_weights(conv), _affine(0.0 if relu else lo, hi), padding=1)

    def forward(self, x: Tensor) -> Tensor:
        with _quiet():
            return interleave_parities(self.conv(_quantize_cl(x, self.input_affine)).dequantize(), self.out_channels)


# The decoder's inputs (ReLU outputs) in 7-bit codes up to their 99.99th percentile, not their
# maximum: IoU@0.3 0.6743 / 0.7129 at 1 / 8 views against 0.6746 / 0.7131 in fp32 and 0.6726 / 0.7106
# with the maximum (78 category objects, seed 7).
DECODER_INPUT_QUANTILE = 0.9999


def int8_decoder_names(fast: nn.Module) -> list[str]:
    """The transposed convolutions of a prepared Pix2Vox++'s decoder that :func:`use_int8_decoder` runs in int8."""
    return [name for name, m in fast.named_modules() if name.startswith("decoder.") and type(m) is nn.ConvTranspose3d and subpixel_form(m)]


@torch.no_grad()
def decoder_ranges(fast: nn.Module, images: Tensor) -> dict[str, list[list[float]]]:
    """:func:`conv3d_ranges` of the decoder's transposed convolutions of a prepared Pix2Vox++ ``fast`` on ``images`` ``(N, 3, H, W)``."""
    return conv3d_ranges(fast, int8_decoder_names(fast), lambda: [fast.encode_decode(chunk) for chunk in images.split(8)], input_quantile=DECODER_INPUT_QUANTILE)


def use_int8_decoder(fast: nn.Module, ranges: dict[str, list[list[float]]]) -> int:
    """Replace each transposed convolution named in ``ranges`` (:func:`decoder_ranges`) by its
    :class:`Int8ConvTranspose3d` (the ReLU after it fused into the output range); returns how many."""
    names = set(int8_decoder_names(fast))
    unknown = sorted(set(ranges) - names)
    if unknown:
        raise ValueError(f"int8 decoder ranges name layers this model lacks: {unknown[:2]}")
    for name, (input_range, output_range) in ranges.items():
        parent, _, child = name.rpartition(".")
        owner = fast.get_submodule(parent)
        children = [n for n, _ in owner.named_children()]
        following = [m for m in list(owner.children())[children.index(child) + 1 :] if not isinstance(m, nn.Identity)]  # a folded BatchNorm is an Identity
        relu = bool(following) and isinstance(following[0], nn.ReLU)
        _replace(fast, name, lambda conv, i=input_range, o=output_range, r=relu: Int8ConvTranspose3d(conv, i, o, relu=r))
    return len(ranges)


@torch.no_grad()
def calibrated_ranges(fast: nn.Module, batches: list[dict[str, Tensor]]) -> dict[str, dict]:
    """The int8 ranges of a prepared float calibrated model (:class:`~lsm_fusion.LSMFusionNet`): its 3³
    convolutions' (:func:`conv3d_ranges`) and, for a multi-scale context fusion, its scoring network's
    (:func:`fusion_ranges`, on the per-view grids of the batches with more than one view), over
    ``batches`` (dicts with ``images``, ``K``, ``R``, ``t``, ``image_size``, ``grid_translate``,
    ``grid_scale``, optionally ``masks`` and ``prior``). Returns ``{"conv3d": …, "fusion": … or None}``."""
    from p2v.models.inference import FastMultiScaleContextFusion

    keys = ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")
    contexts: list[Tensor] = []
    fusion = getattr(fast, "fusion", None)
    mctx = isinstance(fusion, FastMultiScaleContextFusion)
    handle = fusion.register_forward_pre_hook(lambda m, a: contexts.append(a[0].float().clone()) if a[2] > 1 else None) if mctx else None

    def run() -> None:
        with torch.inference_mode():
            for b in batches:
                fast(*(b[k] for k in keys), masks=b.get("masks"), prior=b.get("prior"))

    try:
        conv3d = conv3d_ranges(fast, int8_conv3d_names(fast), run)
    finally:
        if handle is not None:
            handle.remove()
    return {"conv3d": conv3d, "fusion": fusion_ranges(fusion, torch.cat(contexts)) if contexts else None}


def example_images(views: int = 8, channels: int = 3) -> Tensor:
    """``(N, channels, 224, 224)``: the bundled example objects' first ``views`` views, preprocessed as for
    inference; ``channels=4``: with the silhouette after RGB, as the calibrated route's encoder takes it
    (``2·mask − 1``)."""
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset

    if channels not in (3, 4):
        raise ValueError(f"channels must be 3 (RGB) or 4 (RGB + silhouette), got {channels}")
    ds = R2N2Dataset(CALIBRATION_ROOT, split="test", n_views=views, preprocess=Preprocess(train=False), random_views=False)
    items = [ds[i] for i in range(len(ds))]
    if channels == 3:
        return torch.cat([it["images"] for it in items])
    return torch.cat([torch.cat([it["images"], 2.0 * it["masks"].float() - 1.0], dim=1) for it in items])
