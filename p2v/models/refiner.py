"""The refiner of Pix2Vox++: a residual 3D encoder-decoder with U-Net connections.

Structure (the official Pix2Vox code at 32³, extended to 64³/128³ as the paper describes):

* encoder: Conv3d 4³ padding 2 + BN3d + LeakyReLU(0.2) + MaxPool3d 2, per stage. Kernel 4
  with padding 2 grows the grid by one voxel and the pooling halves it (floor), so each
  stage exactly halves the grid. Channels 32, 64, 128 at 32³ (down to 4³); the 64³ refiner
  adds a 16-channel stage in front, the 128³ one has 8, 16, 32, 64, 128.
* bottleneck: FC 8192 -> 2048 + ReLU, FC 2048 -> 8192 + ReLU, reshaped and *added* to the
  4³ features.
* decoder: ConvTranspose3d 4³ **stride 2, padding 1** + BN3d + ReLU per stage, the last one
  to 1 channel + sigmoid, each stage's output added to the encoder features of the same
  size (additive U-Net skips). The paper's text says "padding of 2 and stride of 1", which
  would *shrink* a grid by one voxel instead of doubling it; the official code uses stride 2
  padding 1, and so does this module.
* output: ``(input + refined) · 0.5``, the residual form of the official code.

One list of encoder channels describes every resolution; the decoder mirrors it.
"""

from __future__ import annotations

from torch import Tensor, nn

from p2v.models.decoder import Sigmoid32

# Encoder channels per output resolution; the decoder's are these reversed, minus the
# deepest, plus the final 1 (32³: 64, 32, 1; 64³: 64, 32, 16, 1; 128³: 64, 32, 16, 8, 1).
REFINER_CHANNELS: dict[int, tuple[int, ...]] = {
    32: (32, 64, 128),
    64: (16, 32, 64, 128),
    128: (8, 16, 32, 64, 128),
}
FC_HIDDEN = 2048


class Refiner(nn.Module):
    """(N, 1, R, R, R) fused volume in [0, 1] -> (N, 1, R, R, R) refined volume in [0, 1].

    Args:
        resolution: R; ``R / 2**len(channels)`` must be the bottleneck size (4 for the
            paper's configurations).
        channels: encoder channels (default :data:`REFINER_CHANNELS` for ``resolution``).
        fc_hidden: width of the first fully connected layer (2048).
    """

    def __init__(self, resolution: int, channels: tuple[int, ...] | None = None, fc_hidden: int = FC_HIDDEN):
        super().__init__()
        channels = tuple(channels or REFINER_CHANNELS[resolution])
        if resolution % 2 ** len(channels):
            raise ValueError(f"resolution {resolution} cannot be halved {len(channels)} times")
        self.resolution = resolution
        bottleneck = resolution // 2 ** len(channels)
        self.bottleneck_shape = (channels[-1], bottleneck, bottleneck, bottleneck)

        ins = (1, *channels[:-1])
        self.encoder = nn.ModuleList(
            nn.Sequential(
                nn.Conv3d(a, b, kernel_size=4, padding=2),
                nn.BatchNorm3d(b),
                nn.LeakyReLU(0.2, inplace=True),
                nn.MaxPool3d(kernel_size=2),
            )
            for a, b in zip(ins, channels, strict=True)
        )
        flat = channels[-1] * bottleneck**3  # 128 · 4³ = 8192
        self.fc = nn.Sequential(
            nn.Linear(flat, fc_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(fc_hidden, flat),
            nn.ReLU(inplace=True),
        )
        outs = (*reversed(channels[:-1]), 1)
        dec_ins = tuple(reversed(channels))
        stages: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(dec_ins, outs, strict=True)):
            last = i == len(outs) - 1
            # bias=False as in the official code (BN follows all but the last);
            # the last sigmoid runs in float32 (see Sigmoid32).
            layers: list[nn.Module] = [nn.ConvTranspose3d(a, b, kernel_size=4, stride=2, padding=1, bias=False)]
            layers += [Sigmoid32()] if last else [nn.BatchNorm3d(b), nn.ReLU(inplace=True)]
            stages.append(nn.Sequential(*layers))
        self.decoder = nn.ModuleList(stages)

    def forward(self, volume: Tensor) -> Tensor:
        """(N, 1, R, R, R) -> (N, 1, R, R, R)."""
        skips = []
        x = volume
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        x = x + self.fc(x.flatten(1)).view(-1, *self.bottleneck_shape)
        # Each decoder stage but the last lands on the size of an encoder stage: add it (U-Net).
        for stage, skip in zip(self.decoder[:-1], reversed(skips[:-1]), strict=True):
            x = skip + stage(x)
        return (volume + self.decoder[-1](x)) * 0.5
