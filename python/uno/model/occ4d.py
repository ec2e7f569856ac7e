"""A 4D-Occ-style world model: the voxel-grid occupancy forecaster trained with differentiable depth
rendering of Khurana et al. (CVPR 2023, "Point Cloud Forecasting as a Proxy for 4D Occupancy
Forecasting"), written from the paper's description; the baseline of the paper's §4.3 (Fig. 4).

- Input: the H history sweeps, each voxelized into a binary occupancy grid in the ego frame at t'
  (cells of ``voxel_size`` over ``x_range`` x ``y_range`` x ``z_range``), stacked with time and
  height as channels: [B, H * nz, ny, nx].
- Network: a 2D convolutional encoder-decoder (U-Net shape: stride-2 blocks down, transposed
  convolutions up, skip connections) that maps it to occupancy logits of every output time:
  [B, T * nz, ny, nx], viewed as [B, T, nz, ny, nx] (``encode``).
- Training: every future LiDAR ray is rendered through the grid of its sweep's output time:
  samples every ``render_step`` m from the sensor out to ``max_depth``, each with the probability of
  the cell holding it (0 outside the grid); the expected depth (``uno_ext.render_depth``, "expected":
  sum_i d_i T_i o_i) plus the mass that escapes every sample, T_S, at the last sample's depth; an L1
  loss against the return's depth (``training_objective``).
- Occupancy anywhere (``decode``): the probability of the cell holding (x, y, z) in the output time
  nearest t; points outside the grid get logit ``OUTSIDE_LOGIT`` (probability 0).
"""

import math
from dataclasses import dataclass
from typing import Tuple

import torch
from torch import nn

import uno_ext
from uno.registry import named_preset
from uno_ext import checks as _checks

OUTSIDE_LOGIT = -30.0
HIT_TOLERANCE = 1.0  # metres: a rendered depth this close to the return counts as right in the logs


