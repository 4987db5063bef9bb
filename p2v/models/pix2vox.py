"""Pix2Vox++: encoder -> decoder -> (multi-scale context-aware) fusion -> refiner.

Pix2Vox++/F and /A at 32³, 64³ and 128³ are *configurations* (:class:`ModelConfig`) of one
set of modules, built by :func:`build_model`; the tables below are the paper's.

All views of all samples go through the encoder and decoder as one batch (views folded into
the batch dimension, sample-major), which is what makes the network fast on many views; the
fusion then regroups them per sample. Callers that cannot hold every view at once (e.g. 200
views at 128³) call :meth:`Pix2VoxPP.encode_decode` on chunks of views and
:meth:`Pix2VoxPP.fuse_and_refine` once on the concatenated results: in eval mode this is
exactly the one-batch forward.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from p2v.models.decoder import DECODER_CHANNELS, Decoder
from p2v.models.encoder import Encoder, load_backbone_weights
from p2v.models.fusion import FUSIONS, make_fusion
from p2v.models.refiner import REFINER_CHANNELS, Refiner

VARIANTS = ("F", "A")
RESOLUTIONS = (32, 64, 128)
BACKBONES = ("resnet18", "resnet50")
# Paper, "Encoder": ResNet-18 for /F, ResNet-50 for /A, then three conv blocks with these channels.
DEFAULT_BACKBONE = {"F": "resnet18", "A": "resnet50"}
ENCODER_CHANNELS: dict[str, tuple[int, int, int]] = {"F": (128, 64, 64), "A": (512, 256, 256)}
# The paper's tables: /A has a refiner, /F does not.
DEFAULT_REFINER = {"F": False, "A": True}


@dataclass(frozen=True)
class ModelConfig:
    """Which Pix2Vox++ to build; saved with checkpoints (``to_dict``/``from_dict``).

    Attributes:
        variant: ``"F"`` (fast: ResNet-18, 4.8 M parameters) or ``"A"`` (accurate: ResNet-50, 96 M).
        resolution: output grid size R (32, 64 or 128).
        fusion: ``"mctx"`` (multi-scale context-aware, the paper's), ``"ctx"`` (Pix2Vox v1) or ``"avg"``.
        refiner: use the refiner; ``None`` means the paper's choice (True for A, False for F).
        backbone: ``"resnet18"`` or ``"resnet50"``; ``None`` means the variant's.
        image_size: input width = height. The decoder reads the encoder's 7×7 map as a 2³
            grid, so the network takes 224×224 images (224 / 32 = 7) and nothing else.
    """

    variant: str = "F"
    resolution: int = 32
    fusion: str = "mctx"
    refiner: bool | None = None
    backbone: str | None = None
    image_size: int = 224

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, not {self.variant!r}")
        if self.resolution not in RESOLUTIONS:
            raise ValueError(f"resolution must be one of {RESOLUTIONS}, not {self.resolution!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {tuple(FUSIONS)}, not {self.fusion!r}")
        if self.image_size != 224:
            raise ValueError(f"image_size must be 224 (the decoder needs a 7x7 feature map), not {self.image_size!r}")
        # Frozen: resolve the paper's defaults once, so a saved config is explicit.
        if self.refiner is None:
            object.__setattr__(self, "refiner", DEFAULT_REFINER[self.variant])
        if self.backbone is None:
            object.__setattr__(self, "backbone", DEFAULT_BACKBONE[self.variant])
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, not {self.backbone!r}")
        object.__setattr__(self, "refiner", bool(self.refiner))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a ValueError naming them)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model config keys: {unknown}")
        return cls(**d)


@dataclass
class Pix2VoxOutput:
    """What :class:`Pix2VoxPP` returns (probabilities in [0, 1], grids indexed like the targets).

    Attributes:
        volume: (B, R, R, R) the final reconstruction: refined if the model has a refiner, else fused.
        coarse: (B, V, R, R, R) the decoder's volume of every view.
        fused: (B, R, R, R) the fused volume, before the refiner.
        weights: (B, V, R, R, R) fusion score maps s_r (sum to 1 over V), or None when the
            fusion module was skipped (``fusion_enabled`` False).
    """

    volume: Tensor
    coarse: Tensor
    fused: Tensor
    weights: Tensor | None


def _init_weights(module: nn.Module) -> None:
    """The official Pix2Vox initialisation for the layers built here (not the ResNet)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
            nn.init.kaiming_normal_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.01)
            nn.init.zeros_(m.bias)


