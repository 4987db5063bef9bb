"""Reconstruction of one object from any number of images, with either route.

``reconstruct_uncalibrated`` runs Pix2Vox++; views are pushed through encoder and decoder
in chunks (bounded memory for hundreds of views) and fused once over all coarse volumes,
which is exactly the one-batch result. ``reconstruct_calibrated`` runs the LSM-style model
with cameras in the grid frame.

Both run the inference fast path by default (``fast=True``):
:func:`p2v.models.inference.inference_model` — BatchNorm folded, channels-last, bf16 weights
and autocast where the device has bf16 — on a copy of the model, which is made once per
call unless the caller passes a model that is already prepared (do that when
reconstructing many objects). ``fast=False`` runs the model as it is, in float32.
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
def reconstruct_uncalibrated(
    model: nn.Module, images: torch.Tensor, chunk: int = 16, device: str | torch.device = "cpu", bf16: bool = True, fast: bool = True
) -> Reconstruction:
    """``images`` (V, 3, 224, 224) preprocessed views of one object → occupancy probabilities."""
    from p2v.models.inference import inference_autocast, inference_model

    device = torch.device(device)
    net = inference_model(model, device, bf16, fast)
    coarse, context = [], []
    with inference_autocast(net, device):
        for s in range(0, images.shape[0], chunk):
            c, ctx = net.encode_decode(images[s : s + chunk].to(device))
            coarse.append(c)
            context.append(ctx)
        coarse_t, context_t = torch.cat(coarse), torch.cat(context)
        out = net.fuse_and_refine(coarse_t, context_t, coarse_t.shape[0])
    prob = out.volume[0].float().cpu().numpy()
    res = net.config.resolution
    return Reconstruction(prob, DEFAULT_GRID.with_resolution(res), "uncalibrated", {"views": int(images.shape[0])})


@torch.inference_mode()
def reconstruct_calibrated(
    model: nn.Module,
    images: torch.Tensor,
    cameras,
    placement: GridPlacement | None = None,
    device: str | torch.device = "cpu",
    bf16: bool = True,
    fast: bool = True,
) -> Reconstruction:
    """``images`` (V, 3, H, W) with ``cameras`` (batch V, matching the images) in the grid frame."""
    from p2v.models.inference import inference_autocast, inference_model

    device = torch.device(device)
    net = inference_model(model, device, bf16, fast)
    placement = placement or DEFAULT_GRID.with_resolution(net.config.resolution)
    with inference_autocast(net, device):
        out = net(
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
