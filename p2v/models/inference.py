"""Inference-only fast path: BatchNorm folding, channels-last, pre-cast bf16 weights where bf16 pays.

Nothing here changes what a trained network computes beyond rounding; it changes how:

* :func:`fold_batchnorm` merges every eval-mode BatchNorm that directly follows a
  convolution (2-D, 3-D, transposed) into that convolution's weight and bias, and replaces
  the BatchNorm by :class:`torch.nn.Identity`. One memory pass per BatchNorm fewer.
* :func:`cast_weights` stores the weights and biases of convolutions and linear layers in
  bf16 once, so bf16 autocast stops re-casting them on every call (autocast only caches
  casts of parameters that require grad, i.e. never under ``inference_mode``). It is only
  meant for use *inside* ``torch.autocast(dtype=torch.bfloat16)``: autocast casts their
  inputs, and operations autocast keeps in float32 (sigmoid, softmax, the loss) still get
  float32 inputs.
* :class:`GemmConvTranspose3d` replaces a transposed 3-D convolution whose input grid is
  tiny (the decoder's first layer: 392 channels at 2³ to 128 at 4³) by one matrix product
  and eight shifted additions. In eager mode oneDNN re-lays out the 3.2 M weights on every
  call, which costs far more than the convolution itself; a plain matrix product reads the
  weights as they are stored. Larger inputs go through ``conv_transpose3d`` unchanged.
* :class:`FastMultiScaleContextFusion` computes the multi-scale context-aware fusion's
  scores without concatenating the four 9-channel feature grids: the score layer is linear
  in them, so each one's share is computed as one extra output channel of the convolution
  that reads it anyway (9 -> 10 channels costs the same as 9 -> 9 in oneDNN), and the shares
  are summed in float32. The 36-channel concatenation and the 36 -> 1 convolution go. On
  AVX2 its convolutions' outputs are padded to 16 channels (oneDNN computes blocks of 8
  there, and a partial block costs more than a full one); the decoder hands it a
  channels-last context (:class:`ChannelsLastContextDecoder`).
* :class:`MkldnnConv3d` sends every 3-D convolution to oneDNN: PyTorch's own choice runs
  one-sample, few-channel ones (the calibrated route's 3-D U-Net and per-view block at one
  object) through a native kernel 7–14× slower. :class:`ShuffleConvTranspose3d` does the same
  for transposed ones whose kernel equals the stride (the 3-D U-Net's upsampling): a 1³
  convolution and a shuffle into channels-last memory.
* :func:`pool_before_relu` swaps every ReLU that is directly followed by a max pooling (the
  ResNet stem, the encoder's pooled blocks): ``maxpool(relu(x)) == relu(maxpool(x))``
  exactly, and the ReLU then touches a quarter of the values.
* :func:`inference_model` also puts the image encoder (Pix2Vox++'s, or the calibrated route's
  ResNet stem) in int8 where that pays (:mod:`p2v.models.quantized`; ``p2v.cpu``'s
  ``int8_encoder_inference``) and the checkpoint carries the int8 activation ranges
  (``scripts/calibrate_int8.py``; the bundled ones do), or
  wherever ``int8`` is forced; with the encoder, the decoder's big matrix product
  (:meth:`GemmConvTranspose3d.to_int8`);
* :func:`prepare_for_inference` does all of it plus channels-last, in place;
  :func:`inference_model` makes such a copy with this CPU's choices (:mod:`p2v.cpu`: which
  convolution families go channels-last, the fusion's form, bf16 only where it pays; the
  original stays usable) and
  :func:`inference_autocast` is the autocast context that goes with it. ``p2v reconstruct``,
  ``p2v eval`` and ``p2v compare`` run through these two.

The model must be in eval mode (BatchNorm's running statistics are what gets folded); the
result is for inference only (folded layers cannot be trained or loaded back into the
unfolded layout). Fold a copy when the original must stay usable.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import itertools
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from p2v.cpu import choices, requested_precision, use_bf16, use_int8
from p2v.models.decoder import Decoder
from p2v.models.fusion import MultiScaleContextFusion, _check, _ScoredFusion

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
_TRANSPOSED = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)
# torchvision's ResNet blocks call these pairs by name.
_NAMED_PAIRS = (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    if not isinstance(conv, _CONVS + _TRANSPOSED) or not isinstance(bn, _NORMS):
        return False
    if bn.running_mean is None or bn.running_var is None or bn.num_features != conv.out_channels:
        return False
    return not (isinstance(conv, _TRANSPOSED) and conv.groups != 1)


def _fold(conv: nn.Module, bn: nn.Module) -> nn.Module:
    return fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, _TRANSPOSED))


def fold_batchnorm(model: nn.Module) -> int:
    """Fold every BatchNorm that directly follows a convolution into it, in place.

    Covers the two ways the project's networks chain them: consecutive children of an
    :class:`torch.nn.Sequential`, and torchvision's ``convN``/``bnN`` attribute pairs of the
    ResNet blocks. Raises ``RuntimeError`` if the model is in training mode. Returns the
    number of BatchNorms folded.
    """
    if model.training:
        raise RuntimeError("fold_batchnorm needs a model in eval mode (it folds the running statistics)")
    folded = 0
    for module in list(model.modules()):
        if isinstance(module, nn.Sequential):
            names = list(module._modules)
            for a, b in itertools.pairwise(names):
                conv, bn = module._modules[a], module._modules[b]
                if conv is not None and bn is not None and _foldable(conv, bn):
                    module._modules[a] = _fold(conv, bn)
                    module._modules[b] = nn.Identity()
                    folded += 1
        for conv_name, bn_name in _NAMED_PAIRS:
            conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
            if isinstance(conv, nn.Module) and isinstance(bn, nn.Module) and _foldable(conv, bn):
                setattr(module, conv_name, _fold(conv, bn))
                setattr(module, bn_name, nn.Identity())
                folded += 1
    return folded


class GemmConvTranspose3d(nn.Module):
    """A :class:`torch.nn.ConvTranspose3d` (groups 1, dilation 1) computed as a matrix product.

    ``y = col2im(x^T W)``: every input voxel's channel vector times the weight matrix
    (C_in, C_out·k³) gives that voxel's k³ output block, and the blocks are added at their
    strided offsets. Used when the input has at most ``max_voxels`` voxels per channel (the
    addition loop runs over them); otherwise it calls ``conv_transpose3d``. The sum runs in
    float32 whatever the product's dtype, like the convolution's accumulator.
    """

    def __init__(self, conv: nn.ConvTranspose3d, max_voxels: int = 8):
        super().__init__()
        if conv.groups != 1 or tuple(conv.dilation) != (1, 1, 1) or any(conv.output_padding):
            raise ValueError("GemmConvTranspose3d needs groups=1, dilation=1, output_padding=0")
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.kernel_size = tuple(conv.kernel_size)
        self.stride = tuple(conv.stride)
        self.padding = tuple(conv.padding)
        self.max_voxels = max_voxels
        w = conv.weight.detach()
        # (C_in, kd·kh·kw·C_out), row-major, C_out fastest: the product's rows come out as
        # channels-last blocks, which is the layout the next layers use.
        self.register_buffer("weight_matrix", w.permute(0, 2, 3, 4, 1).contiguous().reshape(w.shape[0], -1))
        self.register_buffer("bias", None if conv.bias is None else conv.bias.detach().clone())
        self._int8 = None  # the packed int8 form of weight_matrix (to_int8)

    def to_int8(self) -> None:
        """Compute the matrix product with int8 weights (fbgemm's dynamic linear: weights per
        output column, the rows quantized per call). The decoder's first layer reads 3.2 M
        weights for 8 rows per view: 12.8 MB in float32, 3.2 MB in int8; 1.7 → 0.3 ms at one
        view, 4.3 → 1.5 ms at 8 (2 AVX2 cores), 0.6 % mean error of the product. Only a CPU
        float32 product uses it."""
        from p2v.models.quantized import LINEAR_ENGINE, _quiet, quantized_engine

        wt = self.weight_matrix.t().contiguous()
        scales = (wt.abs().amax(1).clamp_min(1e-12) / 127).double()
        with _quiet(), quantized_engine(LINEAR_ENGINE):
            q = torch.quantize_per_channel(wt, scales, torch.zeros(wt.shape[0], dtype=torch.long), 0, torch.qint8)
            self._int8 = torch.ops.quantized.linear_prepack(q, None)

    @property
    def weight(self) -> Tensor:
        """The convolution's weight (C_in, C_out, kd, kh, kw), a view of ``weight_matrix``."""
        return self.weight_matrix.view(self.in_channels, *self.kernel_size, self.out_channels).permute(0, 4, 1, 2, 3)

    def forward(self, x: Tensor) -> Tensor:
        n, c, d, h, w = x.shape
        if d * h * w > self.max_voxels:
            return F.conv_transpose3d(x, self.weight, self.bias, self.stride, self.padding)
        (kd, kh, kw), (sd, sh, sw), (pd, ph, pw) = self.kernel_size, self.stride, self.padding
        co = self.out_channels
        rows = x.permute(0, 2, 3, 4, 1).reshape(n * d * h * w, c)
        if self._int8 is not None and rows.dtype == torch.float32 and rows.device.type == "cpu" and not torch.is_autocast_enabled("cpu"):
            cols = torch.ops.quantized.linear_dynamic(rows.contiguous(), self._int8, True)  # 7-bit rows: fbgemm without VNNI
        else:
            cols = torch.matmul(rows, self.weight_matrix.to(rows.dtype)).float()
        cols = cols.view(n, d, h, w, kd, kh, kw, co).permute(0, 1, 2, 3, 7, 4, 5, 6)  # (n, d, h, w, co, kd, kh, kw)
        # col2im: each input voxel's block, zero-padded to its place in the full output
        # (a sum of pads rather than in-place slice additions, so that torch.compile fuses it).
        full = None
        for i in range(d):
            for j in range(h):
                for k in range(w):
                    pad = (k * sw, (w - 1 - k) * sw, j * sh, (h - 1 - j) * sh, i * sd, (d - 1 - i) * sd)
                    block = F.pad(cols[:, i, j, k], pad)
                    full = block if full is None else full + block
        out = full[:, :, pd : full.shape[2] - pd, ph : full.shape[3] - ph, pw : full.shape[4] - pw]
        if self.bias is not None:
            out = out + self.bias.float().view(1, -1, 1, 1, 1)
        return out.to(rows.dtype).contiguous(memory_format=torch.channels_last_3d)


