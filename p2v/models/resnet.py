"""ResNet-18 and ResNet-50 (He et al. 2016), the backbones of the Pix2Vox++ encoder, with torchvision's names.

The same modules, attribute names, shapes and initialisation as ``torchvision.models.resnet18``
/ ``resnet50`` (``weights=None``; v1.5: the stride of a bottleneck sits on its 3×3
convolution), so a torchvision state dict loads key for key and every ``convN``/``bnN`` pair
is where :func:`p2v.models.inference.fold_batchnorm` looks for it. Built here rather than
imported because ``import torchvision`` loads its detection ops and with them
``torch._dynamo``: about 2.5 s of every command's start on a 2-core machine, for two
twenty-line blocks. ``tests/test_models.py`` checks the equivalence against torchvision.

Only the stages a caller asks for are built (``stages=("layer1", "layer2")``): the encoder
keeps ``conv1 … layer2``, the calibrated route's stem ``conv1 … layer1``.
"""

from __future__ import annotations

from collections import OrderedDict

from torch import Tensor, nn

# name -> (block, blocks per stage)
ARCHS: dict[str, tuple[str, tuple[int, int, int, int]]] = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet50": ("bottleneck", (3, 4, 6, 3))}
STAGES: tuple[str, ...] = ("layer1", "layer2", "layer3", "layer4")


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with BN and a residual connection (ResNet-18/34)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1×1 → 3×3 (stride) → 1×1 (×4 channels) with BN and a residual connection (ResNet-50)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv1x1(inplanes, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


def resnet_layers(name: str, stages: tuple[str, ...] = STAGES, in_channels: int = 3) -> "OrderedDict[str, nn.Module]":
    """The children ``conv1, bn1, relu, maxpool`` and the asked-for ``layerN`` of ResNet ``name``, initialised as torchvision does.

    ``stages`` must be a prefix of ``layer1 … layer4``. ``in_channels``: of ``conv1`` (3 for RGB).
    """
    if name not in ARCHS:
        raise ValueError(f"unknown ResNet {name!r}; expected one of {sorted(ARCHS)}")
    if tuple(stages) != STAGES[: len(stages)]:
        raise ValueError(f"stages must be a prefix of {STAGES}, got {tuple(stages)}")
    kind, counts = ARCHS[name]
    block = BasicBlock if kind == "basic" else Bottleneck
    layers: OrderedDict[str, nn.Module] = OrderedDict(
        conv1=nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False),
        bn1=nn.BatchNorm2d(64),
        relu=nn.ReLU(inplace=True),
        maxpool=nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
    )
    inplanes = 64
    for i, stage in enumerate(stages):
        planes, stride = 64 * 2**i, 1 if i == 0 else 2
        downsample = None
        if stride != 1 or inplanes != planes * block.expansion:
            downsample = nn.Sequential(_conv1x1(inplanes, planes * block.expansion, stride), nn.BatchNorm2d(planes * block.expansion))
        blocks = [block(inplanes, planes, stride, downsample)]
        inplanes = planes * block.expansion
        blocks += [block(inplanes, planes) for _ in range(1, counts[i])]
        layers[stage] = nn.Sequential(*blocks)
    for m in layers.values():
        for sub in m.modules():
            if isinstance(sub, nn.Conv2d):
                nn.init.kaiming_normal_(sub.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(sub, nn.BatchNorm2d):
                nn.init.constant_(sub.weight, 1)
                nn.init.constant_(sub.bias, 0)
    return layers
