"""The slim reference trunk: what turns one reference image into its attention keys, for a
network whose references need not go through the source's ResNet-18 (``reference_trunk =
"slim"`` in :class:`model_export.config.MVS2DConfig`).

An extra reference costs its trunk; with the source's full ResNet-18 that is about 22 GFLOP per
reference at 480x640 (to ``layer4``). This trunk is the same ResNet-18 at half width (about a
quarter of that), whose stage maps go straight to the keys through its own 1x1 projections.
It is trained by distillation (``model_export.training.distill``): the network's queries and
the rest stay as they are.
"""

import torch
from torch import nn

from model_export.resnet import ResNet18

SLIM_WIDTH_DIVISOR = 2
"""The slim trunk's channels: ResNet-18's divided by this."""


class SlimReferenceTrunk(nn.Module):
    """Reference images -> the key maps of each attention stage.

    Submodules: ``trunk`` (ResNet-18 at 1/:data:`SLIM_WIDTH_DIVISOR` width, through the last
    stage asked for) and ``keys`` (one bias-free 1x1 convolution per stage).
    """

    def __init__(self, key_channels: dict[str, int]) -> None:
        """``key_channels``: attention stage name (``layer2``...) -> its key channels, in
        stage order."""
        super().__init__()
        self.trunk = ResNet18(last_stage=list(key_channels)[-1], width_divisor=SLIM_WIDTH_DIVISOR)
        self.keys = nn.ModuleDict(
            {
                name: nn.Conv2d(self.trunk.channels[name], channels, 1, bias=False)
                for name, channels in key_channels.items()
            }
        )

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """[M, 3, H, W] RGB in [0, 1] -> stage name -> keys [M, c, H/s, W/s] (s the stage's
        stride, c its key channels)."""
        maps = self.trunk.stage_maps(images, self.keys)
        return {name: self.keys[name](stage_map) for name, stage_map in maps.items()}
