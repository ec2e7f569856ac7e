"""UnO: LiDAR encoder (points -> BEV map Z) and implicit occupancy decoder (Z, (x, y, z, t) -> logit)."""

from typing import Dict

import torch
from torch import nn

import uno_ext
from uno.model.backbone import OUTPUT_BLOCKS, Backbone
from uno.model.config import ModelConfig
from uno.model.decoder import ImplicitDecoder
from uno.model.fpn import FeaturePyramid
from uno.model.msda import DeformableEncoder
from uno.model.point_encoder import PointEncoder
from uno_ext import checks as _checks

PARTS = ("point_encoder", "backbone", "msda", "fpn", "decoder")


class UnO(nn.Module):
    """The unsupervised 4D occupancy world model.

    ``encode`` turns the history sweeps into Z [B, H/4, W/4, F]; ``decode`` answers occupancy logits at any
    (x, y, z, t) queries from Z; ``forward`` does both. All coordinates are in the ego frame at the
    reference time, in metres, times in seconds relative to it.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        levels = len(OUTPUT_BLOCKS)
        self.point_encoder = PointEncoder(cfg)
        self.backbone = Backbone(cfg)
        self.msda = DeformableEncoder(cfg, levels)
        self.fpn = FeaturePyramid(cfg.features, levels)
        self.decoder = ImplicitDecoder(cfg)

    def encode(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """points [P, 4] (x, y, z, t), points_batch [P] int64 in [0, batch_size) -> Z [B, H/4, W/4, F]
        contiguous (channels-last)."""
        op = "UnO.encode"
        _checks.tensor(op, "points", points, dim=2, dtypes=_checks.FLOATS, sizes=(None, 4))
        _checks.tensor(op, "points_batch", points_batch, dim=1, dtypes=(torch.int64,),
                       sizes=(points.shape[0],))
        _checks.same_device(op, "points_batch", points_batch, "points", points)
        if not isinstance(batch_size, int) or batch_size <= 0:
            _checks.fail(op, "batch_size", f"must be a positive integer, got {batch_size!r}")
        _finite(op, "points", points)
        grid = self.point_encoder(points, points_batch, batch_size)          # [B, H, W, F]
        # The NCHW view of a [B, H, W, F] tensor is in channels_last memory format.
        levels = self.backbone(grid.permute(0, 3, 1, 2))
        fused = self.msda([level.permute(0, 2, 3, 1) for level in levels])
        return self.fpn(fused)

    def decode(self, z: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Z [B, H/4, W/4, F] from ``encode`` and queries [B, Q, 4] (x, y, z, t) -> logits [B, Q]."""
        op = "UnO.decode"
        rows, cols = self.cfg.z_shape
        _checks.tensor(op, "z", z, dim=4, sizes=(None, rows, cols, self.cfg.features))
        _checks.tensor(op, "queries", queries, dim=3, dtypes=_checks.FLOATS, sizes=(z.shape[0], None, 4))
        _checks.same_device(op, "queries", queries, "z", z)
        _finite(op, "queries", queries)
        return self.decoder(z, queries)

    def forward(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int,
                queries: torch.Tensor) -> torch.Tensor:
        """History points [P, 4] with points_batch [P] and queries [B, Q, 4] -> logits [B, Q]."""
        return self.decode(self.encode(points, points_batch, batch_size), queries)


def _finite(op: str, name: str, t: torch.Tensor) -> None:
    # Meta tensors (shape checks without data) have no values to test; training loops turn value
    # checks off (uno_ext.value_checks) so that a step never waits for the GPU; and a traced graph
    # (torch.export, torch.compile) has no branch on values: there the caller checks its inputs.
    if t.device.type == "meta" or not uno_ext.value_checks_enabled() or torch.compiler.is_compiling() \
            or torch.compiler.is_exporting():
        return
    if not torch.isfinite(t).all():
        _checks.fail(op, name, "must be finite, got NaN or infinite entries")


def parameter_counts(model: UnO) -> Dict[str, int]:
    """Parameters of each part of ``model`` (``PARTS``), of the ``encoder`` (all but the decoder) and in
    ``total``."""
    counts = {part: sum(p.numel() for p in getattr(model, part).parameters()) for part in PARTS}
    counts["encoder"] = sum(counts[part] for part in PARTS if part != "decoder")
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
