"""The BEV backbone: three convolutions, then ten residual blocks of dynamic convolution with
squeeze-excitation and dropout; blocks 0, 2 and 4 halve the resolution."""

from typing import List

import torch
from torch import nn

from uno.model.config import ModelConfig
from uno.model.dynamic_conv import DynamicConv2d

DOWNSAMPLING_BLOCKS = (0, 2, 4)
OUTPUT_BLOCKS = (1, 3, 9)  # at 1/4, 1/8 and 1/16 of the BEV grid
NUM_BLOCKS = 10


class SqueezeExcitation(nn.Module):
    """Channel gates from globally pooled features (Hu et al., CVPR 2018). x [B, C, H, W] -> same."""

    def __init__(self, channels: int, reduction: int):
        super().__init__()
        hidden = max(channels // reduction, 1)
        self.gate = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels), nn.Sigmoid())
        # The pooled input follows a batch norm, so it is centred near zero: random negative biases could
        # silence every hidden unit (no gradient ever again); zero biases keep each unit live on about
        # half of the samples.
        nn.init.zeros_(self.gate[0].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, H, W] scaled per sample and channel by its gate -> [B, C, H, W]."""
        return x * self.gate(x.mean(dim=(2, 3)))[:, :, None, None].to(x.dtype)


class ResBlock(nn.Module):
    """dynamic conv, BN, ReLU, dynamic conv, BN, squeeze-excitation, dropout; plus the shortcut, then ReLU.
    With ``stride`` 2 the first convolution and a 1x1 shortcut convolution halve the resolution."""

    def __init__(self, cfg: ModelConfig, stride: int):
        super().__init__()
        c = cfg.features
        self.body = nn.Sequential(
            DynamicConv2d(c, c, cfg.dynamic_kernels, cfg.dynamic_reduction, stride=stride),
            nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            DynamicConv2d(c, c, cfg.dynamic_kernels, cfg.dynamic_reduction),
            nn.BatchNorm2d(c),
            SqueezeExcitation(c, cfg.se_reduction),
            nn.Dropout(cfg.dropout))
        self.shortcut = nn.Identity() if stride == 1 else nn.Sequential(
            nn.Conv2d(c, c, 1, stride=stride, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, F, H, W] -> [B, F, H / stride, W / stride]."""
        return torch.relu(self.body(x) + self.shortcut(x))


def conv_bn_relu(channels: int, stride: int) -> nn.Sequential:
    """3x3 convolution (no bias), batch norm, ReLU: [B, C, H, W] -> [B, C, H / stride, W / stride]."""
    return nn.Sequential(nn.Conv2d(channels, channels, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(channels), nn.ReLU(inplace=True))


class Backbone(nn.Module):
    """BEV grid [B, F, H, W] -> the outputs of blocks 1, 3, 9: [B, F, H/4, W/4], [B, F, H/8, W/8],
    [B, F, H/16, W/16] (memory format follows the input; channels_last is intended)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.features
        self.stem = nn.Sequential(conv_bn_relu(c, 2), conv_bn_relu(c, 1), conv_bn_relu(c, 1))
        self.blocks = nn.ModuleList(
            ResBlock(cfg, stride=2 if i in DOWNSAMPLING_BLOCKS else 1) for i in range(NUM_BLOCKS))

    def forward(self, grid: torch.Tensor) -> List[torch.Tensor]:
        """BEV grid [B, F, H, W] -> the three output maps (class docstring), finest first."""
        x, outputs = self.stem(grid), []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in OUTPUT_BLOCKS:
                outputs.append(x)
        return outputs
