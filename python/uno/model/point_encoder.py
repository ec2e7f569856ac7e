"""Point MLP and BEV scatter: LiDAR points (x, y, z, t) -> a dense BEV feature grid."""

import torch
from torch import nn

from uno.model import ops
from uno.model.config import ModelConfig


class PointEncoder(nn.Module):
    """Encodes each point's normalised (x, y, z, t) by a small MLP into F features and sums the features of
    the points in each BEV cell (the paper's voxelization)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        layers, width = [], 4
        for hidden in cfg.point_mlp_widths:
            layers += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        layers.append(nn.Linear(width, cfg.features))
        self.mlp = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """points [P, 4] (x, y, z metres, t seconds), points_batch [P] int64 -> grid [B, ny, nx, F]."""
        feats = self.mlp(self.cfg.normalise(points))
        return ops.scatter_to_bev(points[:, :2], feats, points_batch, batch_size, self.cfg)
