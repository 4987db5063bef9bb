"""Reconstruction of one object from any number of images, with either route.

``reconstruct_uncalibrated`` runs Pix2Vox++; views are pushed through encoder and decoder
in chunks (bounded memory for hundreds of views) and fused once over all coarse volumes,
which is exactly the one-batch result. ``reconstruct_calibrated`` runs the LSM-style model
with cameras in the grid frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from p2v.grid import DEFAULT_GRID, GridPlacement


@dataclass
class Reconstruction:
    probabilities: np.ndarray  # (R, R, R) float32, [x, y, z]
    placement: GridPlacement
    route: str
    info: dict[str, Any] = field(default_factory=dict)


@torch.inference_mode()
def reconstruct_uncalibrated(model: nn.Module, images: torch.Tensor, chunk: int = 16, device: str | torch.device = "cpu", bf16: bool = True) -> Reconstruction:
    """``images`` (V, 3, 224, 224) preprocessed views of one object → occupancy probabilities."""
    from p2v.train import autocast, bf16_supported, to_channels_last

    device = torch.device(device)
    use_bf16 = bf16 and bf16_supported(device)
    to_channels_last(model.eval().to(device))
    coarse, context = [], []
    with autocast(device, use_bf16):
        for s in range(0, images.shape[0], chunk):
            c, ctx = model.encode_decode(images[s : s + chunk].to(device))
            coarse.append(c.float())
            context.append(ctx.float())
    coarse_t, context_t = torch.cat(coarse), torch.cat(context)
    out = model.fuse_and_refine(coarse_t, context_t, coarse_t.shape[0])
    prob = out.volume[0].float().cpu().numpy()
    res = model.config.resolution
    return Reconstruction(prob, DEFAULT_GRID.with_resolution(res), "uncalibrated", {"views": int(images.shape[0])})


@torch.inference_mode()
def reconstruct_calibrated(model: nn.Module, images: torch.Tensor, cameras, placement: GridPlacement | None = None, device: str | torch.device = "cpu", bf16: bool = True) -> Reconstruction:
    """``images`` (V, 3, H, W) with ``cameras`` (batch V, matching the images) in the grid frame."""
    from p2v.train import autocast, bf16_supported

    device = torch.device(device)
    use_bf16 = bf16 and bf16_supported(device)
    placement = placement or DEFAULT_GRID.with_resolution(model.config.resolution)
    model.eval().to(device)
    with autocast(device, use_bf16):
        out = model(
            images[None].to(device),
            cameras.K[None].float().to(device),
            cameras.R[None].float().to(device),
            cameras.t[None].float().to(device),
            cameras.size[None].float().to(device),
            torch.tensor([placement.translate], dtype=torch.float32, device=device),
            torch.tensor([placement.scale], dtype=torch.float32, device=device),
        )
    prob = out.volume[0].float().cpu().numpy()
    return Reconstruction(prob, placement, "calibrated", {"views": int(images.shape[0])})