class FastMultiScaleContextFusion(_ScoredFusion):
    """Inference form of a BatchNorm-folded :class:`~p2v.models.fusion.MultiScaleContextFusion`.

    Same scores up to rounding. The score layer ``s = W · cat(f1, f2, f3, f4) + b`` is split
    into its shares ``W_k · f_k``. With ``h`` hidden channels, the convolution that reads
    ``f_k`` (k = 1, 2, 3) gets one more output channel, the share ``W_k · f_k``, next to the
    ``h`` channels of ``f_(k+1)``; a last ``h -> 1`` convolution gives ``W_4 · f4``. Shares
    are summed in float32. With one view the scoring network is skipped.

    Two forms, by ``channel_block`` (:attr:`p2v.cpu.CpuChoices.fusion_channel_block`):

    * 1 (AVX-512): the share channel rides along into the next convolution with zero
      weights (so from the second hidden layer on the inputs have ``h + 1`` channels, which
      oneDNN runs as fast as ``h`` there) and is read back from the activated output;
    * ``b`` > 1 (AVX2, ``b`` = 8): every convolution's outputs are padded with zero filters
      to a multiple of ``b`` (9 + 1 -> 16). oneDNN's AVX2 kernels compute output channels in
      blocks of 8, and a partial block costs more than a full one (8 views at 32³, one
      thread: 9 -> 16 in 27 ms, 9 -> 10 in 33 ms, 10 -> 10 in 38 ms). The next layer reads
      only the ``h`` hidden channels, copied out of the padded output with the activation;
      the share is read from the raw output.
    """

    def __init__(self, fusion: MultiScaleContextFusion, channel_block: int = 1):
        super().__init__(fusion.clamp)
        layers = list(fusion.layers)
        if len(layers) < 2:
            raise ValueError("FastMultiScaleContextFusion needs at least two hidden layers")
        if channel_block < 1:
            raise ValueError(f"channel_block must be at least 1, not {channel_block}")
        convs = [seq[0] for seq in layers]
        score_conv = fusion.score_layer[0]
        for seq in [*layers, fusion.score_layer]:
            if not isinstance(seq[1], nn.Identity):
                raise ValueError("FastMultiScaleContextFusion needs BatchNorm folded first (fold_batchnorm)")  # noqa: TRY004 (a state, not a type)
        self.negative_slope = float(layers[0][2].negative_slope)
        self.score_slope = float(fusion.score_layer[2].negative_slope)
        self.channel_block = channel_block
        h = convs[0].out_channels
        self.hidden = h
        ws = score_conv.weight.detach().float()  # (1, 4h, 3, 3, 3)
        shares = [ws[:, i * h : (i + 1) * h] for i in range(len(convs))]
        padded = channel_block > 1
        self.first = _conv3d_from(*_pad_filters(convs[0].weight.detach().float(), _bias(convs[0]), channel_block), convs[0])
        merged = []
        for i in range(1, len(convs)):
            w = torch.cat([convs[i].weight.detach().float(), shares[i - 1]], dim=0)  # (h + 1, h, 3, 3, 3)
            b = torch.cat([_bias(convs[i]), torch.zeros(1)])
            if i >= 2 and not padded:
                w = F.pad(w, (0, 0, 0, 0, 0, 0, 0, 1))  # input channel h: the share, zero weights
            merged.append(_conv3d_from(*_pad_filters(w, b, channel_block), convs[i]))
        self.merged = nn.ModuleList(merged)
        w_last = shares[-1] if padded else F.pad(shares[-1], (0, 0, 0, 0, 0, 0, 0, 1))
        self.last = _conv3d_from(w_last, _bias(score_conv), score_conv)
        self.int8: nn.Module | None = None  # the scoring network in int8 (use_int8_fusion), where set

    def forward(self, context: Tensor, values: Tensor, views: int) -> tuple[Tensor, Tensor]:
        """As the original; with one view the softmax over views is exactly 1, so the scoring
        network is skipped (bit-identical result)."""
        if views != 1:
            return super().forward(context, values, views)
        _check(context, values)
        fused = values.clamp(0.0, 1.0) if self.clamp else values
        return fused, values.new_ones(values.shape[0], 1, 1, *values.shape[2:])

    def score(self, context: Tensor) -> Tensor:
        if self.int8 is not None:
            return self.int8(context)
        if self.channel_block > 1:
            return self._score_padded(context)
        h, slope = self.hidden, self.negative_slope
        x = F.leaky_relu(self.first(context), slope)
        total = None
        for conv in self.merged:
            if slope > 0:
                # Leaky ReLU is invertible: read the share back from the activated output, so
                # that convolution and activation stay one fused operation under torch.compile.
                x = F.leaky_relu(conv(x), slope)
                z = x[:, h : h + 1].float()
                share = torch.where(z >= 0, z, z / slope)
            else:
                y = conv(x)
                share = y[:, h : h + 1].to(torch.float32, copy=True)
                x = F.leaky_relu(y, slope)
            total = share if total is None else total + share
        total = total + self.last(x).float()
        return F.leaky_relu(total, self.score_slope)

    def _score_padded(self, context: Tensor) -> Tensor:
        h = self.hidden
        x = self._hidden(self.first(context))
        total = None
        for conv in self.merged:
            y = conv(x)
            share = y[:, h : h + 1].float()
            x = self._hidden(y)
            total = share if total is None else total + share
        total = total + self.last(x).float()
        return F.leaky_relu(total, self.score_slope)

    def _hidden(self, y: Tensor) -> Tensor:
        """Leaky ReLU of the first ``hidden`` channels of a padded output, as a dense tensor.

        A copy into a (voxels, hidden) matrix, then the activation in place: an elementwise
        operation straight on the strided channel slice runs 5x slower. The result is
        channels-last when ``y`` is (the layout the convolutions run in); else contiguous.
        """
        h = self.hidden
        if not y.is_contiguous(memory_format=torch.channels_last_3d):
            return F.leaky_relu(y[:, :h].contiguous(), self.negative_slope)
        n, c, d, hh, w = y.shape
        rows = y.permute(0, 2, 3, 4, 1).reshape(-1, c)  # a view: channels-last is (voxels, c) row-major
        out = torch.empty(rows.shape[0], h, dtype=y.dtype, device=y.device)
        out.copy_(rows[:, :h])
        F.leaky_relu_(out, self.negative_slope)
        return out.view(n, d, hh, w, h).permute(0, 4, 1, 2, 3)


