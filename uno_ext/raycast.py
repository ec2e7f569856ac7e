"""grid_raycast: segments traversed through a 3D voxel grid (Amanatides-Woo).

Grids are ``[nz, ny, nx]``; ``lower`` and ``voxel_size`` (metres) and ``shape`` are in (x, y, z)
order, and cell (ix, iy, iz) covers ``[lower + i * voxel, lower + (i + 1) * voxel)`` on each axis.
A segment passes through a cell when it spends a positive length inside it (touching a face is not
entering). Neither op has a gradient.
"""

import math
from typing import Optional, Sequence

import torch

from . import _checks

FIRST_HIT = "grid_raycast_first_hit"
VISIBILITY = "grid_raycast_visibility"
UNKNOWN, FREE, OCCUPIED = 0, 1, 2  # visibility codes, ordered so that rays combine by max


def _check_rays(op: str, origins, ends, ends_name: str) -> None:
    _checks.tensor(op, "origins", origins, dim=2, dtypes=_checks.FLOATS, sizes=(None, 3))
    _checks.tensor(op, ends_name, ends, dim=2, sizes=(origins.shape[0], 3))
    _checks.same_dtype(op, ends_name, ends, "origins", origins)
    _checks.same_device(op, ends_name, ends, "origins", origins)


def _check_first_hit(origins, ends, occupancy, lower, voxel_size) -> None:
    _check_rays(FIRST_HIT, origins, ends, "ends")
    _checks.tensor(FIRST_HIT, "occupancy", occupancy, dim=3, dtypes=(torch.bool,))
    _checks.same_device(FIRST_HIT, "occupancy", occupancy, "origins", origins)
    _checks.float_list(FIRST_HIT, "lower", lower, 3)
    _checks.float_list(FIRST_HIT, "voxel_size", voxel_size, 3, positive=True)


def _check_visibility(origins, points, lower, voxel_size, shape) -> None:
    _check_rays(VISIBILITY, origins, points, "points")
    shape = _checks.int_list(VISIBILITY, "shape", shape, 3)
    if math.prod(shape) >= 2**62:
        _checks.fail(VISIBILITY, "shape", f"gives a grid too large to index, got {shape}")
    _checks.float_list(VISIBILITY, "lower", lower, 3)
    _checks.float_list(VISIBILITY, "voxel_size", voxel_size, 3, positive=True)


def grid_raycast_first_hit(origins: torch.Tensor, ends: torch.Tensor, occupancy: torch.Tensor,
                           lower: Sequence[float], voxel_size: Sequence[float]) -> torch.Tensor:
    """Depth of the first occupied cell along each segment origin -> end.

    Args:
        origins, ends: ``[R, 3]`` float32 or float64, metres.
        occupancy: ``[nz, ny, nx]`` bool, any strides: read in place, never copied (an
            ``expand``-ed grid of 2^31 cells costs no memory).
        lower, voxel_size: 3 floats each, metres, (x, y, z).

    Returns:
        ``[R]`` in origins' dtype: distance in metres from the origin to where the segment first
        enters an occupied cell (0 when it starts in one); ``inf`` when it enters none, or when
        the ray has a non-finite coordinate. Parts of the segment outside the grid are skipped.
    """
    _check_first_hit(origins, ends, occupancy, lower, voxel_size)
    return torch.ops.uno.grid_raycast_first_hit(origins, ends, occupancy, _floats(lower),
                                                _floats(voxel_size))


def grid_raycast_visibility(origins: torch.Tensor, points: torch.Tensor, lower: Sequence[float],
                            voxel_size: Sequence[float], shape: Sequence[int]) -> torch.Tensor:
    """Unknown / free / occupied codes of a grid seen by rays origin -> point.

    Args:
        origins, points: ``[R, 3]`` float32 or float64, metres (sensor origins and returns).
        lower, voxel_size: 3 floats each, metres, (x, y, z).
        shape: ``(nx, ny, nz)`` cells.

    Returns:
        ``[nz, ny, nx]`` uint8: ``OCCUPIED`` (2) where a point lies, else ``FREE`` (1) where a segment
        passes through, else ``UNKNOWN`` (0). Rays with a non-finite coordinate are skipped.
    """
    _check_visibility(origins, points, lower, voxel_size, shape)
    return torch.ops.uno.grid_raycast_visibility(origins, points, _floats(lower),
                                                 _floats(voxel_size), [int(n) for n in shape])


def grid_raycast(origins: torch.Tensor, ends: torch.Tensor, lower: Sequence[float],
                 voxel_size: Sequence[float], mode: str = "first_hit",
                 occupancy: Optional[torch.Tensor] = None,
                 shape: Optional[Sequence[int]] = None) -> torch.Tensor:
    """``grid_raycast_first_hit`` (mode ``"first_hit"``, needs ``occupancy``) or
    ``grid_raycast_visibility`` (mode ``"visibility"``, needs ``shape``; ``ends`` are the points)."""
    if mode == "first_hit":
        if occupancy is None:
            _checks.fail("grid_raycast", "occupancy", "is required for mode 'first_hit'")
        if shape is not None:
            _checks.fail("grid_raycast", "shape",
                         "must be None for mode 'first_hit' (occupancy gives the grid's shape)")
        return grid_raycast_first_hit(origins, ends, occupancy, lower, voxel_size)
    if mode == "visibility":
        if shape is None:
            _checks.fail("grid_raycast", "shape", "is required for mode 'visibility'")
        if occupancy is not None:
            _checks.fail("grid_raycast", "occupancy", "must be None for mode 'visibility'")
        return grid_raycast_visibility(origins, ends, lower, voxel_size, shape)
    _checks.fail("grid_raycast", "mode", f"must be 'first_hit' or 'visibility', got {mode!r}")


def _floats(v) -> list:
    return [float(x) for x in v]


@torch.library.register_fake("uno::grid_raycast_first_hit")
def _first_hit_fake(origins, ends, occupancy, lower, voxel_size):
    _check_first_hit(origins, ends, occupancy, lower, voxel_size)
    return origins.new_empty(origins.shape[0])


@torch.library.register_fake("uno::grid_raycast_visibility")
def _visibility_fake(origins, points, lower, voxel_size, shape):
    _check_visibility(origins, points, lower, voxel_size, shape)
    nx, ny, nz = shape
    return origins.new_empty((nz, ny, nx), dtype=torch.uint8)
