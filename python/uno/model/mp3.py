"""The MP3 baseline for BEV semantic occupancy (Casas et al. 2021, as the UnO appendix describes it):
UnO's LiDAR encoder, a fully convolutional header that decodes the initial occupancy of each class and a
forward flow for each future time step, and future occupancy obtained by warping the initial occupancy
with the flow, step after step.

Grid: the header works on Z upsampled ``upsample`` times (the model's ROI, rows follow y). Times: the
header decodes steps k = 0..S at ``time_step`` seconds (S = horizon / time_step); a query between two
steps takes the linear interpolation of their occupancies, and bilinear interpolation in space.

Warping (forward, differentiable): the occupancy o of cell i at step k - 1 moves by the flow f_k(i)
(metres) and is spread bilinearly over the four cells around its destination with weights w; the
occupancy of cell j at step k is the probability that any contribution lands there,
1 - prod_i (1 - w_ij o_i) (contributions outside the grid are lost). One flow serves every class (one
motion mode; MP3's multi-modal motion is not modelled). The output is returned as logits of these
probabilities (clamped to [1e-6, 1 - 1e-6]) so that every BEV model trains with the same BCE.
"""

import torch
import torch.nn.functional as F
from torch import nn

from uno.model.config import ModelConfig
from uno.model.uno import UnO

EPS = 1e-6


def _conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU())


def warp_forward(occ: torch.Tensor, flow: torch.Tensor, cell: float) -> torch.Tensor:
    """Moves occupancy occ [B, C, H, W] (probabilities) by flow [B, 2, H, W] ((dx, dy) metres, cells of
    side ``cell``) -> [B, C, H, W] (module docstring)."""
    b, c, h, w = occ.shape
    rows = torch.arange(h, device=occ.device, dtype=flow.dtype)[:, None]
    cols = torch.arange(w, device=occ.device, dtype=flow.dtype)[None, :]
    u = cols + flow[:, 0] / cell                                           # [B, H, W] destination column
    v = rows + flow[:, 1] / cell
    u0, v0 = torch.floor(u), torch.floor(v)
    fu, fv = u - u0, v - v0
    log_free = occ.new_zeros(c, b * h * w)
    base = (torch.arange(b, device=occ.device) * h * w)[:, None, None]
    o = occ.permute(1, 0, 2, 3)                                            # [C, B, H, W]
    for du, dv, weight in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv),
                           (1, 1, fu * fv)):
        cu, cv = (u0 + du).long(), (v0 + dv).long()
        ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)                 # off the grid: lost (adds 0)
        index = (base + cv.clamp(0, h - 1) * w + cu.clamp(0, w - 1)).flatten()
        contrib = torch.log1p(-((weight * ok)[None] * o).clamp(max=1 - EPS))  # [C, B, H, W]
        log_free = log_free.index_add(1, index, contrib.flatten(1))
    return (1 - torch.exp(log_free)).view(c, b, h, w).permute(1, 0, 2, 3)


class MP3(nn.Module):
    """UnO's encoder + MP3's occupancy-and-flow header; queries [B, Q, 3] (x, y, t) -> logits [B, Q, C]."""

    def __init__(self, cfg: ModelConfig, classes: int, horizon: float = 3.0, time_step: float = 0.5,
                 upsample: int = 2):
        super().__init__()
        steps = round(horizon / time_step)
        if steps < 1 or abs(steps * time_step - horizon) > 1e-6:
            raise ValueError(f"MP3: argument 'time_step' ({time_step}) must divide 'horizon' ({horizon})")
        if not isinstance(upsample, int) or upsample < 1:
            raise ValueError(f"MP3: argument 'upsample' must be a positive integer, got {upsample!r}")
        self.cfg, self.classes, self.steps, self.time_step, self.upsample = cfg, classes, steps, time_step, upsample
        self.encoder = UnO(cfg)
        del self.encoder.decoder  # only the LiDAR encoder is shared
        f = cfg.features
        self.trunk = nn.Sequential(_conv(f, f), _conv(f, f))
        self.refine = _conv(f, f)
        self.out = nn.Conv2d(f, classes + 2 * steps, 1)
        nn.init.zeros_(self.out.weight)  # start from no motion and occupancy 0.5 everywhere
        nn.init.zeros_(self.out.bias)

    @property
    def cell(self) -> float:
        """Side of an output cell, metres."""
        return self.cfg.z_cell / self.upsample

    def encode(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """History points -> occupancy probabilities [B, S + 1, C, H, W] at the steps k * time_step."""
        z = self.encoder.encode(points, points_batch, batch_size).permute(0, 3, 1, 2)
        x = self.trunk(z)
        if self.upsample > 1:
            x = F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        x = self.out(self.refine(x)).float()
        occ = [torch.sigmoid(x[:, :self.classes])]
        flow = x[:, self.classes:].unflatten(1, (self.steps, 2))
        for k in range(self.steps):
            occ.append(warp_forward(occ[-1], flow[:, k], self.cell))
        return torch.stack(occ, 1)

    def decode(self, grids: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Grids from :meth:`encode` and queries [B, Q, 3] (x, y, t) -> logits [B, Q, C]."""
        if queries.dim() != 3 or queries.shape[-1] != 3:
            raise ValueError(f"MP3.decode: argument 'queries' must be [B, Q, 3] (x, y, t), got "
                             f"{tuple(queries.shape)}")
        b, s1, c, h, w = grids.shape
        (x_lo, x_hi), (y_lo, y_hi) = self.cfg.x_range, self.cfg.y_range
        gx = (queries[..., 0] - x_lo) / (x_hi - x_lo) * 2 - 1
        gy = (queries[..., 1] - y_lo) / (y_hi - y_lo) * 2 - 1
        grid = torch.stack([gx, gy], -1)[:, :, None].to(grids.dtype)      # [B, Q, 1, 2]
        at = F.grid_sample(grids.flatten(1, 2), grid, mode="bilinear", padding_mode="zeros",
                           align_corners=False)[..., 0].unflatten(1, (s1, c))  # [B, S + 1, C, Q]
        step = (queries[..., 2] / self.time_step).clamp(0, self.steps).to(grids.dtype)
        k0 = step.floor().clamp(max=self.steps - 1).long()
        frac = (step - k0)[:, None]                                        # [B, 1, Q]
        lo = at.gather(1, k0[:, None, None].expand(b, 1, c, -1))[:, 0]
        hi = at.gather(1, (k0 + 1)[:, None, None].expand(b, 1, c, -1))[:, 0]
        prob = lo * (1 - frac) + hi * frac                                 # [B, C, Q]
        return torch.logit(prob.clamp(EPS, 1 - EPS)).transpose(1, 2)

    def forward(self, points, points_batch, batch_size, queries):
        """History points [P, 4], points_batch [P] and queries [B, Q, 3] (x, y, t) -> logits [B, Q, C]."""
        return self.decode(self.encode(points, points_batch, batch_size), queries)
