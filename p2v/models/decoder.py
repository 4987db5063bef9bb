"""The 3D decoder of Pix2Vox++: a 2D feature map -> a coarse occupancy volume and its context.

Paper, "Decoder": the (C, 7, 7) feature map is read as a (C·49/8, 2, 2, 2) grid (F: 392
channels, A: 1568), then transposed 3D convolutions with kernel 4³, stride 2, padding 1
(each + BN3d + ReLU) double the grid from 2³ up to the output resolution, and a final 1³
transposed convolution + sigmoid gives the occupancy probabilities.

The channel lists, one per variant and resolution, are the paper's (the last entry is the
1³ layer). The decoder also returns the *context* that the multi-scale context-aware fusion
scores: "the output of the last two layers in the decoder" concatenated, i.e. the last
feature layer (8 channels) and the coarse volume (1 channel) = 9 channels.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

# Output channels of the decoder's transposed convolutions; the last one is the 1³ layer.
DECODER_CHANNELS: dict[tuple[str, int], tuple[int, ...]] = {
    ("F", 32): (128, 64, 32, 8, 1),
    ("A", 32): (512, 128, 32, 8, 1),
    ("F", 64): (128, 64, 32, 16, 8, 1),
    ("A", 64): (512, 128, 32, 16, 8, 1),
    ("F", 128): (128, 64, 32, 32, 32, 8, 1),
    ("A", 128): (512, 128, 32, 32, 32, 8, 1),
}


class Sigmoid32(nn.Module):
    """Sigmoid computed in float32, whatever the input dtype.

    Under bf16 autocast a bf16 sigmoid rounds every logit above ~5.5 to exactly 1.0 (8-bit
    mantissa), and the BCE loss then sees log(0): the occupancy probabilities are therefore
    always float32. It is one channel, so the cost is nil.
    """

    def forward(self, x: Tensor) -> Tensor:
        return torch.sigmoid(x.float())


class Decoder(nn.Module):
    """(N, C, 7, 7) features -> coarse volume (N, 1, R, R, R) and context (N, c_last + 1, R, R, R).

    Args:
        in_channels: channels of the encoder's 7×7 map (F 64, A 256); must make C·49 divisible by 8.
        channels: the paper's output channels, last = 1 (see :data:`DECODER_CHANNELS`).
            ``len(channels) - 1`` upsampling layers take 2³ to ``2 · 2**(len - 1)``.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...]):
        super().__init__()
        if (in_channels * 49) % 8 or channels[-1] != 1:
            raise ValueError(f"bad decoder spec: in_channels={in_channels}, channels={channels}")
        self.grid_channels = in_channels * 49 // 8
        layers: list[nn.Module] = []
        c_in = self.grid_channels
        for c_out in channels[:-1]:
            layers.append(
                nn.Sequential(
                    # bias=False: BN follows and would cancel it (official code does the same).
                    nn.ConvTranspose3d(c_in, c_out, kernel_size=4, stride=2, padding=1, bias=False),
                    nn.BatchNorm3d(c_out),
                    nn.ReLU(inplace=True),
                )
            )
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.ConvTranspose3d(c_in, 1, kernel_size=1, bias=False), Sigmoid32())
        self.resolution = 2 * 2 ** len(layers)
        self.context_channels = c_in + 1

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(N, C, 7, 7) -> (coarse (N, 1, R, R, R) in [0, 1], context (N, c_last + 1, R, R, R))."""
        n = features.shape[0]
        # (C, 7, 7) read as (C·49/8, 2, 2, 2): the same memory, as the official code's view().
        grid = features.reshape(n, self.grid_channels, 2, 2, 2)
        last_features = self.layers(grid)
        coarse = self.head(last_features)
        context = torch.cat((last_features, coarse.to(last_features.dtype)), dim=1)
        return coarse, context