def _pad_filters(weight: Tensor, bias: Tensor, block: int) -> tuple[Tensor, Tensor]:
    """Zero filters (and biases) appended to make the output channels a multiple of ``block``."""
    extra = -weight.shape[0] % block
    if not extra:
        return weight, bias
    return F.pad(weight, (0, 0, 0, 0, 0, 0, 0, 0, 0, extra)), F.pad(bias, (0, extra))


def _bias(conv: nn.Module) -> Tensor:
    return conv.bias.detach().float() if conv.bias is not None else torch.zeros(conv.out_channels)


def _conv3d_from(weight: Tensor, bias: Tensor, like: nn.Conv3d) -> nn.Conv3d:
    """A Conv3d with ``like``'s kernel geometry and the given float32 weight and bias."""
    conv = nn.Conv3d(weight.shape[1], weight.shape[0], like.kernel_size, like.stride, like.padding, like.dilation, bias=True)
    conv.weight.data = weight.clone().to(like.weight.dtype)
    conv.bias.data = bias.clone().to(like.weight.dtype)
    conv.requires_grad_(False)
    return conv


def pool_before_relu(model: nn.Module) -> int:
    """In every :class:`torch.nn.Sequential`, run a MaxPool that directly follows a ReLU
    (Identity layers in between, e.g. folded BatchNorms, are skipped over) before the ReLU.

    Exact: ReLU is monotone, so it commutes with taking a maximum (max pooling pads with
    -inf, which never wins a window). The modules swap places; the child names stay where
    they were (so ``relu`` may hold the pooling). In place; returns the number of swaps.
    """
    swaps = 0
    for module in list(model.modules()):
        if not isinstance(module, nn.Sequential):
            continue
        names = [n for n in module._modules if not isinstance(module._modules[n], nn.Identity)]
        for a, b in itertools.pairwise(names):
            relu, pool = module._modules[a], module._modules[b]
            if type(relu) is nn.ReLU and isinstance(pool, (nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d)):
                module._modules[a], module._modules[b] = pool, relu
                swaps += 1
    return swaps


