"""Fusion of per-view 3D grids into one: multi-scale context-aware (mctx), context-aware (ctx), average.

One interface for all three, so that the calibrated route (``lsm_fusion``) fuses its
unprojected feature grids with the very same modules that Pix2Vox++ uses on coarse volumes::

    fused, weights = fusion(context, values, views)
    # context (N·V, Cc, D, H, W): what the scoring network looks at, one per view
    # values  (N·V, Cv, D, H, W): what is averaged (coarse volumes, Cv = 1, or feature grids)
    # fused   (N, Cv, D, H, W);  weights (N, V, 1, D, H, W), summing to 1 over V per voxel

Views are folded into the batch dimension, sample-major (row ``n·V + v`` is view ``v`` of
sample ``n``). The scoring network scores each view on its own with shared weights; the
softmax over views then makes the result independent of the order of the views.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn


def _split_views(x: Tensor, views: int) -> Tensor:
    """(N·V, C, ...) -> (N, V, C, ...)."""
    if views < 1 or x.shape[0] % views:
        raise ValueError(f"batch of {x.shape[0]} is not a whole number of samples of {views} views")
    return x.reshape(x.shape[0] // views, views, *x.shape[1:])


def _check(context: Tensor, values: Tensor) -> None:
    if context.shape[0] != values.shape[0] or context.shape[2:] != values.shape[2:]:
        raise ValueError(f"context {tuple(context.shape)} and values {tuple(values.shape)} must agree in batch and grid size")


def conv3d_bn_lrelu(in_channels: int, out_channels: int) -> nn.Sequential:
    """Conv3d 3³ p1 + BN3d + LeakyReLU(0.2): the unit of both scoring networks."""
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, kernel_size=3, padding=1),
        nn.BatchNorm3d(out_channels),
        nn.LeakyReLU(0.2, inplace=True),
    )


class _ScoredFusion(nn.Module):
    """Softmax over views of per-view scores, then the weighted sum of the values."""

    def __init__(self, clamp: bool):
        super().__init__()
        # Clamp the fused values to [0, 1]: meant for probabilities (the official Pix2Vox
        # merger clamps); a convex combination of probabilities only leaves [0, 1] by rounding.
        self.clamp = clamp

    def score(self, context: Tensor) -> Tensor:
        """(N·V, Cc, D, H, W) -> raw scores m_r (N·V, 1, D, H, W), before the softmax over views."""
        raise NotImplementedError

    def forward(self, context: Tensor, values: Tensor, views: int) -> tuple[Tensor, Tensor]:
        """Fuse ``views`` views per sample; see the module docstring for shapes."""
        _check(context, values)
        scores = _split_views(self.score(context), views)  # (N, V, 1, D, H, W)
        # Softmax in float32: under bf16 autocast the scores of many views would lose mass.
        weights = torch.softmax(scores.float(), dim=1).to(values.dtype)
        fused = (weights * _split_views(values, views)).sum(dim=1)  # s_r broadcasts over Cv
        if self.clamp:
            fused = fused.clamp(0.0, 1.0)
        return fused, weights


class MultiScaleContextFusion(_ScoredFusion):
    """The multi-scale context-aware fusion of Pix2Vox++ ("mctx").

    Context scoring network (paper): five Conv3d 3³ p1, each + BN3d + LeakyReLU(0.2); the
    first four have ``hidden`` (= 9) output channels, their four feature maps are
    concatenated (multi-scale: shallow layers keep details, deep ones see more context) and
    fed to the fifth, which gives one score channel. Scores are normalised by a softmax over
    views and the fused volume is ``v^f = Σ_r s_r v^c_r``.

    Args:
        context_channels: channels of the context (9: decoder's last features 8 + volume 1).
        hidden: channels of the first four layers (9 in the paper).
        clamp: clamp the fused values to [0, 1] (for probabilities).
    """

    def __init__(self, context_channels: int = 9, hidden: int = 9, clamp: bool = False):
        super().__init__(clamp)
        self.layers = nn.ModuleList([conv3d_bn_lrelu(context_channels if i == 0 else hidden, hidden) for i in range(4)])
        self.score_layer = conv3d_bn_lrelu(4 * hidden, 1)

    def score(self, context: Tensor) -> Tensor:
        feats = []
        x = context
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return self.score_layer(torch.cat(feats, dim=1))


class ContextFusion(_ScoredFusion):
    """The context-aware fusion of Pix2Vox v1 ("ctx", the paper's ablation).

    Conv3d 3³ p1 with 9 -> 16 -> 8 -> 4 -> 2 -> 1 channels, each + BN3d + LeakyReLU(0.2),
    applied in sequence (no multi-scale concatenation); softmax over views; weighted sum.

    Args:
        context_channels: channels of the context (9 for Pix2Vox++).
        clamp: clamp the fused values to [0, 1], as the official merger does.
    """

    def __init__(self, context_channels: int = 9, clamp: bool = False):
        super().__init__(clamp)
        widths = (context_channels, 16, 8, 4, 2, 1)
        self.layers = nn.Sequential(*[conv3d_bn_lrelu(a, b) for a, b in itertools.pairwise(widths)])

    def score(self, context: Tensor) -> Tensor:
        return self.layers(context)


class AverageFusion(nn.Module):
    """Mean over views ("avg", the paper's ablation); weights are 1/V everywhere, no parameters."""

    def __init__(self, clamp: bool = False):
        super().__init__()
        self.clamp = clamp  # accepted for a uniform interface; a mean of probabilities stays in [0, 1]

    def forward(self, context: Tensor, values: Tensor, views: int) -> tuple[Tensor, Tensor]:
        """Same shapes as the other fusions; ``context`` is only checked, not used."""
        _check(context, values)
        per_view = _split_views(values, views)
        fused = per_view.mean(dim=1)
        # An expanded view: V weights per voxel without allocating them.
        weights = values.new_full((1, 1, 1, 1, 1, 1), 1.0 / views).expand(per_view.shape[0], views, 1, *per_view.shape[3:])
        return fused, weights


FUSIONS: dict[str, type[nn.Module]] = {
    "mctx": MultiScaleContextFusion,
    "ctx": ContextFusion,
    "avg": AverageFusion,
}


def make_fusion(name: str, context_channels: int = 9, clamp: bool = False) -> nn.Module:
    """The fusion module called ``name`` (``"mctx"``, ``"ctx"`` or ``"avg"``)."""
    if name not in FUSIONS:
        raise ValueError(f"unknown fusion {name!r}; expected one of {sorted(FUSIONS)}")
    if name == "avg":
        return AverageFusion(clamp=clamp)
    return FUSIONS[name](context_channels=context_channels, clamp=clamp)