class Pix2VoxPP(nn.Module):
    """Pix2Vox++ for one :class:`ModelConfig`.

    Attributes (the paper's parts): ``encoder`` (:class:`~p2v.models.encoder.Encoder`),
    ``decoder`` (:class:`~p2v.models.decoder.Decoder`), ``fusion`` (mctx/ctx/avg, see
    :mod:`p2v.models.fusion`), ``refiner`` (:class:`~p2v.models.refiner.Refiner` or None).

    ``fusion_enabled`` (default True) switches the fusion module off for stage 1 of the
    paper's schedule (single-view training "except for the multi-scale context-aware
    fusion"): then one view passes through unchanged and several views are averaged, and
    the fusion's parameters get no gradient. With one view the mctx/ctx softmax gives every
    voxel weight exactly 1 anyway, so for V = 1 both settings give the same ``fused``; the
    switch only matters for which parameters train (and BN statistics of the fusion).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config.backbone, ENCODER_CHANNELS[config.variant])
        self.decoder = Decoder(self.encoder.out_channels, DECODER_CHANNELS[(config.variant, config.resolution)])
        # clamp: the fused values are probabilities (as the official merger).
        self.fusion = make_fusion(config.fusion, self.decoder.context_channels, clamp=True)
        self.refiner = Refiner(config.resolution, REFINER_CHANNELS[config.resolution]) if config.refiner else None
        self.fusion_enabled = True
        for part in (self.encoder.layer1, self.encoder.layer2, self.encoder.layer3, self.decoder, self.fusion, self.refiner):
            if part is not None:
                _init_weights(part)

    @property
    def resolution(self) -> int:
        return self.config.resolution

    def encode_decode(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Per-view part: (N, 3, 224, 224) normalised images -> coarse (N, 1, R, R, R), context (N, 9, R, R, R).

        N is any number of views (of any samples); rows are independent in eval mode.
        """
        s = self.config.image_size
        if images.dim() != 4 or images.shape[1] != 3 or images.shape[2:] != (s, s):
            raise ValueError(f"expected images (N, 3, {s}, {s}), got {tuple(images.shape)}")
        return self.decoder(self.encoder(images))

    def fuse_and_refine(self, coarse: Tensor, context: Tensor, views: int) -> Pix2VoxOutput:
        """Across-view part: coarse (B·V, 1, R, R, R), context (B·V, 9, R, R, R), sample-major -> output."""
        r = self.config.resolution
        if coarse.dim() != 5 or coarse.shape[1:] != (1, r, r, r) or coarse.shape[0] % views:
            raise ValueError(f"expected coarse (B*{views}, 1, {r}, {r}, {r}), got {tuple(coarse.shape)}")
        b = coarse.shape[0] // views
        weights = None
        if self.fusion_enabled:
            fused, weights = self.fusion(context, coarse, views)  # (B, 1, R, R, R), (B, V, 1, R, R, R)
            weights = weights[:, :, 0]
        elif views == 1:
            fused = coarse
        else:
            fused = coarse.reshape(b, views, 1, r, r, r).mean(dim=1)
        volume = self.refiner(fused) if self.refiner is not None else fused
        return Pix2VoxOutput(
            volume=volume[:, 0],
            coarse=coarse.reshape(b, views, r, r, r),
            fused=fused[:, 0],
            weights=weights,
        )

    def forward(self, images: Tensor) -> Pix2VoxOutput:
        """(B, V, 3, 224, 224) normalised images -> :class:`Pix2VoxOutput` (B, R, R, R) volumes.

        All B·V views go through encoder and decoder as one batch.
        """
        if images.dim() != 5:
            raise ValueError(f"expected images (B, V, 3, H, W), got {tuple(images.shape)}")
        views = images.shape[1]
        coarse, context = self.encode_decode(images.flatten(0, 1))
        return self.fuse_and_refine(coarse, context, views)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: encoder, decoder, fusion, refiner, total."""
        counts = {
            "encoder": count_parameters(self.encoder),
            "decoder": count_parameters(self.decoder),
            "fusion": count_parameters(self.fusion),
            "refiner": count_parameters(self.refiner) if self.refiner is not None else 0,
        }
        counts["total"] = sum(counts.values())
        return counts


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (buffers such as BN running statistics not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def build_model(
    variant: str = "F",
    resolution: int = 32,
    fusion: str = "mctx",
    refiner: bool | None = None,
    backbone: str | None = None,
    backbone_weights: str | os.PathLike | None = None,
) -> Pix2VoxPP:
    """Build Pix2Vox++/``variant`` at ``resolution``³ (see :class:`ModelConfig` for the options).

    ``backbone_weights``: a torchvision ImageNet state-dict file of the backbone's ResNet
    (``.pth``/``.pt`` via ``torch.load(weights_only=True)``, or ``.safetensors``); without it
    the ResNet starts from random weights. Nothing is ever downloaded. A missing or
    mismatching file raises :class:`p2v.errors.P2VError`.
    """
    config = ModelConfig(variant=variant, resolution=resolution, fusion=fusion, refiner=refiner, backbone=backbone)
    model = Pix2VoxPP(config)
    if backbone_weights is not None:
        load_backbone_weights(model.encoder.backbone, backbone_weights, name=config.backbone)
    return model


__all__ = ["ModelConfig", "Pix2VoxOutput", "Pix2VoxPP", "build_model", "count_parameters"]