@dataclass
class Occ4DConfig:
    """Shapes of a 4D-Occ-style model; lengths in metres, times in seconds after t'."""

    x_range: Tuple[float, float] = (-70.0, 70.0)
    y_range: Tuple[float, float] = (-70.0, 70.0)
    z_range: Tuple[float, float] = (-4.5, 4.5)
    voxel_size: float = 0.2
    history: int = 5  # history sweeps the input stacks (the window's H)
    times: Tuple[float, ...] = (0.6, 1.2, 1.8, 2.4, 3.0)  # output times
    widths: Tuple[int, ...] = (64, 128, 256)  # channels per resolution level (each halves H, W)
    render_step: float = 0.2  # metres between render samples
    max_depth: float = 70.0
    rays_per_window: int = 16384  # future rays rendered per window and step

    def __post_init__(self):
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                _fail(name, f"must be (low, high) with low < high, got {getattr(self, name)}")
            setattr(self, name, (lo, hi))
        self.times = tuple(float(t) for t in self.times)
        self.widths = tuple(int(w) for w in self.widths)
        if not self.times or list(self.times) != sorted(set(self.times)):
            _fail("times", f"must be increasing and non-empty, got {self.times}")
        for name in ("voxel_size", "render_step", "max_depth"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                _fail(name, f"must be positive, got {getattr(self, name)}")
        if self.history < 1 or self.rays_per_window < 1 or not self.widths or min(self.widths) < 1:
            _fail("history", "history, rays_per_window and widths must be positive")
        stride = 2 ** (len(self.widths) - 1)
        for name, (lo, hi) in (("x_range", self.x_range), ("y_range", self.y_range),
                               ("z_range", self.z_range)):
            cells = (hi - lo) / self.voxel_size
            if abs(cells - round(cells)) > 1e-6 or (name != "z_range" and round(cells) % stride):
                _fail(name, f"must span a whole number of {self.voxel_size} m cells (x and y: a "
                            f"multiple of {stride}), got {cells:g}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "Occ4DConfig":
        """The named preset (``paper``, ``small`` or ``cpu``) with optional field overrides."""
        return named_preset(PRESETS, name, "Occ4DConfig.preset", **overrides)

    @property
    def shape(self) -> Tuple[int, int, int]:
        """(nx, ny, nz) cells."""
        return tuple(round((hi - lo) / self.voxel_size)
                     for lo, hi in (self.x_range, self.y_range, self.z_range))

    @property
    def samples(self) -> int:
        """Depth samples per rendered ray: every render_step metres from 0 to max_depth."""
        return int(self.max_depth / self.render_step) + 1


PRESETS = {
    # 140 m x 140 m x 9 m at 0.2 m, 5 history sweeps, output every 0.6 s to 3 s.
    "paper": Occ4DConfig(),
    # For 2 CPU cores: 40 m x 40 m x 6 m at 0.4 m (100 x 100 x 15 cells), the small UnO's 3 sweeps.
    "small": Occ4DConfig(x_range=(-20.0, 20.0), y_range=(-20.0, 20.0), z_range=(-2.0, 4.0),
                         voxel_size=0.4, history=3, widths=(16, 32, 64), render_step=0.4,
                         max_depth=40.0, rays_per_window=2048),
    # The CPU study's: the `cpu` UnO's 48 m x 48 m ROI, 6 m high, at 0.6 m (80 x 80 x 10 cells), 18 m deep.
    "cpu": Occ4DConfig(x_range=(-16.0, 32.0), y_range=(-24.0, 24.0), z_range=(-2.0, 4.0),
                       voxel_size=0.6, history=3, widths=(16, 32, 64), render_step=0.3,
                       max_depth=18.0, rays_per_window=2048),
}


def _fail(name: str, what: str) -> None:
    raise ValueError(f"Occ4DConfig: argument '{name}' {what}")


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(min(8, cout), cout),
                         nn.ReLU(inplace=True), nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
                         nn.GroupNorm(min(8, cout), cout), nn.ReLU(inplace=True))


class Occ4D(nn.Module):
    """``encode(points, points_batch, batch_size)`` -> logits [B, T, nz, ny, nx];
    ``decode(grid, queries [B, Q, 4])`` -> logits [B, Q]; ``forward(points, points_batch, batch_size,
    rays [B, R, 7])`` -> rendered depth [B, R] (rays: origin xyz, unit direction xyz, output time
    index), the input of ``training_objective``."""

    def __init__(self, cfg: Occ4DConfig):
        super().__init__()
        self.cfg = cfg
        nx, ny, nz = cfg.shape
        w = cfg.widths
        self.down = nn.ModuleList([_block(cfg.history * nz, w[0])] +
                                  [_block(w[i - 1], w[i], stride=2) for i in range(1, len(w))])
        self.up = nn.ModuleList([nn.ConvTranspose2d(w[i], w[i - 1], 2, stride=2) for i in range(len(w) - 1, 0, -1)])
        self.merge = nn.ModuleList([_block(2 * w[i - 1], w[i - 1]) for i in range(len(w) - 1, 0, -1)])
        self.head = nn.Conv2d(w[0], len(cfg.times) * nz, 1)

    # --- input ------------------------------------------------------------------------------

    def voxelize(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """History points [P, 4] (x, y, z, t) -> binary occupancy [B, H * nz, ny, nx] float32; the
        sweep of a point is the rank of its time among its window's sweep times (0 = newest); sweeps
        past the H newest are left out."""
        cfg = self.cfg
        nx, ny, nz = cfg.shape
        lower = torch.tensor([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]], device=points.device)
        cell = torch.floor((points[:, :3] - lower) / cfg.voxel_size).long()
        n = torch.tensor([nx, ny, nz], device=points.device)
        rank = torch.zeros(len(points), dtype=torch.int64, device=points.device)
        for b in range(batch_size):
            mine = points_batch == b
            times, inverse = torch.unique(points[mine, 3], return_inverse=True)
            rank[mine] = len(times) - 1 - inverse
        keep = ((cell >= 0) & (cell < n)).all(1) & (rank < cfg.history)
        cell, rank, b = cell[keep], rank[keep], points_batch[keep]
        grid = torch.zeros(batch_size * cfg.history * nz * ny * nx, device=points.device)
        flat = (((b * cfg.history + rank) * nz + cell[:, 2]) * ny + cell[:, 1]) * nx + cell[:, 0]
        grid[flat] = 1.0
        return grid.view(batch_size, cfg.history * nz, ny, nx)

    # --- the world model ----------------------------------------------------------------------

    def encode(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """History points [P, 4], points_batch [P] int64 -> occupancy logits [B, T, nz, ny, nx]."""
        op = "Occ4D.encode"
        _checks.tensor(op, "points", points, dim=2, dtypes=_checks.FLOATS, sizes=(None, 4))
        _checks.tensor(op, "points_batch", points_batch, dim=1, dtypes=(torch.int64,),
                       sizes=(points.shape[0],))
        if not isinstance(batch_size, int) or batch_size <= 0:
            _checks.fail(op, "batch_size", f"must be a positive integer, got {batch_size!r}")
        x = self.voxelize(points.float(), points_batch, batch_size)
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        for up, merge, skip in zip(self.up, self.merge, reversed(skips[:-1])):
            x = merge(torch.cat([up(x), skip], 1))
        nx, ny, nz = self.cfg.shape
        return self.head(x).view(batch_size, len(self.cfg.times), nz, ny, nx)

    def _lookup(self, grid: torch.Tensor, xyz: torch.Tensor, time_index: torch.Tensor) -> torch.Tensor:
        """Logits of grid [B, T, nz, ny, nx] at xyz [B, N, 3] in output times time_index [B, N];
        OUTSIDE_LOGIT outside the grid."""
        cfg = self.cfg
        nx, ny, nz = cfg.shape
        lower = torch.tensor([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]], device=xyz.device,
                             dtype=xyz.dtype)
        cell = torch.floor((xyz - lower) / cfg.voxel_size).long()
        n = torch.tensor([nx, ny, nz], device=xyz.device)
        inside = ((cell >= 0) & (cell < n)).all(-1)
        cell = torch.minimum(cell.clamp(min=0), n - 1)
        b = torch.arange(grid.shape[0], device=xyz.device)[:, None].expand_as(time_index)
        flat = (((b * len(cfg.times) + time_index) * nz + cell[..., 2]) * ny + cell[..., 1]) * nx + cell[..., 0]
        logits = grid.reshape(-1)[flat.reshape(-1)].view(flat.shape)
        return torch.where(inside, logits, torch.full_like(logits, OUTSIDE_LOGIT))

    def nearest_time(self, t: torch.Tensor) -> torch.Tensor:
        """Index of the output time nearest each time t (seconds)."""
        times = torch.tensor(self.cfg.times, device=t.device, dtype=t.dtype)
        return (t[..., None] - times).abs().argmin(-1)

    def decode(self, grid: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """grid from ``encode`` and queries [B, Q, 4] (x, y, z, t) -> occupancy logits [B, Q]."""
        _checks.tensor("Occ4D.decode", "queries", queries, dim=3, dtypes=_checks.FLOATS,
                       sizes=(grid.shape[0], None, 4))
        return self._lookup(grid, queries[..., :3], self.nearest_time(queries[..., 3]))

    def render(self, grid: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """Expected depth [B, R] (metres) of rays [B, R, 7] (origin, unit direction, time index)
        through grid [B, T, nz, ny, nx]: render_depth's expected depth plus the escaping mass at the
        last sample's depth."""
        cfg = self.cfg
        depth = torch.arange(cfg.samples, device=rays.device, dtype=torch.float32) * cfg.render_step
        xyz = rays[..., None, :3] + rays[..., None, 3:6] * depth[:, None]  # [B, R, S, 3]
        B, R, S = xyz.shape[:3]
        k = rays[..., 6].long()[..., None].expand(B, R, S)
        logits = self._lookup(grid, xyz.reshape(B, R * S, 3), k.reshape(B, R * S))
        occ = torch.sigmoid(logits.float()).view(B * R, S).contiguous()
        expected = uno_ext.render_depth(occ, cfg.render_step, "expected")
        escape = torch.exp(torch.log1p(-occ.clamp(max=1 - 1e-6)).sum(1))
        return (expected + escape * depth[-1]).view(B, R)

    def forward(self, points: torch.Tensor, points_batch: torch.Tensor, batch_size: int,
                rays: torch.Tensor) -> torch.Tensor:
        """History points [P, 4], points_batch [P] and rays [B, R, 7] -> expected depth [B, R] (metres)."""
        return self.render(self.encode(points, points_batch, batch_size), rays)

    @staticmethod
    def training_objective(depth: torch.Tensor, target: torch.Tensor):
        """(mean L1 depth error, hits [2, 2]): the trainer's objective for this model. hits row 0 is
        (rays rendered within HIT_TOLERANCE of their return, rays); row 1 is unused (zeros)."""
        error = (depth.float() - target.float()).abs()
        right = (error.detach() < HIT_TOLERANCE).sum().float()
        hits = torch.stack([torch.stack([right, torch.tensor(float(error.numel()), device=error.device)]),
                            torch.zeros(2, device=error.device)])
        return error.mean(), hits