def use_fast_fusion(model: nn.Module, channel_block: int = 1) -> int:
    """Replace every (BatchNorm-folded) MultiScaleContextFusion by a :class:`FastMultiScaleContextFusion`
    (outputs padded to multiples of ``channel_block``); in place."""
    n = 0
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if type(child) is MultiScaleContextFusion:
                setattr(module, name, FastMultiScaleContextFusion(child, channel_block))
                n += 1
    return n


class ChannelsLastContextDecoder(Decoder):
    """A :class:`~p2v.models.decoder.Decoder` whose context comes out channels-last when its
    features are (what the fusion's convolutions read; else they reorder it first).

    The one-channel coarse volume is the same memory in either layout; only its strides say
    which, and the concatenation follows the strides of its inputs. Same values.
    """

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        n = features.shape[0]
        last_features = self.layers(features.reshape(n, self.grid_channels, 2, 2, 2))
        coarse = self.head(last_features)
        if last_features.is_contiguous(memory_format=torch.channels_last_3d) and coarse.is_contiguous():
            d, h, w = coarse.shape[2:]
            coarse = coarse.as_strided(coarse.shape, (d * h * w, 1, h * w, w, 1))  # one channel: a view
        context = torch.cat((last_features, coarse.to(last_features.dtype)), dim=1)
        return coarse, context


