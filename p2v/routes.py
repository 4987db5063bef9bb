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
        config = getattr(model, "module", model).config
        extra = {}
        if getattr(config, "needs_masks", False):
            if "masks" not in batch:
                raise P2VError("this calibrated model takes the views' silhouettes; the batch has no 'masks'")
            extra["masks"] = batch["masks"][:, :views]
        if getattr(config, "prior_input", False) and batch.get("prior") is not None:
            extra["prior"] = batch["prior"]
        out = model(
            batch["images"][:, :views],
            batch["K"][:, :views],
            batch["R"][:, :views],
            batch["t"][:, :views],
            batch["image_size"][:, :views],
            batch["grid_translate"],
            batch["grid_scale"],
            **extra,
        )
        loss = None
        if with_loss:
            loss = F.binary_cross_entropy_with_logits(out.logits.float(), batch["voxels"].float())
        return RouteOutput(out.volume.float(), loss, getattr(out, "weights", None))


class UncalibratedPrior:
    """Pix2Vox++'s reconstruction of a batch's views: the prior grid of a calibrated model with ``prior_input``.

    Pix2Vox++ predicts in the object's canonical frame, which is the grid frame of the data
    set's cameras (and of shape-prior poses), so its volume can be fed to the calibrated
    model as it is. The model is frozen and runs in its fast inference form.

    Args:
        model: an uncalibrated checkpoint (path or stem) or ``None`` for the bundled Pix2Vox++/F.
        device: where it runs.
    """

    def __init__(self, model: str | None = None, device: str | torch.device = "cpu"):
        from p2v.checkpoint import load_checkpoint, resolve_model
        from p2v.models.inference import inference_model

        self.path = resolve_model(None if model in (None, "bundled") else model, "uncalibrated")
        net, self.meta = load_checkpoint(self.path)
        self.device = torch.device(device)
        self.net = inference_model(net, self.device)

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, max_views: int = 0) -> torch.Tensor:
        """``images`` ``(B, V, 3, S, S)`` → ``(B, R, R, R)`` float32 occupancy probabilities from all ``V``
        views, or from ``max_views`` of them (:func:`prior_view_indices`; 0: all)."""
        from p2v.models.inference import inference_autocast

        if 0 < max_views < images.shape[1]:
            images = images[:, prior_view_indices(images.shape[1], max_views)]
        b, v = images.shape[:2]
        with inference_autocast(self.net, self.device):
            coarse, context = self.net.encode_decode(images.flatten(0, 1).to(self.device, torch.float32))
            out = self.net.fuse_and_refine(coarse, context, v)
        return out.volume.float().reshape(b, *out.volume.shape[-3:])


def prior_view_indices(views: int, max_views: int) -> list[int]:
    """The ``max_views`` of ``views`` views (in their order) that the prior is computed from: evenly
    spaced from the first (``round(i·V/k)``), all of them when ``max_views`` is 0 or at least ``views``."""
    if max_views <= 0 or max_views >= views:
        return list(range(views))
    return [int(round(i * views / max_views)) for i in range(max_views)]


def add_prior(
    batch: dict[str, Any], prior: UncalibratedPrior, views: int, dropout: float = 0.0, generator: torch.Generator | None = None, max_views: int = 0
) -> dict[str, Any]:
    """``batch`` with ``"prior"``: ``prior`` of its first ``views`` views (at most ``max_views`` of them,
    :func:`prior_view_indices`), replaced by 0.5 ("no opinion", what the model sees without a prior)
    for a random ``dropout`` fraction of the samples."""
    p = prior(batch["images"][:, :views], max_views).to(batch["images"].device)
    if dropout > 0:
        drop = torch.rand(p.shape[0], generator=generator) < dropout
        p = torch.where(drop.to(p.device).view(-1, 1, 1, 1), torch.full_like(p, 0.5), p)
    return {**batch, "prior": p}


class PriorRoute:
    """A calibrated route whose batches get the uncalibrated prior (:func:`add_prior`) before the model sees them.

    Training batches (``with_loss``) drop it for ``dropout`` of the samples; a batch rotated
    by the random-yaw augmentation (``batch["yaw"]``, see ``p2v.train.data.yaw_augment``)
    gets its prior rotated alike, since Pix2Vox++ predicts in the unrotated frame.
    """

    needs_cameras = True

    def __init__(self, route, prior: UncalibratedPrior, dropout: float = 0.0):
        self.route, self.prior, self.dropout = route, prior, float(dropout)
        self.name = route.name

    def build(self, model_config: dict[str, Any]) -> nn.Module:
        return self.route.build(model_config)

    def model_config(self, model: nn.Module) -> dict[str, Any]:
        return self.route.model_config(model)

    def forward(self, model: nn.Module, batch: dict[str, Any], views: int, with_loss: bool = False) -> RouteOutput:
        if batch.get("prior") is None:
            cfg = getattr(getattr(model, "module", model), "config", None)  # DDP wraps the model
            batch = add_prior(batch, self.prior, views, self.dropout if with_loss else 0.0, max_views=getattr(cfg, "prior_views", 0))
            if "yaw" in batch:
                from lsm_fusion.augment import rotate_voxels_yaw

                batch["prior"] = rotate_voxels_yaw(batch["prior"], batch["yaw"], quarter_turns=True)
        return self.route.forward(model, batch, views, with_loss)


ROUTES = {"uncalibrated": UncalibratedRoute(), "calibrated": CalibratedRoute()}


def get_route(name: str):
    try:
        return ROUTES[name]
    except KeyError:
        raise P2VError(f"unknown route {name!r} (choose from {', '.join(ROUTES)})") from None


def route_for_model(model: nn.Module, name: str, device: str | torch.device = "cpu", prior_model: str | None = None):
    """The route that evaluates ``model``: :func:`get_route`, wrapped in :class:`PriorRoute` when
    the model takes the uncalibrated prior (``prior_input``; ``prior_model``: its checkpoint,
    default the bundled Pix2Vox++/F)."""
    route = get_route(name)
    if getattr(getattr(model, "config", None), "prior_input", False):
        return PriorRoute(route, UncalibratedPrior(prior_model, device))
    return route


class VisualHullRoute:
    """Silhouette carving (:mod:`calib.hull`) behind the route interface: the classical anchor of the calibrated route.

    No network: the voxels whose projection touches every view's silhouette
    (``batch["masks"]``, the same masks, cameras and grid the calibrated model gets;
    ``calib.hull.carve(..., footprint=True)``: the hull contains the voxelised object), as
    0/1 occupancy. ``model`` is ignored (pass ``None``).
    """

    name = "visual-hull"
    needs_cameras = True

    def forward(self, model: nn.Module | None, batch: dict[str, Any], views: int, with_loss: bool = False) -> RouteOutput:
        from calib.hull import carve
        from lsm_fusion.unproject import grid_centers

        for key in ("masks", "K", "R", "t", "image_size", "grid_translate", "grid_scale", "voxels"):
            if key not in batch:
                raise P2VError(f"the visual hull needs masks, cameras and the grid placement; the batch has no {key!r}")
        res = batch["voxels"].shape[-1]
        centers = grid_centers(batch["grid_translate"].float(), batch["grid_scale"].float(), res)
        grids = carve(
            batch["masks"][:, :views].float(),
            batch["K"][:, :views].float(),
            batch["R"][:, :views].float(),
            batch["t"][:, :views].float(),
            batch["image_size"][:, :views].float(),
            centers,
            footprint=True,
        )
        return RouteOutput(grids.occupancy().float())
