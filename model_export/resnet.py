"""ResNet-18 with torchvision's module names (``conv1``, ``bn1``, ``layer1.0.downsample.0``, ...).

The original MVS2D checkpoints store two such trunks; keeping torchvision's names keeps them
loadable without torchvision. No ``avgpool`` and no ``fc``: MVS2D uses the trunk as an encoder.
"""

from collections.abc import Iterable

import torch
from torch import nn

STAGES: tuple[str, ...] = ("layer1", "layer2", "layer3", "layer4")
STAGE_CHANNELS: dict[str, int] = {
    "stem": 64,
    "layer1": 64,
    "layer2": 128,
    "layer3": 256,
    "layer4": 512,
}
STAGE_STRIDES: dict[str, int] = {"stem": 2, "layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (projected when the shape changes)."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 trunk up to and including ``last_stage``.

    ``stem`` (conv1, bn1, relu) gives [B, 64, H/2, W/2]; ``layer1`` to ``layer4`` give
    [B, 64, H/4, W/4], [B, 128, H/8, W/8], [B, 256, H/16, W/16], [B, 512, H/32, W/32]
    (``layer1`` is preceded by the 3x3/2 max pool). ``width_divisor`` d divides every one of
    those channel counts by d (a slimmer trunk: about 1/d^2 of the operations).
    """

    def __init__(self, last_stage: str = "layer4", width_divisor: int = 1) -> None:
        super().__init__()
        if last_stage not in STAGES:
            raise ValueError(f"last_stage must be one of {STAGES}, got {last_stage!r}")
        self.channels = {name: count // width_divisor for name, count in STAGE_CHANNELS.items()}
        """Output channels of ``stem`` and of each stage."""
        self.conv1 = nn.Conv2d(3, self.channels["stem"], 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(self.channels["stem"])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.stages: tuple[str, ...] = STAGES[: STAGES.index(last_stage) + 1]
        in_channels = self.channels["stem"]
        for index, name in enumerate(self.stages):
            channels = self.channels[name]
            stride = 1 if index == 0 else 2
            self.add_module(
                name,
                nn.Sequential(
                    BasicBlock(in_channels, channels, stride), BasicBlock(channels, channels)
                ),
            )
            in_channels = channels

    def stem(self, images: torch.Tensor) -> torch.Tensor:
        """[B, 3, H, W] -> [B, 64, H/2, W/2]."""
        return self.relu(self.bn1(self.conv1(images)))

    def stage_input(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """What stage ``name``'s first block reads, given the previous stage's map (the stem's
        for ``layer1``, which reads it max-pooled)."""
        return self.maxpool(x) if name == "layer1" else x

    def stage(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """Run one stage; ``layer1`` includes the max pool that precedes it."""
        return getattr(self, name)(self.stage_input(name, x))

    def stage_maps(self, images: torch.Tensor, names: Iterable[str]) -> dict[str, torch.Tensor]:
        """[B, 3, H, W] -> stage name -> its map [B, C, H/s, W/s], for the stages in ``names``
        (each among :attr:`stages`)."""
        wanted = set(names)
        x = self.stem(images)
        maps = {}
        for name in self.stages:
            x = self.stage(name, x)
            if name in wanted:
                maps[name] = x
        return maps