def use_channels_last_context(model: nn.Module) -> int:
    """Make every plain :class:`~p2v.models.decoder.Decoder` a :class:`ChannelsLastContextDecoder`; in place."""
    n = 0
    for m in model.modules():
        if type(m) is Decoder:
            m.__class__ = ChannelsLastContextDecoder
            n += 1
    return n


def use_gemm_conv_transpose(model: nn.Module, min_weights: int = 1 << 20) -> int:
    """Replace each ConvTranspose3d with at least ``min_weights`` weights by a :class:`GemmConvTranspose3d`.

    In place; returns how many were replaced. Only big-weight layers are worth it (the
    re-layout cost grows with the weights); the module falls back to the convolution for
    inputs larger than 2³.
    """
    n = 0
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            plain = isinstance(child, nn.ConvTranspose3d) and child.groups == 1 and tuple(child.dilation) == (1, 1, 1)
            if plain and not any(child.output_padding) and child.weight.numel() >= min_weights:
                setattr(module, name, GemmConvTranspose3d(child))
                n += 1
    return n


def cast_weights(model: nn.Module, dtype: torch.dtype = torch.bfloat16) -> int:
    """Store convolution and linear weights (and biases) in ``dtype``, in place; returns how many layers.

    Only for use under ``torch.autocast(dtype=dtype)`` (see the module docstring).
    """
    n = 0
    for m in model.modules():
        if isinstance(m, _CONVS + _TRANSPOSED + (nn.Linear,)):
            for p in (m.weight, m.bias):
                if p is not None:
                    p.data = p.data.to(dtype)
            n += 1
    return n


class MkldnnConv3d(nn.Conv3d):
    """A :class:`torch.nn.Conv3d` that runs oneDNN's convolution on the CPU whatever the input's size.

    PyTorch's CPU backend choice sends a 3-D convolution with a 3³ kernel and one sample of
    few channels (``N·C·D·H <= 20480``: 16 channels at 32³, 32 at 16³, 64 at 8³) to its
    native ``slow_conv3d``, which on the calibrated route's batch-1 3-D U-Net and per-view
    block is 7–14× slower than oneDNN (1 × 16 × 32³, 16 -> 16, one thread: 47–97 ms against
    7 ms). Same result up to rounding. Under CPU autocast the input is cast to the weights'
    dtype (:func:`cast_weights` stores them in bf16), as the autocast convolution would. Other
    devices, and zero-padding-free modes, go through the module's usual forward.
    """

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type != "cpu" or self.padding_mode != "zeros" or isinstance(self.padding, str):
            return super().forward(x)
        w, b = self.weight, self.bias
        if torch.is_autocast_enabled("cpu"):
            dtype = torch.get_autocast_dtype("cpu")
            x, w = x.to(dtype), w.to(dtype)
            b = b.to(dtype) if b is not None else None
        elif x.dtype != w.dtype:
            x = x.to(w.dtype)
        if x.dtype not in (torch.float32, torch.bfloat16) or (x.dtype == torch.bfloat16 and not _mkldnn_bf16()):
            return self._conv_forward(x, w, b)  # oneDNN has no such kernel here (bf16 needs AVX-512-BW or AVX-NE-CONVERT)
        return torch.mkldnn_convolution(x, w, b, list(self.padding), list(self.stride), list(self.dilation), self.groups)


@functools.lru_cache(maxsize=1)
def _mkldnn_bf16() -> bool:
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


class ShuffleConvTranspose3d(nn.Module):
    """A transposed 3-D convolution whose kernel equals its stride (no overlap: the 3-D U-Net's
    2³ stride-2 upsampling) as a 1³ convolution to ``C_out·k³`` channels through oneDNN and a
    shuffle of those channels into the ``k³`` sub-voxels.

    PyTorch runs such a layer on one object through its native ``slow_conv_transpose3d`` and
    returns it in NCDHW, so the concatenation with the channels-last skip connection after it
    is converted as well (32 channels at 32³: a 4 MB copy per call). Here the output is
    channels-last: the 1³ convolution's output channels are ordered ``(kd, kh, kw, C_out)``, so
    the shuffle is one permuting copy into channels-last memory. Same result up to rounding.
    """

    def __init__(self, conv: nn.ConvTranspose3d):
        super().__init__()
        self.kernel_size = tuple(conv.kernel_size)
        self.out_channels = conv.out_channels
        w = conv.weight.detach()  # (C_in, C_out, kd, kh, kw)
        mat = w.permute(2, 3, 4, 1, 0).reshape(-1, w.shape[0])  # (kd·kh·kw·C_out, C_in)
        self.conv = MkldnnConv3d(w.shape[0], mat.shape[0], 1, bias=conv.bias is not None)
        self.conv.weight = nn.Parameter(mat[:, :, None, None, None].contiguous(), requires_grad=False)
        if conv.bias is not None:
            self.conv.bias = nn.Parameter(conv.bias.detach().repeat(math.prod(self.kernel_size)), requires_grad=False)
        self.conv.to(w.device)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv(x.contiguous(memory_format=torch.channels_last_3d))
        n, _, d, h, w = y.shape
        (kd, kh, kw), c = self.kernel_size, self.out_channels
        cl = y.permute(0, 2, 3, 4, 1).reshape(n, d, h, w, kd, kh, kw, c)  # a view of channels-last memory
        out = cl.permute(0, 1, 4, 2, 5, 3, 6, 7).reshape(n, d * kd, h * kh, w * kw, c)  # the one copy
        return out.permute(0, 4, 1, 2, 3)  # (N, C, D, H, W) logical, channels-last memory


