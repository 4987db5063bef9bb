"""The two routes behind one interface, so one trainer, evaluator and reconstructor serve both.

* ``uncalibrated``: Pix2Vox++ (:mod:`p2v.models`), images only.
* ``calibrated``: LSM-Ctx-Fusion and its baselines (:mod:`lsm_fusion`), images + cameras.

A route turns a batch (the dict the data sets yield, collated) into occupancy
probabilities and, when training, the loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from p2v.errors import P2VError


@dataclass
class RouteOutput:
    volume: torch.Tensor  # (B, R, R, R) occupancy probabilities
    loss: torch.Tensor | None = None
    weights: torch.Tensor | None = None  # fusion weights if the fusion has any


def _bce(prob: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    # BCE in fp32 even under bf16 autocast: the log of a bf16 probability is too coarse.
    return F.binary_cross_entropy(prob.float().clamp(1e-7, 1 - 1e-7), gt.float())


class UncalibratedRoute:
    """Pix2Vox++: EDLoss on the fused coarse volume + RLoss on the refined one (the paper's Eq. 3, summed)."""

    name = "uncalibrated"
    needs_cameras = False

    def build(self, model_config: dict[str, Any]) -> nn.Module:
        from p2v.models import ModelConfig, Pix2VoxPP

        return Pix2VoxPP(ModelConfig.from_dict(model_config))

    def model_config(self, model: nn.Module) -> dict[str, Any]:
        return model.config.to_dict()

    def forward(self, model: nn.Module, batch: dict[str, Any], views: int, with_loss: bool = False) -> RouteOutput:
        if "context" in batch:  # a stage-2 cache batch (p2v.stage2_cache): the decoder's outputs, not images
            context = batch["context"][:, :views].flatten(0, 1).contiguous(memory_format=torch.channels_last_3d)
            from p2v.train.distributed import unwrap

            out = unwrap(model).fuse_and_refine(context[:, -1:], context, views)
        else:
            out = model(batch["images"][:, :views])
        loss = None
        if with_loss:
            gt = batch["voxels"]
            loss = _bce(out.fused, gt)
            if out.volume is not out.fused:
                loss = loss + _bce(out.volume, gt)
        return RouteOutput(out.volume.float(), loss, out.weights)


class CalibratedRoute:
    """LSM-style: unproject features with the cameras, fuse per voxel, 3D U-Net to occupancy."""

    name = "calibrated"
    needs_cameras = True

    def build(self, model_config: dict[str, Any]) -> nn.Module:
        from lsm_fusion import LSMConfig, LSMFusionNet

        return LSMFusionNet(LSMConfig.from_dict(model_config))

    def model_config(self, model: nn.Module) -> dict[str, Any]:
        return model.config.to_dict()

    def forward(self, model: nn.Module, batch: dict[str, Any], views: int, with_loss: bool = False) -> RouteOutput:
        for key in ("K", "R", "t", "image_size", "grid_translate", "grid_scale"):
            if key not in batch:
                raise P2VError(f"the calibrated route needs cameras and grid placement; the batch has no {key!r}")
        out = model(
            batch["images"][:, :views],
            batch["K"][:, :views],
            batch["R"][:, :views],
            batch["t"][:, :views],
            batch["image_size"][:, :views],
            batch["grid_translate"],
            batch["grid_scale"],
        )
        loss = None
        if with_loss:
            loss = F.binary_cross_entropy_with_logits(out.logits.float(), batch["voxels"].float())
        return RouteOutput(out.volume.float(), loss, getattr(out, "weights", None))


ROUTES = {"uncalibrated": UncalibratedRoute(), "calibrated": CalibratedRoute()}


def get_route(name: str):
    try:
        return ROUTES[name]
    except KeyError:
        raise P2VError(f"unknown route {name!r} (choose from {', '.join(ROUTES)})") from None
