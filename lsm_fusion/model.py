"""The calibrated route: LSM (Kar et al. 2017) with a selectable fusion of the views.

Pipeline, for ``B`` samples of ``V`` views (views folded into the batch everywhere)::

    images (B·V, 3, 224, 224) --ImageUNet/ResNetStem--> features (B·V, 32, 112, 112)
      --unproject_features(K, R, t, grid)--> per-view grids (B·V, 32 + depth + validity, R³)
      --per-view 3D block (shared, 2 × Conv3d 3³)--> per-view feature grids (B·V, 32, R³)
      --fusion over views--> fused feature grid (B, 32, R³)
      --UNet3d--> occupancy logits (B, R, R, R)

What is fused, and why: the **per-view feature grids** (not coarse occupancy volumes, as
in Pix2Vox++). LSM fuses features, before its 3D U-Net, and the paper's LSM-Ctx-Fusion is
"LSM with its recurrent fusion replaced by the multi-scale context-aware fusion". Fusing
features at this one place keeps the input of the 3D U-Net the same kind of tensor
(32 channels at R³) for all fusions, so a comparison of ``gru`` / ``avg`` / ``mctx`` changes
the fusion and nothing else. The per-view 3D block runs for every fusion for the same
reason; it lets the scoring network of ``mctx`` (and the GRU's gates) look at local 3D
context rather than at single unprojected samples.

* ``gru``: LSM's 3D conv-GRU over the views in input order (order-dependent; the baseline).
* ``avg``: mean over views (:class:`p2v.models.fusion.AverageFusion`).
* ``mctx``: Pix2Vox++'s multi-scale context-aware fusion, the same module as the
  uncalibrated route (:class:`p2v.models.fusion.MultiScaleContextFusion`); each view's
  feature grid is both the context that is scored and the value that is averaged.
* ``ctx``: Pix2Vox v1's context-aware fusion (the paper's ablation), likewise.

Voxels are placed per sample by the grid of its voxel file (``grid_translate``,
``grid_scale``: the binvox header), in the cameras' world frame (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from calib.hull import footprint_samples, grid_center_and_voxel, silhouette_fill
from lsm_fusion.gru import ConvGRU3d
from lsm_fusion.unet2d import build_image_encoder
from lsm_fusion.unet3d import UNet3d, conv3d_bn_relu
from lsm_fusion.unproject import grid_centers, unproject_features
from p2v.models.fusion import AverageFusion, ContextFusion, MultiScaleContextFusion

ENCODERS: tuple[str, ...] = ("unet", "resnet")
FUSIONS: tuple[str, ...] = ("gru", "avg", "mctx", "ctx")
RESOLUTIONS: tuple[int, ...] = (32, 64)


@dataclass(frozen=True)
class LSMConfig:
    """Configuration of :class:`LSMFusionNet`.

    Attributes:
        encoder: ``"unet"`` (LSM's 2D U-Net) or ``"resnet"`` (Pix2Vox++'s ResNet-18 stem).
        feature_channels: channels of the 2D feature maps (LSM: 32).
        fusion: ``"gru"`` (LSM), ``"avg"``, ``"mctx"`` (LSM-Ctx-Fusion) or ``"ctx"``.
        resolution: voxels per side of the output, 32 or 64.
        image_size: side of the square input images in pixels (224); the encoders output
            half of it.
        depth_channel: append the voxel's relative camera depth to the unprojected features.
        validity_channel: append the in-front-and-inside-the-image mask.
        grid_channels: channels of the per-view feature grids, the fused grid and the GRU
            hidden state.
        unet3d_channels: channels per level of the 3D U-Net; ``None`` = ``(32, 64, 128)`` at
            32³ (coarsest 8³), ``(32, 64, 128, 256)`` at 64³ (coarsest 8³ too).
        mctx_hidden: channels of the first four layers of the mctx scoring network (9).
        silhouette_input: the views' silhouettes as input: a fourth channel of the image
            encoder, and per view the silhouette sampled at each voxel's projection as one
            more unprojected channel (after depth and validity).
        hull_input: the soft visual hull of the silhouettes (:mod:`calib.hull`: the mean
            and the product over views of the sampled silhouettes) as two more channels of
            the 3D U-Net's input and, through a 1×1×1 convolution that starts at zero, added
            to its logits: carving is where the network starts, not what it must learn.
        prior_input: the uncalibrated route's reconstruction (Pix2Vox++, in the grid's frame)
            as one more input channel of the 3D U-Net and of that skip; absent (all zeros,
            "no opinion") when not given, so one model serves with and without it.
        hull_footprint: sample the silhouettes grown by half a voxel's footprint
            (:func:`calib.hull.dilate_to_footprint`): a voxel counts as inside a silhouette
            when its projection touches it, so thin parts and rims survive the hull.
        hull_levels: more samplings of each view's silhouette, the mask grown by these fractions
            of a voxel's image footprint (0: the mask as it is; the main sampling is at 0.5 with
            ``hull_footprint``, else 0): with ``silhouette_input`` one more unprojected channel
            each, with ``hull_input`` their product over views one more 3D U-Net input (and skip)
            channel each. Sub-voxel evidence the touching hull throws away: on thin shapes at 8
            views carving at a quarter footprint is 0.08 IoU above carving at half. Appended
            after every other channel, so a model trained without them loads with them at zero.
        prior_gate: with ``prior_input`` and ``hull_input``: a sample's prior is used only when
            at least this fraction of its occupancy mass lies inside the visual hull (the
            product of the sampled silhouettes); below it the prior contradicts the
            silhouettes (an object unlike the categories Pix2Vox++ learnt) and the sample is
            reconstructed as without one. 0 (the default) always uses it. An inference
            choice: the model is trained with the prior dropped at random, so both modes are
            trained.
        prior_blend: with ``prior_input``: per view count, the prior's weight ``w`` in an average
            of the output with the prior where the prior is used, ``(1 − w)·σ(logits) + w·prior``
            (``w = prior_blend[min(V, len) − 1]`` for ``V`` views); ``()`` (the default): the
            network's output as it is. An inference choice, as the gate (chosen on validation
            data by ``scripts/bench_prior_gate.py``): where the silhouettes say little (one or two
            views) the two reconstructions' errors differ, and their average beats either.
        prior_blend_logit: with ``prior_input``: per view count, the prior's weight ``w`` in an
            average of *logits* instead, ``σ((1 − w)·logit(σ(logits)) + w·logit(prior))`` (a weighted
            geometric mean of the odds: where both are confident it stays confident, where they
            disagree it follows the surer one), on the same samples as ``prior_blend``; at each view
            count at most one of the two is non-zero. ``()`` (the default): none. Chosen with
            ``prior_blend`` by ``scripts/bench_prior_gate.py``. Probabilities are clamped to
            ``[1e-4, 1 − 1e-4]`` first.
        aligned_prior_blend_logit: with ``prior_input``: where the cameras were found by aligning
            this very prior to the silhouettes (:meth:`LSMFusionNet.forward`'s ``gate_prior=False``:
            shape-prior poses), the prior's weight in the average of logits is at least this, at
            every view count: the prior agrees with those cameras by construction, while their
            errors misplace what the views unproject. 0 (the default): ``prior_blend_logit`` as
            with any cameras. An inference choice, made on validation data (the training data's
            validation split, 54 objects, shape-prior poses: IoU@0.3 rises with the weight up to
            0.6–0.7 at 2–8 views and is flat within 0.001 there).
        hull_blend: with masks: per view count, the weight ``w`` of the visual hull carved at
            ``hull_blend_level`` in an average with the output, ``(1 − w)·output + w·hull``, for
            the samples whose output was not averaged with the prior (no prior, prior gated out or
            below ``prior_blend_containment``): objects unlike the categories Pix2Vox++ learnt,
            where the silhouettes of many views are better evidence than what the network
            learnt. ``()`` (the default): none. An inference choice, chosen on validation data
            with the gate by ``scripts/bench_prior_gate.py``.
        hull_blend_level: the fraction of a voxel's image footprint the silhouettes are grown by
            for that hull (0.25: between centre carving, which loses thin parts, and the touching
            hull, which is fat by half a voxel all round).
        prior_blend_containment: ... only for samples whose prior has at least this
            containment (the fraction of its mass inside the visual hull; needs ``hull_input``):
            a prior that fits the silhouettes well is one of an object like those Pix2Vox++
            learnt; 0: wherever the prior is used.
        hull_clip: with masks: per view count, the weight ``c`` of the visual hull as a factor of the
            output, ``output·(1 − c + c·hull)``, the last step (after both averages), for every
            sample; ``hull`` is the product over views of the main silhouette samples (with
            ``hull_footprint`` the touching hull, which contains the voxelised object where
            masks and cameras are right). Takes out what no silhouette allows: the prior's mass
            outside them above all (at one and two views, where the prior's weight is high).
            ``()`` (the default): none. An inference choice, chosen last by
            ``scripts/bench_prior_gate.py``; a factor, so it commutes with both averages.
        silhouette_fill: with masks: per view count, whether the output is made to explain every
            silhouette, the very last step (:func:`calib.hull.silhouette_fill`): on each ray of a
            silhouette pixel that passes through no voxel at :data:`FILL_THRESHOLD` or above, the
            likeliest voxel inside the hull (the touching one with ``hull_footprint``) is raised to
            :data:`FILL_VALUE`. The other half of the hull's condition (``hull_clip`` takes out
            what no silhouette allows; this puts in what every silhouette demands): thin parts the
            network misses but the silhouettes show. ``()`` (the default): never. An inference
            choice, with ``hull_clip`` by ``scripts/bench_prior_gate.py``.
        prior_views: the prior is Pix2Vox++'s reconstruction from at most this many of the views,
            evenly spaced in their order (:func:`p2v.routes.prior_view_indices`; 0: all of them),
            where it is computed for this model alone (``p2v eval``, the benchmarks). Pix2Vox++
            costs about as much per view as the calibrated model does, and the prior's share of
            the output shrinks with the views: from 3 of 8 views IoU moves by at most 0.001.
            Where the uncalibrated result is computed anyway (``p2v compare``, ``--poses
            shape``), that result, from all views, is the prior.
    """

    encoder: str = "unet"
    feature_channels: int = 32
    fusion: str = "gru"
    resolution: int = 32
    image_size: int = 224
    depth_channel: bool = True
    validity_channel: bool = True
    grid_channels: int = 32
    unet3d_channels: tuple[int, ...] | None = None
    mctx_hidden: int = 9
    silhouette_input: bool = False
    hull_input: bool = False
    prior_input: bool = False
    hull_footprint: bool = False
    hull_levels: tuple[float, ...] = ()
    prior_gate: float = 0.0
    prior_blend: tuple[float, ...] = ()
    prior_blend_containment: float = 0.0
    hull_blend: tuple[float, ...] = ()
    prior_blend_logit: tuple[float, ...] = ()
    aligned_prior_blend_logit: float = 0.0
    hull_blend_level: float = 0.25
    prior_views: int = 0
    hull_clip: tuple[float, ...] = ()
    silhouette_fill: tuple[bool, ...] = ()

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.resolution not in RESOLUTIONS:
            raise ValueError(f"resolution must be one of {RESOLUTIONS}, got {self.resolution}")
        if self.image_size <= 0 or self.image_size % 16:
            raise ValueError(f"image_size must be a positive multiple of 16, got {self.image_size}")
        if not 0.0 <= self.prior_gate <= 1.0:
            raise ValueError(f"prior_gate must be in [0, 1], got {self.prior_gate}")
        if self.prior_gate > 0 and not (self.prior_input and self.hull_input):
            raise ValueError("prior_gate needs prior_input and hull_input")
        if self.unet3d_channels is not None:
            object.__setattr__(self, "unet3d_channels", tuple(int(c) for c in self.unet3d_channels))
        self._fractions("hull_levels", "hull_levels", self.needs_masks, "silhouette_input or hull_input")
        self._fractions("prior_blend", "prior_blend weights", self.prior_input, "prior_input")
        self._fractions("prior_blend_logit", "prior_blend_logit weights", self.prior_input, "prior_input")
        for v in range(1, max(len(self.prior_blend), len(self.prior_blend_logit)) + 1):
            if self.blend_weight(v) > 0 and self.blend_logit_weight(v) > 0:
                raise ValueError(f"prior_blend and prior_blend_logit are both non-zero at {v} views: one average per view count")
        if not 0.0 <= self.aligned_prior_blend_logit <= 1.0:
            raise ValueError(f"aligned_prior_blend_logit must be in [0, 1], got {self.aligned_prior_blend_logit}")
        if self.aligned_prior_blend_logit > 0 and not self.prior_input:
            raise ValueError("aligned_prior_blend_logit needs prior_input")
        if not 0.0 <= self.prior_blend_containment <= 1.0:
            raise ValueError(f"prior_blend_containment must be in [0, 1], got {self.prior_blend_containment}")
        if self.prior_blend_containment > 0 and not self.hull_input:
            raise ValueError("prior_blend_containment needs hull_input")
        self._fractions("hull_blend", "hull_blend weights", self.needs_masks, "silhouette_input or hull_input (the model takes masks)")
        if not 0.0 <= self.hull_blend_level <= 1.0:
            raise ValueError(f"hull_blend_level must be in [0, 1], got {self.hull_blend_level}")
        self._fractions("hull_clip", "hull_clip weights", self.needs_masks, "silhouette_input or hull_input (the model takes masks)")
        if any(x not in (0, 1) for x in self.silhouette_fill):
            raise ValueError(f"silhouette_fill must be true/false per view count, got {list(self.silhouette_fill)}")
        object.__setattr__(self, "silhouette_fill", tuple(bool(x) for x in self.silhouette_fill))
        if self.silhouette_fill and not self.needs_masks:
            raise ValueError("silhouette_fill needs silhouette_input or hull_input (the model takes masks)")
        if int(self.prior_views) != self.prior_views or self.prior_views < 0 or (self.prior_views and not self.prior_input):
            raise ValueError(f"prior_views must be a whole number >= 0 (0: all views), and needs prior_input; got {self.prior_views}")
        object.__setattr__(self, "prior_views", int(self.prior_views))

    def _fractions(self, name: str, what: str, allowed: bool, needs: str) -> None:
        """Store field ``name`` as a tuple of floats, each in [0, 1], non-empty only where ``allowed``."""
        values = tuple(float(x) for x in getattr(self, name))
        object.__setattr__(self, name, values)
        if any(not 0.0 <= x <= 1.0 for x in values):
            raise ValueError(f"{what} must be in [0, 1], got {list(values)}")
        if values and not allowed:
            raise ValueError(f"{name} needs {needs}")

    @staticmethod
    def _at_views(weights: tuple[float, ...], views: int) -> float:
        """``weights[min(views, len) − 1]``: per view count, the last for every count beyond; 0 without."""
        return weights[min(views, len(weights)) - 1] if weights else 0.0

    def blend_weight(self, views: int) -> float:
        """The prior's weight in the output at ``views`` views (``prior_blend``; 0 without)."""
        return self._at_views(self.prior_blend, views)

    def blend_logit_weight(self, views: int, aligned: bool = False) -> float:
        """The prior's weight in the average of logits at ``views`` views (``prior_blend_logit``; 0 without);
        ``aligned``: the cameras come from aligning the prior (at least ``aligned_prior_blend_logit``)."""
        w = self._at_views(self.prior_blend_logit, views)
        return max(w, self.aligned_prior_blend_logit) if aligned else w

    def hull_clip_weight(self, views: int) -> float:
        """``c`` of ``hull_clip`` for ``views`` views (0 without one)."""
        return self._at_views(self.hull_clip, views)

    def fills(self, views: int) -> bool:
        """Whether the output is made to explain every silhouette at ``views`` views (``silhouette_fill``)."""
        return bool(self._at_views(self.silhouette_fill, views))

    def hull_blend_weight(self, views: int) -> float:
        """The hull's weight in the output at ``views`` views (``hull_blend``; 0 without)."""
        return self._at_views(self.hull_blend, views)

    @property
    def levels3d(self) -> tuple[int, ...]:
        """The 3D U-Net's channels per level, with the default resolved."""
        if self.unet3d_channels is not None:
            return self.unet3d_channels
        return (32, 64, 128) if self.resolution == 32 else (32, 64, 128, 256)

    @property
    def unprojected_channels(self) -> int:
        """Channels of one view's unprojected grid: features + depth + validity."""
        silhouettes = (1 + len(self.hull_levels)) * int(self.silhouette_input)
        return self.feature_channels + int(self.depth_channel) + int(self.validity_channel) + silhouettes

    @property
    def grid_extras(self) -> int:
        """Channels added to the fused grid before the 3D U-Net: soft hull, hull, prior, the hulls of ``hull_levels``."""
        return (2 + len(self.hull_levels)) * int(self.hull_input) + int(self.prior_input)

    @property
    def needs_masks(self) -> bool:
        return self.silhouette_input or self.hull_input

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["unet3d_channels"] is not None:
            d["unet3d_channels"] = list(d["unet3d_channels"])
        d["prior_blend"] = list(d["prior_blend"])
        d["hull_levels"] = list(d["hull_levels"])
        d["hull_blend"] = list(d["hull_blend"])
        d["silhouette_fill"] = list(d["silhouette_fill"])
        return d

    @staticmethod
    def from_dict(d: dict) -> "LSMConfig":
        known = {f.name for f in fields(LSMConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown LSMConfig keys: {', '.join(unknown)}")
        return LSMConfig(**d)


INFERENCE_CHOICES = (
    "prior_gate", "prior_blend", "prior_blend_containment", "hull_blend", "prior_blend_logit", "aligned_prior_blend_logit",
    "hull_blend_level", "prior_views", "hull_clip", "silhouette_fill",
)
"""The :class:`LSMConfig` fields chosen after training (``scripts/bench_prior_gate.py``): how the
network's output is combined with the prior and the hull. The weights do not depend on them."""

FILL_THRESHOLD = 0.3  # silhouette_fill: the occupancy threshold reconstructions are read at (p2v reconstruct's default)
FILL_VALUE = 0.5  # silhouette_fill: what a voxel a silhouette demands is raised to
_LOGIT_EPS = 1e-4  # probabilities clamped to [eps, 1 - eps] before an average of logits (prior_blend_logit)


def prior_containment(prior: Tensor, hull: Tensor) -> Tensor:
    """``(B,)``: the fraction of each prior's occupancy mass (``(B, R, R, R)`` probabilities) inside
    ``hull`` (``(B, R, R, R)`` in [0, 1], the visual hull of the silhouettes).

    The true object lies inside its visual hull (with footprint sampling, up to a few per
    cent of its voxels), so a prior that puts much of its mass outside contradicts the
    silhouettes. 1 for an empty prior.
    """
    p = prior.float().clamp(0, 1)
    mass = p.flatten(1).sum(1)
    inside = (p * hull.float()).flatten(1).sum(1)
    return torch.where(mass > 0, inside / mass.clamp_min(1e-6), torch.ones_like(mass))


@dataclass
class LSMOutput:
    """What :class:`LSMFusionNet` returns.

    Attributes:
        logits: ``(B, R, R, R)`` occupancy logits, ``[x, y, z]``.
        volume: ``(B, R, R, R)`` occupancy probabilities, ``sigmoid(logits)``.
        weights: ``(B, V, 1, R, R, R)`` per-voxel view weights of ``mctx``/``ctx`` (sum 1
            over V), ``None`` for ``gru`` and ``avg``.
        prior_used: ``(B,)`` bool, whether each sample's prior entered (``prior_input``:
            given and not gated out, ``LSMConfig.prior_gate``); ``None`` otherwise.
        prior_containment: ``(B,)`` the fraction of each prior's occupancy mass inside the
            visual hull (``prior_input`` with ``hull_input`` and a prior given); ``None`` otherwise.
        prior_blended: ``(B,)`` bool, whether each sample's output was averaged with its prior
            (``LSMConfig.prior_blend``); ``None`` where no weight applies.
        hull_blended: ``(B,)`` bool, whether each sample's output was averaged with the visual
            hull (``LSMConfig.hull_blend``); ``None`` where no weight applies.
        hull_clip: the weight ``c`` of ``LSMConfig.hull_clip`` the output was multiplied with the hull
            at (0: not).
        filled: ``(B,)`` the number of voxels ``LSMConfig.silhouette_fill`` raised so that the output
            explains every silhouette; ``None`` where it does not apply.
    """

    logits: Tensor
    volume: Tensor
    weights: Tensor | None
    prior_used: Tensor | None = None
    prior_containment: Tensor | None = None
    prior_blended: Tensor | None = None
    hull_blended: Tensor | None = None
    hull_clip: float = 0.0
    filled: Tensor | None = None


class LSMFusionNet(nn.Module):
    """LSM with a selectable fusion; see the module docstring for the pipeline."""

    # What a stage with ``freeze_encoder_decoder`` freezes: the per-view part, up to the
    # fused grid (a fine-tuning of the 3D U-Net and the hull/prior inputs on top of it).
    frozen_parts: tuple[str, ...] = ("encoder", "view_block", "fusion")

    def __init__(self, config: LSMConfig | None = None):
        super().__init__()
        self.config = config = config or LSMConfig()
        self.encoder = build_image_encoder(config.encoder, config.feature_channels, 3 + int(config.silhouette_input))
        g = config.grid_channels
        # Shared over views: local 3D context for the fusion (module docstring).
        self.view_block = nn.Sequential(conv3d_bn_relu(config.unprojected_channels, g), conv3d_bn_relu(g, g))
        if config.fusion == "gru":
            self.fusion: nn.Module = ConvGRU3d(g, g)
        elif config.fusion == "avg":
            self.fusion = AverageFusion()
        elif config.fusion == "mctx":
            self.fusion = MultiScaleContextFusion(context_channels=g, hidden=config.mctx_hidden)
        else:
            self.fusion = ContextFusion(context_channels=g)
        self.unet3d = UNet3d(g + config.grid_extras, config.levels3d)
        if config.grid_extras:
            # The hull / prior straight to the logits (module docstring of LSMConfig), from zero.
            self.grid_skip = nn.Conv3d(config.grid_extras, 1, kernel_size=1)
            nn.init.zeros_(self.grid_skip.weight)
            nn.init.zeros_(self.grid_skip.bias)

    def fuse(self, grids: Tensor, views: int) -> tuple[Tensor, Tensor | None]:
        """Per-view feature grids ``(B·V, C, R³)`` -> fused ``(B, C, R³)`` and weights or ``None``."""
        if self.config.fusion == "gru":
            return self.fusion(grids, views), None
        fused, weights = self.fusion(grids, grids, views)
        return fused, (None if self.config.fusion == "avg" else weights)

    def forward(
        self,
        images: Tensor,
        K: Tensor,
        R: Tensor,
        t: Tensor,
        image_size: Tensor,
        grid_translate: Tensor,
        grid_scale: Tensor,
        masks: Tensor | None = None,
        prior: Tensor | None = None,
        gate_prior: bool = True,
    ) -> LSMOutput:
        """Reconstruct ``B`` objects from ``V`` calibrated views each.

        Arguments as :meth:`fused_grid`, and ``prior``: ``(B, R, R, R)`` occupancy
        probabilities of the uncalibrated route in the grid's frame (``prior_input``; ``None``:
        absent). ``gate_prior=False`` uses the prior whatever ``config.prior_gate`` says: for
        cameras found by aligning that very prior to the silhouettes (shape-prior poses), where
        its disagreement with the hull measures the poses' error, not the prior's. Returns
        :class:`LSMOutput` at ``R = config.resolution``.
        """
        cfg = self.config
        fused, weights, samples, levels, carved = self._fuse(images, K, R, t, image_size, grid_translate, grid_scale, masks)
        extras = []
        hull = used = containment = None
        if cfg.hull_input:
            b, v = images.shape[:2]
            s = samples.reshape(b, v, *samples.shape[1:])
            hull = s.prod(dim=1)
            extras += [2.0 * s.mean(dim=1) - 1.0, 2.0 * hull - 1.0]
        if cfg.prior_input:
            if prior is None:
                extras.append(torch.zeros_like(fused[:, :1]))
                used = torch.zeros(fused.shape[0], dtype=torch.bool, device=fused.device)
            else:
                if tuple(prior.shape) != (fused.shape[0],) + tuple(fused.shape[2:]):
                    raise ValueError(f"prior must be {(fused.shape[0],) + tuple(fused.shape[2:])}, got {tuple(prior.shape)}")
                p = prior.to(fused.dtype).clamp(0.01, 0.99)
                channel = torch.logit(p) / 4.0
                used = torch.ones(fused.shape[0], dtype=torch.bool, device=fused.device)
                if hull is not None:
                    containment = prior_containment(prior, hull)
                    if cfg.prior_gate > 0 and gate_prior:
                        used = containment >= cfg.prior_gate
                        channel = torch.where(used.view(-1, 1, 1, 1), channel, torch.zeros_like(channel))
                extras.append(channel.unsqueeze(1))
        if cfg.hull_input and levels is not None:
            b, v = images.shape[:2]
            extras.append(2.0 * levels.reshape(b, v, *levels.shape[1:]).prod(dim=1) - 1.0)  # (B, L, R, R, R)
        if extras:
            extra = torch.cat([e if e.ndim == 5 else e.unsqueeze(1) for e in extras], dim=1).to(fused.dtype)
            logits = self.unet3d(torch.cat([fused, extra], dim=1)) + 10.0 * self.grid_skip(extra)[:, 0]
        else:
            logits = self.unet3d(fused)
        volume = torch.sigmoid(logits)
        w, wl = cfg.blend_weight(images.shape[1]), cfg.blend_logit_weight(images.shape[1], aligned=not gate_prior)
        blended = None
        if (w > 0 or wl > 0) and prior is not None:
            blended = used if (containment is None or cfg.prior_blend_containment <= 0) else used & (containment >= cfg.prior_blend_containment)
            if bool(blended.any()):
                p = prior.to(volume.dtype).clamp(0, 1)
                if wl > 0:
                    odds = lambda x: torch.logit(x.float().clamp(_LOGIT_EPS, 1.0 - _LOGIT_EPS))  # noqa: E731
                    mixed = torch.sigmoid((1.0 - wl) * odds(volume) + wl * odds(p)).to(volume.dtype)
                else:
                    mixed = (1.0 - w) * volume + w * p
                volume = torch.where(blended.view(-1, 1, 1, 1), mixed, volume)
        wh = cfg.hull_blend_weight(images.shape[1])
        hull_blended = None
        if wh > 0 and carved is not None:
            hull_blended = torch.ones(volume.shape[0], dtype=torch.bool, device=volume.device) if blended is None else ~blended
            if bool(hull_blended.any()):
                b, v = images.shape[:2]
                hull_q = carved.reshape(b, v, *carved.shape[1:]).prod(dim=1).to(volume.dtype)
                volume = torch.where(hull_blended.view(-1, 1, 1, 1), (1.0 - wh) * volume + wh * hull_q, volume)
        wc = cfg.hull_clip_weight(images.shape[1]) if samples is not None else 0.0
        fill = cfg.fills(images.shape[1]) and samples is not None
        if (wc > 0 or fill) and hull is None:  # the product of the main samples (hull_input computed it already)
            b, v = images.shape[:2]
            hull = samples.reshape(b, v, *samples.shape[1:]).prod(dim=1)
        if wc > 0:
            volume = volume * (1.0 - wc + wc * hull.to(volume.dtype))
        filled = None
        if fill:
            centers = grid_centers(grid_translate.to(torch.float32), grid_scale.to(torch.float32), cfg.resolution)
            volume, filled = silhouette_fill(volume, hull, masks, K, R, t, image_size, centers, threshold=FILL_THRESHOLD, value=FILL_VALUE)
        if wc > 0 or filled is not None or any(m is not None and bool(m.any()) for m in (blended, hull_blended)):
            logits = torch.logit(volume.float(), eps=1e-6).to(logits.dtype)  # the averaged output's logits
        return LSMOutput(
            logits=logits,
            volume=volume,
            weights=weights,
            prior_used=used,
            prior_containment=containment,
            prior_blended=blended,
            hull_blended=hull_blended,
            hull_clip=float(wc),
            filled=filled,
        )

    def fused_grid(
        self,
        images: Tensor,
        K: Tensor,
        R: Tensor,
        t: Tensor,
        image_size: Tensor,
        grid_translate: Tensor,
        grid_scale: Tensor,
        masks: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """Everything up to the 3D U-Net: the fused feature grid ``(B, grid_channels, R³)``.

        Args:
            images: ``(B, V, 3, S, S)`` normalised images, ``S = config.image_size``.
            K, R: ``(B, V, 3, 3)``; t: ``(B, V, 3)``: each view's camera (world→camera,
                OpenCV axes, corner-origin pixels of the image ``K`` refers to).
            image_size: ``(B, V, 2)`` ``(W, H)`` of the image ``K`` refers to.
            grid_translate: ``(B, 3)``, grid_scale: ``(B,)``: each sample's voxel grid.
            masks: ``(B, V, 1, S, S)`` silhouettes in [0, 1] of the same images (needed with
                ``silhouette_input`` or ``hull_input``).

        Returns:
            ``(fused, weights)``: ``(B, grid_channels, R, R, R)`` and ``(B, V, 1, R, R, R)``
            or ``None`` (see :class:`LSMOutput`).
        """
        fused, weights, _, _, _ = self._fuse(images, K, R, t, image_size, grid_translate, grid_scale, masks)
        return fused, weights

    def _fuse(self, images, K, R, t, image_size, grid_translate, grid_scale, masks):
        """:meth:`fused_grid`, the per-view silhouette samples ``(B·V, R, R, R)``, those of
        ``hull_levels`` ``(B·V, L, R, R, R)`` and those at ``hull_blend_level`` ``(B·V, R, R, R)``
        (``None`` without masks / levels / ``hull_blend``)."""
        cfg = self.config
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
        b, v = images.shape[:2]
        if images.shape[-2:] != (cfg.image_size, cfg.image_size):
            raise ValueError(f"images must be {cfg.image_size}×{cfg.image_size} (config.image_size), got {tuple(images.shape[-2:])}")
        for name, x, tail in (("K", K, (3, 3)), ("R", R, (3, 3)), ("t", t, (3,)), ("image_size", image_size, (2,))):
            if tuple(x.shape) != (b, v) + tail:
                raise ValueError(f"{name} must be {(b, v) + tail}, got {tuple(x.shape)}")
        if cfg.needs_masks:
            if masks is None:
                raise ValueError("this model takes the views' silhouettes (silhouette_input / hull_input): pass masks (B, V, 1, S, S)")
            if tuple(masks.shape) != (b, v, 1) + tuple(images.shape[-2:]):
                raise ValueError(f"masks must be {(b, v, 1) + tuple(images.shape[-2:])}, got {tuple(masks.shape)}")
        x = images.flatten(0, 1)
        if cfg.silhouette_input:
            x = torch.cat([x, (2.0 * masks.flatten(0, 1) - 1.0).to(x.dtype)], dim=1)
        features = self.encoder(x)  # (B·V, C, S/2, S/2)
        centers = grid_centers(grid_translate.to(torch.float32), grid_scale.to(torch.float32), cfg.resolution)
        Kf, Rf, tf, sizef = K.flatten(0, 1), R.flatten(0, 1), t.flatten(0, 1), image_size.flatten(0, 1)
        grids = unproject_features(
            features, Kf, Rf, tf, sizef, centers, depth_channel=cfg.depth_channel, validity_channel=cfg.validity_channel
        )  # (B·V, C + extras, R, R, R)
        samples = levels = carved = None
        if cfg.needs_masks:
            res = cfg.resolution
            plain = masks.flatten(0, 1).float()
            main = 0.5 if cfg.hull_footprint else 0.0
            blend = (cfg.hull_blend_level,) if cfg.hull_blend_weight(v) > 0 else ()
            fractions = list(dict.fromkeys((main, *cfg.hull_levels, *blend)))  # each sampling once, one projection for all
            at = footprint_samples(
                plain, Kf, Rf, tf, sizef, centers.reshape(b, -1, 3), *grid_center_and_voxel(centers, v), fractions=fractions
            ).reshape(b * v, len(fractions), res, res, res)
            samples = at[:, fractions.index(main)]
            if cfg.hull_levels:
                levels = at[:, [fractions.index(f) for f in cfg.hull_levels]]
            if blend:
                carved = at[:, fractions.index(cfg.hull_blend_level)]
            if cfg.silhouette_input:
                per_view = [samples.unsqueeze(1)] + ([levels] if levels is not None else [])
                grids = torch.cat([grids] + [x.to(grids.dtype) for x in per_view], dim=1)
        fused, weights = self.fuse(self.view_block(grids), v)
        return fused, weights, samples, levels, carved


def build_lsm(**kwargs) -> LSMFusionNet:
    """``LSMFusionNet(LSMConfig(**kwargs))``."""
    return LSMFusionNet(LSMConfig(**kwargs))


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