def _shuffle_form(conv: nn.ConvTranspose3d) -> bool:
    return (
        tuple(conv.kernel_size) == tuple(conv.stride)
        and tuple(conv.kernel_size) != (1, 1, 1)
        and tuple(conv.padding) == (0, 0, 0)
        and not any(conv.output_padding)
        and conv.groups == 1
        and tuple(conv.dilation) == (1, 1, 1)
        and conv.padding_mode == "zeros"
    )


def use_mkldnn_conv3d(model: nn.Module) -> int:
    """Make every plain Conv3d an :class:`MkldnnConv3d` (in place, same parameters); every 1³
    stride-1 transposed 3-D convolution (the decoder's head) the equivalent 1³ convolution; and
    every transposed one whose kernel equals its stride a :class:`ShuffleConvTranspose3d`. Returns how many."""
    n = 0
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if type(child) is nn.ConvTranspose3d and _shuffle_form(child):
                setattr(module, name, ShuffleConvTranspose3d(child))
                n += 1
            elif type(child) is nn.ConvTranspose3d and _pointwise(child):
                conv = MkldnnConv3d(child.in_channels, child.out_channels, 1, groups=1, bias=child.bias is not None)
                conv.weight = nn.Parameter(child.weight.detach().transpose(0, 1).contiguous(), requires_grad=False)
                if child.bias is not None:
                    conv.bias = nn.Parameter(child.bias.detach().clone(), requires_grad=False)
                setattr(module, name, conv.to(child.weight.device))
                n += 1
        if type(module) is nn.Conv3d:
            module.__class__ = MkldnnConv3d
            n += 1
    return n


def _pointwise(conv: nn.ConvTranspose3d) -> bool:
    return (
        tuple(conv.kernel_size) == (1, 1, 1)
        and tuple(conv.stride) == (1, 1, 1)
        and tuple(conv.padding) == (0, 0, 0)
        and not any(conv.output_padding)
        and conv.groups == 1
        and tuple(conv.dilation) == (1, 1, 1)
    )


def to_channels_last(model: nn.Module, conv2d: bool = True, conv3d: bool = True) -> nn.Module:
    """Channels-last weights for the 2-D (``conv2d``) and 3-D (``conv3d``) convolutions (in place).

    oneDNN runs the small-channel 3-D (transposed) convolutions of the decoder, fusion and
    refiner 2–3× faster in channels-last-3d than in NCDHW on the AVX-512 machine (backward
    included), 1.2× on the AVX2 one; the 2-D family differs between CPUs and between
    inference and training, so :mod:`p2v.cpu` chooses each (``choices().channels_last_*``).
    Activations follow the weights' layout. State dicts stay loadable either way. Training
    uses it too (``p2v.train`` re-exports it).
    """
    for m in model.modules():
        w = getattr(m, "weight", None)
        if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)) and w is not None and conv3d:
            w.data = w.data.contiguous(memory_format=torch.channels_last_3d)
        elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and w is not None and conv2d:
            w.data = w.data.contiguous(memory_format=torch.channels_last)
    return model


PREPARED = "p2v_inference"  # attribute set by prepare_for_inference: {"bf16": bool}


def bf16_supported(device: str | torch.device, training: bool = False) -> bool:
    """Whether bf16 runs here, for inference or ``training``: the measured choice of :mod:`p2v.cpu`
    for this CPU kind (a CUDA GPU: where it supports bf16), or what ``--precision`` /
    ``P2V_PRECISION`` force."""
    return use_bf16(device, "auto", training)


def is_prepared(model: nn.Module) -> bool:
    return getattr(model, PREPARED, None) is not None


