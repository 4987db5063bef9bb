"""LSM's recurrent fusion: a 3D convolutional GRU run over the views in input order.

The hidden state is a feature grid ``(C_h, D, H, W)`` that starts at zero. At each view the
update gate ``z`` and reset gate ``r`` come from one Conv3d (3×3×3, padding 1) on the
concatenation of the view's grid and the hidden state, the candidate from another Conv3d on
the view's grid and the reset hidden state:

    z, r = σ(W_zr * [x, h])
    ĥ = tanh(W_h * [x, r ⊙ h])
    h ← (1 - z) ⊙ h + z ⊙ ĥ

The result depends on the order of the views (the baseline that the paper's multi-scale
context-aware fusion replaces).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ConvGRU3d(nn.Module):
    """3D conv-GRU over a sequence of feature grids.

    Args:
        in_channels: channels of each view's grid.
        hidden_channels: channels of the hidden state (the fused grid).
        kernel_size: odd size of the gate convolutions (LSM: 3).
    """

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3):
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        pad = kernel_size // 2
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv3d(in_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=pad)
        self.candidate = nn.Conv3d(in_channels + hidden_channels, hidden_channels, kernel_size, padding=pad)

    def step(self, x: Tensor, h: Tensor) -> Tensor:
        """One view: ``x (N, C_in, D, H, W)``, ``h (N, C_h, D, H, W)`` -> new ``h``."""
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        h_new = torch.tanh(self.candidate(torch.cat([x, r * h], dim=1)))
        return (1 - z) * h + z * h_new

    def forward(self, grids: Tensor, views: int) -> Tensor:
        """Fuse ``grids (N·V, C_in, D, H, W)`` (views inner) -> ``(N, C_h, D, H, W)``."""
        if grids.shape[0] % views:
            raise ValueError(f"{grids.shape[0]} grids cannot be split into groups of {views} views")
        seq = grids.unflatten(0, (-1, views))  # (N, V, C, D, H, W)
        h = grids.new_zeros((seq.shape[0], self.hidden_channels) + tuple(seq.shape[3:]))
        for v in range(views):
            h = self.step(seq[:, v], h)
        return h
