"""LSM's 3D U-Net: a fused feature grid -> occupancy logits.

Encoder: a Conv3d block at full resolution, then one stride-2 Conv3d block per further
level (channels 32 → 64 → 128 at 32³ → 16³ → 8³ by default). Decoder: per level a
transposed Conv3d (2×, stride 2), concatenation with the encoder features of the same size
(the skip) and a Conv3d block; a final 1×1×1 Conv3d gives one logit per voxel.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def conv3d_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """Conv3d 3×3×3 (padding 1, no bias: BN follows) + BN3d + LeakyReLU(0.2)."""
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
        nn.LeakyReLU(0.2, inplace=True),
    )


class UNet3d(nn.Module):
    """``(N, in_channels, R, R, R) -> (N, R, R, R)`` occupancy logits.

    ``R`` must be divisible by ``2 ** (len(channels) - 1)``.

    Args:
        in_channels: channels of the fused grid.
        channels: channels per level, full resolution first (e.g. ``(32, 64, 128)``: the
            coarsest level of a 32³ grid is 8³).
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...] = (32, 64, 128)):
        super().__init__()
        if len(channels) < 1:
            raise ValueError("UNet3d needs at least one level")
        self.channels = tuple(channels)
        self.down = nn.ModuleList()
        prev = in_channels
        for level, c in enumerate(self.channels):
            first = conv3d_bn_relu(prev, c, stride=1 if level == 0 else 2)
            self.down.append(nn.Sequential(first, conv3d_bn_relu(c, c)))
            prev = c
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for hi, lo in zip(self.channels[:0:-1], self.channels[-2::-1]):
            self.up.append(nn.ConvTranspose3d(hi, lo, kernel_size=2, stride=2))
            self.merge.append(nn.Sequential(conv3d_bn_relu(2 * lo, lo), conv3d_bn_relu(lo, lo)))
        self.head = nn.Conv3d(self.channels[0], 1, kernel_size=1)

    def forward(self, grid: Tensor) -> Tensor:
        """(N, C, R, R, R) fused features -> (N, R, R, R) logits."""
        factor = 2 ** (len(self.channels) - 1)
        if any(s % factor for s in grid.shape[2:]):
            raise ValueError(f"UNet3d with {len(self.channels)} levels needs sizes divisible by {factor}, got {tuple(grid.shape[2:])}")
        skips = []
        x = grid
        for block in self.down:
            x = block(x)
            skips.append(x)
        for up, merge, skip in zip(self.up, self.merge, skips[-2::-1]):
            x = merge(torch.cat([up(x), skip], dim=1))
        return self.head(x).squeeze(1)
