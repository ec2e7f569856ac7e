"""A light feature pyramid (Lin et al., CVPR 2017) merging the fused levels into the decoder's map Z."""

from typing import List

import torch
import torch.nn.functional as F
from torch import nn


class FeaturePyramid(nn.Module):
    """Top-down merge: 1x1 lateral convolutions, nearest x2 upsampling and addition from the coarsest
    level down, and one 3x3 convolution on the finest.

    maps [B, rows / 2^l, cols / 2^l, C] channels-last, finest first -> Z [B, rows, cols, C] contiguous.
    """

    def __init__(self, channels: int, levels: int):
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(levels))
        self.output = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, maps: List[torch.Tensor]) -> torch.Tensor:
        """maps [B, rows / 2^l, cols / 2^l, C], finest first -> Z [B, rows, cols, C] (contiguous)."""
        # [B, H, W, C] seen as NCHW in channels_last memory format; convolutions keep that format.
        nchw = [m.permute(0, 3, 1, 2) for m in maps]
        x = self.lateral[-1](nchw[-1])
        for lateral, m in zip(reversed(self.lateral[:-1]), reversed(nchw[:-1])):
            x = lateral(m) + F.interpolate(x, size=m.shape[-2:], mode="nearest")
        return self.output(x).permute(0, 2, 3, 1).contiguous()
