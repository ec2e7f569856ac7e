"""Pure-PyTorch reference of deformable_gather: the four bilinear corners gathered explicitly."""

from typing import Optional

import torch


def deformable_gather(value: torch.Tensor, loc: torch.Tensor,
                      weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Weighted sum over K bilinear samples of a channels-last map (see uno_ext.deformable_gather).

    value ``[B, H, W, C]``, loc ``[B, Q, K, 2]`` in pixels (centres at integer + 0.5, zero outside
    the map, non-finite locations contribute zero), weight ``[B, Q, K]`` or ``None`` -> ``[B, Q, C]``
    in value's dtype. Computed in float64 when value or loc is float64, else float32; memory is
    ``O(B * Q * K * C)``.
    """
    B, H, W, C = value.shape
    Q, K = loc.shape[1], loc.shape[2]
    acc = torch.promote_types(torch.promote_types(value.dtype, loc.dtype), torch.float32)
    rows = value.to(acc).reshape(B, H * W, C)
    x = loc[..., 0].to(acc) - 0.5  # corner-index coordinates: pixel centres at integers
    y = loc[..., 1].to(acc) - 0.5
    on_map = (x >= -1) & (x < W) & (y >= -1) & (y < H)  # false for NaN and inf
    # Off-map samples are moved to 0 so that they carry no NaN into the sums or the gradients.
    x = torch.where(on_map, x, torch.zeros_like(x))
    y = torch.where(on_map, y, torch.zeros_like(y))
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    scale = on_map.to(acc) if weight is None else on_map * weight.to(acc)
    out = torch.zeros(B, Q, K, C, dtype=acc, device=value.device)
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        cx, cy = x0 + dx, y0 + dy
        inside = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
        w = (fx if dx else 1 - fx) * (fy if dy else 1 - fy) * inside * scale
        index = (cy.clamp(0, H - 1) * W + cx.clamp(0, W - 1)).long().reshape(B, Q * K, 1)
        corner = torch.gather(rows, 1, index.expand(B, Q * K, C)).reshape(B, Q, K, C)
        out = out + w[..., None] * corner
    return out.sum(2).to(value.dtype)
