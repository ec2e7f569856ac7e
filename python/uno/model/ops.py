"""The native ops the model uses, under names that say what the model does with them."""

from typing import Optional, Sequence, Tuple

import torch

import uno_ext
from uno.model.config import ModelConfig


def scatter_to_bev(xy: torch.Tensor, feats: torch.Tensor, batch: torch.Tensor, batch_size: int,
                   cfg: ModelConfig) -> torch.Tensor:
    """Sums point features into the BEV grid of ``cfg``.

    xy [P, 2] metres, feats [P, C], batch [P] int64 -> grid [B, ny, nx, C] (channels-last, in the
    features' dtype with float32 accumulation). Points outside the ROI are dropped.
    """
    rows, cols = cfg.grid_shape
    grid, _, _ = uno_ext.voxelize_scatter(
        xy, feats, batch, [cfg.x_range[0], cfg.y_range[0]], [cfg.voxel_size, cfg.voxel_size],
        [cols, rows], batch_size)
    return grid


def gather(value: torch.Tensor, loc: torch.Tensor, weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Bilinear samples of value [B, H, W, C] at loc [B, Q, K, 2] (pixel units, x = column, y = row,
    centres at i + 0.5, zeros outside; float32 or float64), weighted by weight [B, Q, K] (loc's dtype)
    and summed over K -> [B, Q, C] in value's dtype."""
    return uno_ext.deformable_gather(value, loc, weight)


def sample_levels(value: torch.Tensor, shapes: Sequence[Tuple[int, int]], loc: torch.Tensor,
                  weight: torch.Tensor) -> torch.Tensor:
    """Multi-scale deformable attention's sampling: value [B, N, heads, D] (the levels' row-major maps
    concatenated along N, ``shapes`` their (rows, cols)), loc [B, Q, heads, L, P, 2] in each level's
    pixels (x = column, y = row, centres at i + 0.5, zeros outside), weight [B, Q, heads, L, P] (loc's
    dtype) -> [B, Q, heads, D] in value's dtype, summed over levels and points."""
    return uno_ext.msda_gather(value, shapes, loc, weight)
