"""Image encoders of the calibrated route: per-view 2D feature maps at half the image size.

* :class:`ImageUNet` — LSM's image network: a small 2D U-Net (encoder 32-64-128-256 channels
  at 1/2, 1/4, 1/8, 1/16 of the image, decoder back up to 1/2 with skip connections), 32
  feature channels at 112² for a 224² image.
* :class:`ResNetStem` — the first blocks of the Pix2Vox++ ResNet-18 (torchvision
  ``conv1 … layer1``: 64 channels at 1/4), a 1×1 conv to the feature channels and a 2×
  bilinear upsampling to 1/2, so it is a drop-in replacement for the U-Net.

Both take all views of a batch at once, folded into the batch dimension, with shared
weights.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """Conv2d 3×3 (padding 1, no bias: BN follows) + BN + ReLU."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class ImageUNet(nn.Module):
    """LSM's 2D U-Net image encoder.

    ``(N, 3, H, W) -> (N, out_channels, H/2, W/2)``; ``H, W`` must be divisible by 16.
    Each encoder level halves the size with a stride-2 conv and adds a second conv; each
    decoder level upsamples with a transposed conv, concatenates the encoder features of the
    same size (the skip) and applies two convs.

    Args:
        out_channels: feature channels of the output (LSM: 32).
        widths: channels of the four encoder levels at 1/2, 1/4, 1/8, 1/16.
    """

    def __init__(self, out_channels: int = 32, widths: tuple[int, int, int, int] = (32, 64, 128, 256), in_channels: int = 3):
        super().__init__()
        self.widths = tuple(widths)
        c = self.widths
        self.down = nn.ModuleList()
        prev = in_channels
        for w in c:
            self.down.append(nn.Sequential(conv_bn_relu(prev, w, stride=2), conv_bn_relu(w, w)))
            prev = w
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for hi, lo in zip(c[:0:-1], c[-2::-1]):  # (256, 128), (128, 64), (64, 32)
            self.up.append(nn.ConvTranspose2d(hi, lo, kernel_size=2, stride=2))
            self.merge.append(nn.Sequential(conv_bn_relu(2 * lo, lo), conv_bn_relu(lo, lo)))
        self.head = nn.Conv2d(c[0], out_channels, kernel_size=1)
        self.out_channels = out_channels

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) normalised images -> (N, out_channels, H/2, W/2) features."""
        h, w = images.shape[-2:]
        if h % 16 or w % 16:
            raise ValueError(f"ImageUNet needs H and W divisible by 16, got {h}×{w}")
        skips = []
        x = images
        for block in self.down:
            x = block(x)
            skips.append(x)
        for up, merge, skip in zip(self.up, self.merge, skips[-2::-1]):
            x = merge(torch.cat([up(x), skip], dim=1))
        return self.head(x)


class ResNetStem(nn.Module):
    """Pix2Vox++'s ResNet-18 stem (``conv1 … layer1``) as an LSM image encoder.

    ``(N, 3, H, W) -> (N, out_channels, H/2, W/2)``: ResNet-18 (:mod:`p2v.models.resnet`)
    through ``layer1`` gives 64 × H/4 × W/4; a 1×1 conv maps to ``out_channels`` and a
    bilinear 2× upsampling restores LSM's half resolution. Child names under ``backbone``
    are torchvision's, so a torchvision state dict loads key for key (``strict=False``).
    """

    LAYERS: tuple[str, ...] = ("conv1", "bn1", "relu", "maxpool", "layer1")

    def __init__(self, out_channels: int = 32, in_channels: int = 3):
        super().__init__()
        from p2v.models.resnet import resnet_layers

        # Never downloaded: there is no internet at run time (FACTS §5).
        resnet = resnet_layers("resnet18", stages=("layer1",))
        if in_channels != 3:
            # Extra input channels (the silhouette) after RGB; their weights start at zero, so
            # RGB weights (ImageNet, an earlier checkpoint) keep their meaning.
            rgb = resnet["conv1"].weight.data
            resnet["conv1"] = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
            with torch.no_grad():
                resnet["conv1"].weight.zero_()
                resnet["conv1"].weight[:, :3] = rgb
        self.backbone = nn.Sequential(OrderedDict((k, resnet[k]) for k in self.LAYERS))
        self.project = nn.Conv2d(64, out_channels, kernel_size=1)
        self.out_channels = out_channels

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) normalised images -> (N, out_channels, H/2, W/2) features."""
        h, w = images.shape[-2:]
        if h % 4 or w % 4:
            raise ValueError(f"ResNetStem needs H and W divisible by 4, got {h}×{w}")
        x = self.project(self.backbone(images))
        return F.interpolate(x, size=(h // 2, w // 2), mode="bilinear", align_corners=False)


def build_image_encoder(name: str, out_channels: int, in_channels: int = 3) -> nn.Module:
    """``"unet"`` → :class:`ImageUNet`, ``"resnet"`` → :class:`ResNetStem`; ``in_channels``: RGB (3) or RGB + silhouette (4)."""
    if name == "unet":
        return ImageUNet(out_channels, in_channels=in_channels)
    if name == "resnet":
        return ResNetStem(out_channels, in_channels=in_channels)
    raise ValueError(f"unknown encoder {name!r}; expected 'unet' or 'resnet'")