def inference_model(
    model: nn.Module, device: str | torch.device = "cpu", bf16: bool | str = True, fast: bool = True
) -> nn.Module:
    """The fast inference form of ``model`` on ``device``.

    A prepared copy (:func:`prepare_for_inference` with this CPU's choices of :mod:`p2v.cpu`:
    layouts, fusion form, and bf16 where it pays); the original stays as it was. ``bf16``:
    True or ``"auto"`` (bf16 where the table says it pays, or as ``P2V_PRECISION`` forces),
    False or ``"fp32"``, ``"bf16"`` (forced, with a warning where it is slower), ``"int8"``
    (Pix2Vox++'s encoder in int8 also where the table does not choose it). A model that
    is already prepared is moved to ``device`` and returned as it is. ``fast=False``:
    ``model`` itself in eval mode on ``device``, unchanged (float32). Run the result under
    :func:`inference_autocast`.
    """
    device = torch.device(device)
    if is_prepared(model):
        return model.to(device)
    if not fast:
        return model.eval().to(device)
    was_training = model.training
    fast = copy.deepcopy(model.eval()).to(device)
    row = choices(device)
    half, int8 = use_bf16(device, bf16), use_int8(device, bf16)
    if half and not int8 and prefers_int8(model, device, bf16):
        half, int8 = False, True  # Pix2Vox++ 32³ on AMX: its int8 forms beat its bf16 path (p2v.cpu.int8_over_bf16)
    prepare_for_inference(
        fast,
        bf16=half,
        channels_last=(row.channels_last_2d_inference, row.channels_last_3d_inference),
        fusion_channel_block=row.fusion_channel_block,
    )
    if int8:
        if requested_precision(bf16) == "int8" or has_int8_scales(model):
            use_int8_encoder(fast, model)  # "auto": only a checkpoint with stored ranges (a calibration pass would cost more than it saves)
        # the other int8 forms where the checkpoint stores their ranges (scripts/calibrate_int8.py)
        for ranges, use in (
            (getattr(getattr(model, "fusion", None), "int8_ranges", None), use_int8_fusion),
            (getattr(model, "int8_conv3d_ranges", None), use_int8_conv3d),
            (getattr(model, "int8_decoder_ranges", None), use_int8_decoder),
        ):
            if ranges is not None:
                use(fast, ranges)
    model.train(was_training)
    return fast


def prefers_int8(model: nn.Module, device: str | torch.device = "cpu", precision: str | bool | None = "auto") -> bool:
    """Whether ``model``, a Pix2Vox++ whose checkpoint stores its int8 ranges, runs its int8 forms instead
    of bf16 on ``device`` (:func:`p2v.cpu.int8_over_bf16`: the row's resolutions, ``"auto"`` precision)."""
    from p2v.cpu import int8_over_bf16
    from p2v.models.pix2vox import Pix2VoxPP

    return isinstance(model, Pix2VoxPP) and has_int8_scales(model) and int8_over_bf16(device, model.config.resolution, precision)


def has_int8_form(model: nn.Module) -> bool:
    """Whether ``model`` has an image encoder that :mod:`p2v.models.quantized` can put in int8 (Pix2Vox++'s,
    or the calibrated route's ResNet stem)."""
    from p2v.models import quantized

    return quantized.has_int8_form(getattr(model, "encoder", None))


def has_int8_scales(model: nn.Module) -> bool:
    """Whether ``model``'s encoder carries the activation ranges of its int8 form (a checkpoint calibrated
    by ``scripts/calibrate_int8.py``, as the bundled Pix2Vox++/F is)."""
    return has_int8_form(model) and getattr(model.encoder, "int8_scales", None) is not None


def use_int8_encoder(fast: nn.Module, model: nn.Module) -> bool:
    """Replace the image encoder of ``fast`` (a prepared copy of ``model``) by the int8 form of ``model``'s
    (:func:`p2v.models.quantized.int8_encoder`, from the unprepared encoder: its BatchNorm is
    folded there); False, and nothing changed, where ``model`` has no int8 form."""
    if not has_int8_form(model):
        return False
    from p2v.models.quantized import int8_encoder

    was_training = model.encoder.training
    fast.encoder = int8_encoder(model.encoder.eval())
    model.encoder.train(was_training)
    getattr(fast, PREPARED)["int8_encoder"] = True
    for m in fast.modules():  # the decoder's big matrix product too (GemmConvTranspose3d.to_int8), where it runs in float32
        if isinstance(m, GemmConvTranspose3d) and m.weight_matrix.dtype == torch.float32:
            m.to_int8()
            getattr(fast, PREPARED)["int8_decoder_gemm"] = True
    return True


def use_int8_fusion(fast: nn.Module, ranges: dict) -> bool:
    """Run the scoring network of ``fast``'s multi-scale context fusion in int8
    (:class:`p2v.models.quantized.Int8FusionScore`, from the activation ranges a checkpoint stores:
    ``scripts/calibrate_int8.py``); False, and nothing changed, where ``fast`` has no such fusion or
    this PyTorch has no oneDNN quantized engine."""
    from p2v.models.quantized import Int8FusionScore

    fusion = getattr(fast, "fusion", None)
    if not isinstance(fusion, FastMultiScaleContextFusion):
        return False
    return _use_onednn_int8(fast, ranges, lambda f, r: setattr(fusion, "int8", Int8FusionScore(fusion, r)), "int8_fusion")


def _use_onednn_int8(fast: nn.Module, ranges: dict, replace, flag: str) -> bool:
    """``replace(fast, ranges)`` (a :mod:`p2v.models.quantized` replacement) and ``flag`` in ``fast``'s
    preparation record; False, and nothing changed, where this PyTorch has no oneDNN quantized engine."""
    from p2v.models.quantized import FUSION_ENGINE

    if FUSION_ENGINE not in torch.backends.quantized.supported_engines:
        return False
    replace(fast, ranges)
    getattr(fast, PREPARED)[flag] = True
    return True


