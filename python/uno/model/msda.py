"""Multi-scale deformable attention (Zhu et al., ICLR 2021) fusing the backbone's three levels.

Every location of every level is a query; each head samples ``points`` locations per level around the
query's own position and sums them with softmax weights, through ``msda_gather`` (one call per layer
for every level, head and point).
"""

import math
from typing import List, Sequence, Tuple

import torch
from torch import nn

from uno.model import ops
from uno.model.config import ModelConfig


def pixel_centres(rows: int, cols: int, device=None) -> torch.Tensor:
    """Normalised (x, y) in (0, 1) of the centres of a rows x cols map, row-major -> [rows * cols, 2]."""
    y = (torch.arange(rows, device=device, dtype=torch.float32) + 0.5) / rows
    x = (torch.arange(cols, device=device, dtype=torch.float32) + 0.5) / cols
    return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1).reshape(-1, 2)


def sine_embedding(ref: torch.Tensor, channels: int) -> torch.Tensor:
    """Fixed sinusoidal embedding of normalised (x, y) [Q, 2] -> [Q, channels] (channels % 4 == 0)."""
    quarter = channels // 4
    freq = 10000.0 ** (-torch.arange(quarter, device=ref.device, dtype=torch.float32) / quarter)
    angles = 2 * math.pi * ref[:, :, None] * freq                   # [Q, 2, quarter]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(1)


class MultiScaleDeformableAttention(nn.Module):
    """query [B, Q, C], ref [Q, 2] normalised (x, y), value [B, Q_all, C] (the levels' tokens, row-major,
    concatenated) with ``shapes`` [(rows, cols)] per level -> [B, Q, C]."""

    def __init__(self, channels: int, levels: int, heads: int, points: int):
        super().__init__()
        self.heads, self.levels, self.points = heads, levels, points
        self.value_proj = nn.Linear(channels, channels)
        self.offsets = nn.Linear(channels, heads * levels * points * 2)
        self.weights = nn.Linear(channels, heads * levels * points)
        self.out_proj = nn.Linear(channels, channels)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's initialisation: fanned-out sampling offsets, uniform attention, Xavier projections."""
        # As Deformable DETR: head h starts looking along direction 2 pi h / heads, its points at 1, 2, ...
        # pixels; the attention starts uniform.
        nn.init.zeros_(self.offsets.weight)
        angle = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        direction = torch.stack([angle.cos(), angle.sin()], dim=-1)
        direction = direction / direction.abs().max(dim=-1, keepdim=True).values
        reach = torch.arange(1, self.points + 1, dtype=torch.float32)
        bias = direction[:, None, None, :] * reach[None, None, :, None]
        with torch.no_grad():
            self.offsets.bias.copy_(bias.expand(self.heads, self.levels, self.points, 2).flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        for proj in (self.value_proj, self.out_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def forward(self, query: torch.Tensor, ref: torch.Tensor, value: torch.Tensor,
                shapes: Sequence[Tuple[int, int]]) -> torch.Tensor:
        """query [B, Q, C], ref [Q, 2], value [B, Q_all, C] and per-level ``shapes`` -> [B, Q, C]."""
        b, q, c = query.shape
        h, lv, p = self.heads, self.levels, self.points
        d = c // h
        offsets = self.offsets(query).view(b, q, h, lv, p, 2)
        weights = torch.softmax(self.weights(query).view(b, q, h, lv * p), dim=-1).view(b, q, h, lv, p)
        value = self.value_proj(value).view(b, -1, h, d)
        # The reference point in each level's pixels (scalar products: no host-to-device copy).
        pixels = torch.stack([torch.stack((ref[:, 0] * cols, ref[:, 1] * rows), dim=-1)
                              for rows, cols in shapes], dim=1)                    # [Q, lv, 2]
        loc = pixels[None, :, None, :, None, :] + offsets                          # [B, Q, h, lv, p, 2]
        out = ops.sample_levels(value, shapes, loc, weights.to(loc.dtype))         # [B, Q, h, d]
        return self.out_proj(out.reshape(b, q, c))


class DeformableEncoderLayer(nn.Module):
    """Self-attention by multi-scale deformable attention, then a feed-forward layer; post-norm residuals.
    tokens [B, Q, C] -> same."""

    def __init__(self, cfg: ModelConfig, levels: int):
        super().__init__()
        c = cfg.features
        self.attention = MultiScaleDeformableAttention(c, levels, cfg.msda_heads, cfg.msda_points)
        self.norm1 = nn.LayerNorm(c)
        self.ffn = nn.Sequential(nn.Linear(c, cfg.msda_ffn), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout),
                                 nn.Linear(cfg.msda_ffn, c))
        self.norm2 = nn.LayerNorm(c)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, tokens: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor,
                shapes: Sequence[Tuple[int, int]]) -> torch.Tensor:
        """tokens and pos [B, Q, C], ref [Q, 2]: self-attention and feed-forward, post-norm -> [B, Q, C]."""
        attended = self.attention(tokens + pos.to(tokens.dtype), ref, tokens, shapes)
        tokens = self.norm1(tokens + self.dropout(attended))
        return self.norm2(tokens + self.dropout(self.ffn(tokens)))


class DeformableEncoder(nn.Module):
    """Fuses maps [B, rows_l, cols_l, C] (channels-last, one per level) -> maps of the same shapes."""

    def __init__(self, cfg: ModelConfig, levels: int):
        super().__init__()
        self.level_embed = nn.Parameter(torch.empty(levels, cfg.features))
        nn.init.normal_(self.level_embed)
        self.layers = nn.ModuleList(DeformableEncoderLayer(cfg, levels) for _ in range(cfg.msda_layers))

    def forward(self, maps: List[torch.Tensor]) -> List[torch.Tensor]:
        """maps [B, rows_l, cols_l, C], one per level -> fused maps of the same shapes."""
        b, c = maps[0].shape[0], maps[0].shape[-1]
        shapes = [tuple(m.shape[1:3]) for m in maps]
        tokens = torch.cat([m.reshape(b, -1, c) for m in maps], dim=1)
        ref = torch.cat([pixel_centres(rows, cols, tokens.device) for rows, cols in shapes])
        level_embed = torch.cat([self.level_embed[level].expand(rows * cols, c)
                                 for level, (rows, cols) in enumerate(shapes)])
        pos = sine_embedding(ref, c) + level_embed
        for layer in self.layers:
            tokens = layer(tokens, pos, ref, shapes)
        return [t.reshape(b, rows, cols, c) for t, (rows, cols) in
                zip(tokens.split([rows * cols for rows, cols in shapes], dim=1), shapes)]
