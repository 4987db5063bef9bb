"""The 2D encoder of Pix2Vox++: a truncated ResNet and three conv blocks.

Paper, "Encoder": the first three convolutional blocks of ResNet (``conv1`` … ``layer2`` in
torchvision's naming) map a 224² image to a 28² feature map; three Conv2d 3×3 (padding 1)
+ BN + ReLU blocks follow, with a 2×2 max pooling after the second and the third ReLU, so
the output is 7². ResNet-18 for Pix2Vox++/F, ResNet-50 for Pix2Vox++/A.

ImageNet weights are never downloaded: :func:`load_backbone_weights` reads a torchvision
state-dict file the user already has on disk.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import torch
from torch import Tensor, nn

from p2v.errors import P2VError

# Output channels of torchvision's ``layer2`` (what the kept part of the ResNet produces).
BACKBONE_CHANNELS: dict[str, int] = {"resnet18": 128, "resnet50": 512}

# The truncated ResNet keeps these children, in this order; everything after ``layer2``
# (``layer3``, ``layer4``, ``avgpool``, ``fc``) is dropped.
KEPT_LAYERS: tuple[str, ...] = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2")
DROPPED_PREFIXES: tuple[str, ...] = ("layer3.", "layer4.", "fc.")


def truncated_resnet(name: str) -> nn.Sequential:
    """ResNet-18/50 (random init, :mod:`p2v.models.resnet`: torchvision's modules and names) cut after ``layer2``.

    (N, 3, 224, 224) -> (N, C, 28, 28), C = 128 for resnet18, 512 for resnet50. Child names
    are torchvision's, so a torchvision state dict loads into it key for key.
    """
    if name not in BACKBONE_CHANNELS:
        raise ValueError(f"unknown backbone {name!r}; expected one of {sorted(BACKBONE_CHANNELS)}")
    from p2v.models.resnet import resnet_layers

    # Never downloaded: pretrained weights come from a local file if at all.
    layers = resnet_layers(name, stages=("layer1", "layer2"))
    return nn.Sequential(OrderedDict((k, layers[k]) for k in KEPT_LAYERS))


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    """A state dict from a ``.safetensors`` file or a ``torch.save`` file (weights only)."""
    if not path.is_file():
        raise P2VError("backbone weights file not found", path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            obj = load_file(os.fspath(path), device="cpu")
        else:
            # weights_only: a weights file must not be able to run code when loaded.
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any reader failure means a bad file for the user
        kind = "safetensors" if path.suffix == ".safetensors" else "weights-only torch.save"
        raise P2VError(f"cannot read backbone weights: not a {kind} state-dict file ({type(exc).__name__})", path) from exc
    # Accept checkpoints that wrap the state dict, as some training scripts save them.
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise P2VError("backbone weights file does not hold a state dict of tensors", path)
    # DataParallel checkpoints prefix every key with "module.".
    return {k.removeprefix("module."): v for k, v in obj.items()}


def load_backbone_weights(backbone: nn.Module, path: str | os.PathLike, name: str | None = None) -> None:
    """Load a torchvision ImageNet ResNet state dict file into a :func:`truncated_resnet`.

    ``backbone`` is the truncated ResNet or an :class:`Encoder` (its ``.backbone`` is used).

    Strict on the kept layers (every key present, every shape equal); keys of the dropped
    ``layer3``/``layer4``/``fc`` are ignored. ``num_batches_tracked`` buffers may be absent
    (torchvision's published files predate them). Raises :class:`P2VError` on a missing or
    unreadable file, missing/unexpected keys or a shape mismatch (e.g. ResNet-50 weights for
    a ResNet-18 backbone). ``name`` (e.g. ``"resnet18"``) only words the messages.
    """
    if isinstance(backbone, Encoder):
        name = name or backbone.backbone_name
        backbone = backbone.backbone
    name = name or "ResNet"
    path = Path(path)
    state = {k: v for k, v in _read_state_dict(path).items() if not k.startswith(DROPPED_PREFIXES)}
    expected = backbone.state_dict()
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (first: {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (first: {unexpected[0]})")
        raise P2VError(f"backbone weights are not torchvision {name} weights: " + ", ".join(parts), path)
    for k, v in state.items():
        if v.shape != expected[k].shape:
            raise P2VError(
                f"backbone weights are not torchvision {name} weights: {k} has shape {tuple(v.shape)},"
                f" the model needs {tuple(expected[k].shape)}",
                path,
            )
    backbone.load_state_dict(state, strict=False)


def conv_bn_relu(in_channels: int, out_channels: int, pool: bool) -> nn.Sequential:
    """Conv2d 3×3 p1 + BN + ReLU (+ MaxPool2d 2)."""
    layers: list[nn.Module] = [
        nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    ]
    if pool:
        layers.append(nn.MaxPool2d(kernel_size=2))
    return nn.Sequential(*layers)


class Encoder(nn.Module):
    """Image -> 2D feature map.

    (N, 3, 224, 224) -> (N, channels[-1], 7, 7); F: 64×7², A: 256×7².

    ``int8_scales`` (set by :func:`p2v.checkpoint.load_checkpoint` where the checkpoint has
    them, else absent): the activation ranges of its int8 form (:mod:`p2v.models.quantized`).

    Args:
        backbone: ``"resnet18"`` or ``"resnet50"``.
        channels: output channels of the three conv blocks (F: 128, 64, 64; A: 512, 256, 256).
    """

    def __init__(self, backbone: str, channels: tuple[int, int, int]):
        super().__init__()
        self.backbone_name = backbone
        self.backbone = truncated_resnet(backbone)
        c0 = BACKBONE_CHANNELS[backbone]
        c1, c2, c3 = channels
        # 28² -> 28² -> 14² -> 7²: pooling after the 2nd and 3rd ReLU (paper).
        self.layer1 = conv_bn_relu(c0, c1, pool=False)
        self.layer2 = conv_bn_relu(c1, c2, pool=True)
        self.layer3 = conv_bn_relu(c2, c3, pool=True)
        self.out_channels = c3

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) normalised images -> (N, C, H/32, W/32) features."""
        return self.layer3(self.layer2(self.layer1(self.backbone(images))))