def use_int8_conv3d(fast: nn.Module, ranges: dict) -> bool:
    """Run the calibrated route's 3³ convolutions (per-view block, 3-D U-Net) of ``fast`` in int8
    (:class:`p2v.models.quantized.Int8Conv3d`, from the ranges a checkpoint stores:
    ``scripts/calibrate_int8.py --route calibrated``); False, and nothing changed, where this PyTorch
    has no oneDNN quantized engine."""
    from p2v.models import quantized as Q

    return _use_onednn_int8(fast, ranges, Q.use_int8_conv3d, "int8_conv3d")


def use_int8_decoder(fast: nn.Module, ranges: dict) -> bool:
    """Run Pix2Vox++'s decoder's transposed convolutions of ``fast`` in int8
    (:class:`p2v.models.quantized.Int8ConvTranspose3d`, from the ranges a checkpoint stores:
    ``scripts/calibrate_int8.py``); False, and nothing changed, where this PyTorch has no oneDNN
    quantized engine."""
    from p2v.models import quantized as Q

    return _use_onednn_int8(fast, ranges, Q.use_int8_decoder, "int8_decoder")


def inference_autocast(model: nn.Module, device: str | torch.device = "cpu"):
    """bf16 autocast when ``model`` was prepared with bf16 weights, else a no-op context."""
    info = getattr(model, PREPARED, None)
    if not info or not info["bf16"]:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


class VolumeOnly(nn.Module):
    """Wraps a model so that it returns its output's ``volume`` tensor (what ``torch.compile`` traces)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args: Tensor) -> Tensor:
        return self.model(*args).volume


def compile_for_inference(model: nn.Module, mode: str | None = None) -> nn.Module:
    """``torch.compile`` (inductor, weight freezing: constant-folded, prepacked weights) of a
    prepared model; the result returns the occupancy volume tensor.

    Each new input shape (view count) compiles anew: tens of seconds cold, a few seconds with
    inductor's on-disk cache. It pays off for a long-running service that sees the same view
    counts many times (``scripts/bench.py --compile`` measures both), not for one
    reconstruction or one evaluation run. Call it under ``torch.inference_mode()``.
    """
    import torch._inductor.config as inductor_config

    if not is_prepared(model):
        raise ValueError("compile_for_inference expects a model from prepare_for_inference or inference_model")
    inductor_config.freezing = True
    compiled = torch.compile(VolumeOnly(model), mode=mode, dynamic=False)
    setattr(compiled, PREPARED, getattr(model, PREPARED))
    return compiled


def prepare_for_inference(
    model: nn.Module,
    bf16: bool = False,
    fold: bool = True,
    channels_last: bool | tuple[bool, bool] = True,
    gemm_deconv: bool = True,
    fast_fusion: bool = True,
    fusion_channel_block: int | None = None,
) -> nn.Module:
    """Eval mode, max pooling before ReLU, BatchNorm folded, channels-last, bf16 weights when ``bf16``, big transposed
    convolutions as matrix products (``gemm_deconv``), the concatenation-free multi-scale
    context-aware fusion (``fast_fusion``, needs ``fold``), 3-D convolutions always through
    oneDNN (:class:`MkldnnConv3d`); in place.

    ``channels_last``: both convolution families, or ``(conv2d, conv3d)``.
    ``fusion_channel_block``: see :class:`FastMultiScaleContextFusion` (None: this CPU's
    choice, :attr:`p2v.cpu.CpuChoices.fusion_channel_block`). Run the result under
    ``torch.inference_mode()`` and, when ``bf16``, under
    ``torch.autocast(device_type, dtype=torch.bfloat16)``.
    """
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    setattr(model, PREPARED, {"bf16": bool(bf16)})
    pool_before_relu(model)
    if fold:
        fold_batchnorm(model)
        if fast_fusion:
            if fusion_channel_block is None:
                param = next(model.parameters(), None)
                fusion_channel_block = choices(param.device if param is not None else None).fusion_channel_block
            use_fast_fusion(model, fusion_channel_block)
    use_mkldnn_conv3d(model)
    if bf16:
        cast_weights(model, torch.bfloat16)
    cl2d, cl3d = (channels_last, channels_last) if isinstance(channels_last, bool) else channels_last
    to_channels_last(model, cl2d, cl3d)
    use_channels_last_context(model)
    if gemm_deconv:
        use_gemm_conv_transpose(model)
    return model


__all__ = [
    "ChannelsLastContextDecoder",
    "FastMultiScaleContextFusion",
    "GemmConvTranspose3d",
    "MkldnnConv3d",
    "ShuffleConvTranspose3d",
    "bf16_supported",
    "cast_weights",
    "compile_for_inference",
    "fold_batchnorm",
    "inference_autocast",
    "inference_model",
    "is_prepared",
    "pool_before_relu",
    "prepare_for_inference",
    "to_channels_last",
    "use_channels_last_context",
    "use_fast_fusion",
    "has_int8_form",
    "has_int8_scales",
    "use_gemm_conv_transpose",
    "use_int8_encoder",
    "use_int8_conv3d",
    "use_int8_decoder",
    "use_int8_fusion",
    "use_mkldnn_conv3d",
]
