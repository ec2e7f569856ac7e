"""Dynamic convolution (Chen et al., CVPR 2020): a 3x3 convolution whose kernel is an input-dependent
softmax-weighted sum of K kernels."""

import math

import torch
import torch.nn.functional as F
from torch import nn


class DynamicConv2d(nn.Module):
    """3x3 convolution with K kernels mixed per sample by attention over the globally pooled input.

    x [B, C_in, H, W] (any memory format; channels_last is kept) -> [B, C_out, H / stride, W / stride].
    No bias: a batch norm always follows.
    """

    def __init__(self, in_channels: int, out_channels: int, kernels: int, reduction: int, stride: int = 1):
        super().__init__()
        self.stride = stride
        hidden = max(in_channels // reduction, 1)
        self.attention = nn.Sequential(
            nn.Linear(in_channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, kernels))
        self.weight = nn.Parameter(torch.empty(kernels, out_channels, in_channels, 3, 3))
        for kernel in self.weight:
            # Each of the K kernels starts like an ordinary convolution's kernel.
            nn.init.kaiming_uniform_(kernel, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C_in, H, W] -> [B, C_out, H / stride, W / stride], each sample with its own mixed kernel."""
        mix = torch.softmax(self.attention(x.mean(dim=(2, 3))), dim=1)       # [B, K]
        # One matrix product mixes the kernels (an einsum dispatches several permutes and views per call).
        weights = (mix @ self.weight.flatten(1)).view(-1, *self.weight.shape[1:])  # [B, C_out, C_in, 3, 3]
        # One convolution per sample keeps channels_last (a grouped convolution would need a copy of x).
        # Training runs one sample per GPU: x itself then, not a slice (whose backward would copy the gradient).
        samples = (x,) if x.shape[0] == 1 else x.split(1)
        outs = [F.conv2d(s, weights[b], stride=self.stride, padding=1) for b, s in enumerate(samples)]
        return outs[0] if len(outs) == 1 else torch.cat(outs)
