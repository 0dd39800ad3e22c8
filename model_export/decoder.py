"""The depth decoder: U-Net up-path over the encoder skips, the feature U-Net, the depth head
(softmax over anchors, expectation) and the full-resolution refinement.
"""

import torch
import torch.nn.functional as F
from torch import nn

from model_export.resnet import STAGE_CHANNELS

DECODER_CHANNELS: dict[int, int] = {1: 64, 2: 64, 3: 128, 4: 256}
"""Output channels of decoder stage i (stage i starts at 1/2^(i+1) resolution)."""
SKIP_NAMES: dict[int, str] = {1: "stem", 2: "layer1", 3: "layer2", 4: "layer3"}
"""The encoder feature concatenated after upsampling in stage i."""


class ConvELU(nn.Module):
    """Conv (3x3 with reflection padding, or 1x1) followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1) if kernel_size == 3 else nn.Identity()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.elu(self.conv(self.pad(x)))


class UpStage(nn.Module):
    """``reduce`` the channels, upsample x2 (nearest), concatenate the skip, ``fuse``."""

    def __init__(
        self, in_channels: int, out_channels: int, skip_channels: int, kernel_size: int
    ) -> None:
        super().__init__()
        self.reduce = ConvELU(in_channels, out_channels, kernel_size)
        self.fuse = ConvELU(out_channels + skip_channels, out_channels, kernel_size)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(self.reduce(x), scale_factor=2.0, mode="nearest")
        return self.fuse(torch.cat([x, skip], dim=1))


class DepthDecoder(nn.Module):
    """From the 1/32 encoder feature and skips to a [B, 64, H/4, W/4] feature map."""

    def __init__(self) -> None:
        super().__init__()
        self.up4 = UpStage(
            STAGE_CHANNELS["layer4"], DECODER_CHANNELS[4], STAGE_CHANNELS["layer3"], 1
        )
        self.up3 = UpStage(DECODER_CHANNELS[4], DECODER_CHANNELS[3], STAGE_CHANNELS["layer2"], 3)
        self.up2 = UpStage(DECODER_CHANNELS[3], DECODER_CHANNELS[2], STAGE_CHANNELS["layer1"], 3)
        self.final = ConvELU(DECODER_CHANNELS[2], DECODER_CHANNELS[1], 3)

    def forward(self, skips: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.up4(skips["layer4"], skips["layer3"])  # [B, 256, H/16, W/16]
        x = self.up3(x, skips["layer2"])  # [B, 128, H/8, W/8]
        x = self.up2(x, skips["layer1"])  # [B, 64, H/4, W/4]
        return self.final(x)  # [B, 64, H/4, W/4]


class ConvBNReLU(nn.Module):
    """3x3 conv (no bias), batch norm, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class DownBlock(nn.Module):
    """Halve the resolution (``reduce``, stride 2), then one more conv."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.reduce = ConvBNReLU(in_channels, out_channels, stride=2)
        self.conv = ConvBNReLU(out_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.reduce(x))


class UpBlock(nn.Module):
    """Double the resolution with a 3x3/2 transposed conv, batch norm, ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose2d(
            in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False
        )
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class FeatureUNet(nn.Module):
    """Three-level U-Net at 1/4 resolution: [B, 64, h, w] -> [B, out, h, w]; h, w multiples of 8."""

    CHANNELS: tuple[int, ...] = (128, 64, 32, 16)

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        c = self.CHANNELS
        self.stem = ConvBNReLU(in_channels, c[0])
        self.down = nn.ModuleList(DownBlock(c[i], c[i + 1]) for i in range(3))
        self.up = nn.ModuleList(UpBlock(c[i + 1], c[i]) for i in range(3))
        self.head = nn.Conv2d(c[0], out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        levels = [self.stem(x)]
        for block in self.down:
            levels.append(block(levels[-1]))
        x = levels[-1]
        for i in (2, 1, 0):
            x = levels[i] + self.up[i](x)
        return self.head(x)


class DepthRegressor(nn.Module):
    """Softmax over ``anchors`` (uniform in inverse depth, far to near) and its expected depth."""

    def __init__(self, in_channels: int, num_anchors: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, num_anchors, 3, padding=1)
        self.bn = nn.BatchNorm2d(num_anchors)
        self.logits = nn.Conv2d(num_anchors, num_anchors, 1)

    def forward(
        self, features: torch.Tensor, anchors: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """[B, 256, h, w] -> (depth [B, 1, h, w], weights [B, A, h, w], total [B, 1, h, w]).

        The softmax is left unnormalised (probabilities = weights / total) and normalised after
        each reduction: the same numbers, without a channel-axis Softmax node, which
        onnxruntime runs through two transposes (a third of the whole network's time).
        """
        logits = self.logits(F.relu(self.bn(self.conv(features))))
        weights = (logits - logits.amax(1, keepdim=True)).exp()
        total = weights.sum(1, keepdim=True)
        depth = (weights * anchors.reshape(1, -1, 1, 1)).sum(1, keepdim=True) / total
        return depth, weights, total


class Refinement(nn.Module):
    """Upsample the 1/4-resolution depth x4 and add 0.1 x a learned residual.

    The residual sees the coarse depth, a (u, v) grid in [0, 1] and the depth features.
    """

    def __init__(self, feature_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1 + 2 + feature_channels, 16, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(16)
        self.conv2 = nn.Conv2d(16, 16, 3, padding=1)
        self.conv3 = nn.Conv2d(16, 16, 3, padding=1)
        self.out = nn.Conv2d(16, 1, 1)

    def forward(self, coarse_depth: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """coarse_depth [B, 1, h, w], features [B, C, h, w] -> depth [B, 1, 4h, 4w]."""
        x = torch.cat([coarse_depth, unit_grid(coarse_depth), features], dim=1)
        x = self.conv2(F.relu(self.bn1(self.conv1(x))))
        x = F.interpolate(x, scale_factor=4.0, mode="nearest")
        residual = self.out(F.relu(self.conv3(x)))
        return F.interpolate(coarse_depth, scale_factor=4.0, mode="nearest") + 0.1 * residual


def unit_grid(like: torch.Tensor) -> torch.Tensor:
    """[B, 2, h, w]: channel 0 is u = x / (w - 1) (across), channel 1 is v = y / (h - 1) (down)."""
    batch, height, width = like.shape[0], like.shape[2], like.shape[3]
    u = torch.arange(width, dtype=like.dtype, device=like.device) / (width - 1)
    v = torch.arange(height, dtype=like.dtype, device=like.device) / (height - 1)
    grid_v, grid_u = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([grid_u, grid_v]).unsqueeze(0).expand(batch, 2, height, width)
