"""Visibility grids of the geometric 4D occupancy evaluation (paper §4.3): which cells of a regular
grid one time's LiDAR sweep saw as free or occupied, by ray tracing each return from its own origin.

The grid is the evaluation's point grid: the query points are its cell centres, so a point's
visibility is its cell's code (``uno_ext.UNKNOWN`` / ``FREE`` / ``OCCUPIED``).
"""

import math
import os
from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

import torch

import uno_ext

CODE_BYTES = 1  # uint8 per cell


@dataclass(frozen=True)
class EvalGrid:
    """A square of ``extent`` metres centred on the ego (x, y) by ``z_range`` metres, in cubic cells
    of ``voxel`` metres; cells are laid out [nz, ny, nx] (flat index (iz * ny + iy) * nx + ix)."""

    extent: float = 80.0
    voxel: float = 0.2
    z_range: Tuple[float, float] = (0.0, 3.0)

    def __post_init__(self):
        lo, hi = self.z_range
        if not (math.isfinite(self.extent) and math.isfinite(self.voxel) and self.voxel > 0
                and self.extent >= self.voxel and math.isfinite(lo) and math.isfinite(hi)
                and hi - lo >= self.voxel):
            raise ValueError(f"EvalGrid: need finite extent >= voxel > 0 and z_range spanning at "
                             f"least one voxel, got extent {self.extent}, voxel {self.voxel}, "
                             f"z_range {self.z_range}")

    @property
    def shape(self) -> Tuple[int, int, int]:
        """(nx, ny, nz): cells per axis (the extent rounded to whole cells)."""
        n = round(self.extent / self.voxel)
        return n, n, round((self.z_range[1] - self.z_range[0]) / self.voxel)

    @property
    def lower(self) -> Tuple[float, float, float]:
        """(x, y, z) of the grid's lower corner, metres in the ego frame."""
        nx, ny, _ = self.shape
        return (-nx * self.voxel / 2, -ny * self.voxel / 2, float(self.z_range[0]))

    @property
    def cells(self) -> int:
        """Number of cells, nx * ny * nz."""
        nx, ny, nz = self.shape
        return nx * ny * nz

    def centres(self, flat: torch.Tensor) -> torch.Tensor:
        """[N, 3] float32 centres (metres) of the cells with flat indices ``flat`` [N] int64."""
        nx, ny, _ = self.shape
        ix, iy, iz = flat % nx, (flat // nx) % ny, flat // (nx * ny)
        index = torch.stack([ix, iy, iz], 1).double()
        lower = torch.tensor(self.lower, dtype=torch.float64, device=flat.device)
        return (lower + (index + 0.5) * self.voxel).float()


def sweep_times(sample: Dict) -> torch.Tensor:
    """[S] each ray sweep's time in seconds after t': its earliest emission time (``rays_sweep``
    numbers the sweeps 0 (current), 1, 2, ...)."""
    sweep, time = sample["rays_sweep"], sample["rays_time"].double()
    count = int(sweep.max()) + 1 if len(sweep) else 0
    return torch.full((count,), math.inf, dtype=torch.float64).scatter_reduce(
        0, sweep, time, reduce="amin")


def sweep_rays(sample: Dict, t: float, tolerance: float, where: str) -> Tuple[torch.Tensor, torch.Tensor]:
    """(origins [R, 3], points [R, 3]) of the sweep(s) starting within ``tolerance`` s of time ``t``.

    Raises ValueError naming ``where`` (the window) when no sweep with a return is there.
    """
    starts = sweep_times(sample)
    near = torch.nonzero((starts - t).abs() <= tolerance).flatten()
    rays = torch.isin(sample["rays_sweep"], near)
    if not rays.any():
        found = ", ".join(f"{s:.2f}" for s in starts[torch.isfinite(starts)].tolist()) or "none"
        raise ValueError(f"{where}: no LiDAR return in a sweep at t = {t:g} s (+-{tolerance:g} s); "
                         f"sweeps start at [{found}] s. Evaluate windows whose future sweeps "
                         f"include every evaluation time (e.g. future_stride 1)")
    return sample["rays_origin"][rays], sample["rays_point"][rays]


def visibility_codes(origins: torch.Tensor, points: torch.Tensor, grid: EvalGrid,
                     device: torch.device) -> torch.Tensor:
    """[nz, ny, nx] uint8 codes on ``device``: OCCUPIED where a return lies, else FREE where a ray
    passes through (from its own origin to its return), else UNKNOWN."""
    return uno_ext.grid_raycast_visibility(origins.to(device), points.to(device), list(grid.lower),
                                           [grid.voxel] * 3, list(grid.shape))


def check_memory(grid: EvalGrid, times: Sequence[float], bytes_per_point: int, device: torch.device,
                 available: int) -> int:
    """Bytes one window's evaluation needs at most (every cell of every time a query point); raises
    MemoryError saying how much when that exceeds ``available`` bytes on ``device``."""
    need = grid.cells * len(times) * (CODE_BYTES + bytes_per_point)
    if need > available:
        nx, ny, nz = grid.shape
        raise MemoryError(
            f"geometric occupancy eval: a window needs up to {need / 2**30:.2f} GiB on {device} "
            f"({nx} x {ny} x {nz} cells x {len(times)} times x {CODE_BYTES + bytes_per_point} B), "
            f"{available / 2**30:.2f} GiB are available; use a coarser voxel, a smaller extent "
            f"or z_range")
    return need


def available_bytes(device: torch.device) -> int:
    """Free memory on ``device``: CUDA's free bytes, or the host's available physical memory."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
