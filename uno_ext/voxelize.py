"""``voxelize_scatter``: sum per-point features into a dense BEV (2D) or 3D grid.

Registers the op's fake kernels and autograd; the CPU and CUDA kernels live in
``csrc/voxelize_scatter*.{cpp,cu}``.
"""

import math
from typing import Optional, Sequence, Tuple

import torch

from . import _checks

OP = "voxelize_scatter"
BACKWARD_OP = "voxelize_scatter_backward"


def _check_args(coords, feats, batch, lower, voxel_size, shape, batch_size, out_dtype):
    """The checks that need no tensor values (shared by the wrapper and the fake kernel).

    Returns the grid spec as lists of floats and ints, and batch_size as an int."""
    if isinstance(shape, (str, bytes)) or not hasattr(shape, "__len__") \
            or len(shape) not in (2, 3):
        _checks.fail(OP, "shape", f"must have 2 or 3 entries, got {shape!r}")
    dims = len(shape)
    shape = _checks.int_list(OP, "shape", shape, dims)
    lower = _checks.float_list(OP, "lower", lower, dims)
    voxel_size = _checks.float_list(OP, "voxel_size", voxel_size, dims, positive=True)
    batch_size = _checks.integer(OP, "batch_size", batch_size)
    if batch_size <= 0:
        _checks.fail(OP, "batch_size", f"must be positive, got {batch_size}")
    _checks.tensor(OP, "coords", coords, dim=2, dtypes=_checks.FLOATS, sizes=(None, dims))
    n = coords.shape[0]
    _checks.tensor(OP, "feats", feats)
    _checks.same_device(OP, "feats", feats, "coords", coords)
    _checks.tensor(OP, "feats", feats, dim=2, dtypes=_checks.FLOATS_AND_HALF, sizes=(n,))
    if feats.shape[1] == 0:
        _checks.fail(OP, "feats", f"must have at least one channel, got shape {tuple(feats.shape)}")
    _checks.tensor(OP, "batch", batch)
    _checks.same_device(OP, "batch", batch, "coords", coords)
    _checks.tensor(OP, "batch", batch, dim=1, dtypes=(torch.int64,), sizes=(n,))
    if batch_size * feats.shape[1] * math.prod(shape) >= 2 ** 62:
        _checks.fail(OP, "shape", f"gives a grid too large to index, got {list(shape)} with "
                     f"batch_size {batch_size} and {feats.shape[1]} channels")
    if out_dtype is not None and out_dtype not in _checks.FLOATS_AND_HALF:
        _checks.fail(OP, "out_dtype", f"must be float32, float64, bfloat16 or float16, got {out_dtype}")
    return lower, voxel_size, shape, batch_size


def voxelize_scatter(coords: torch.Tensor, feats: torch.Tensor, batch: torch.Tensor,
                     lower: Sequence[float], voxel_size: Sequence[float], shape: Sequence[int],
                     batch_size: int, out_dtype: Optional[torch.dtype] = None
                     ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sums point features into the cells of a dense grid.

    Args:
        coords: [N, D] float32|float64 positions in metres, (x, y[, z]) order; D = 2 or 3.
        feats: [N, C] float32|float64|bfloat16|float16 features (gradient flows to them).
        batch: [N] int64 batch item of each point, in [0, batch_size).
        lower: D floats, the grid's lower corner in metres, (x, y[, z]).
        voxel_size: D positive floats, cell edges in metres, (x, y[, z]).
        shape: D positive ints, cells per axis (nx, ny[, nz]).
        batch_size: B.
        out_dtype: dtype of the grid (default ``feats.dtype``); sums accumulate in float32
            (float64 for float64 feats) whatever it is.

    Returns:
        grid [B, (nz,) ny, nx, C] out_dtype, count [B, (nz,) ny, nx] int32 points per cell, and
        cell [N] int64, each point's flat index into the grid without C (-1 when dropped).
        A point's cell is ``floor((coord - lower) / voxel_size)`` in float64; points outside the
        half-open grid or with non-finite coordinates are dropped.
    """
    lower, voxel_size, shape, batch_size = _check_args(coords, feats, batch, lower, voxel_size,
                                                       shape, batch_size, out_dtype)
    # Value checks need the data (a device sync on CUDA); a compiled graph, value_checks(False) and
    # meta tensors skip them, and the kernels drop out-of-range batch entries instead of writing
    # out of bounds.
    if _checks.value_checks_enabled() and batch.numel() > 0 and batch.device.type != "meta":
        lo, hi = torch.stack(torch.aminmax(batch)).tolist()  # one device sync
        if lo < 0 or hi >= batch_size:
            _checks.fail(OP, "batch", f"must lie in [0, {batch_size}), got values in [{lo}, {hi}]")
    return torch.ops.uno.voxelize_scatter(coords, feats, batch, lower, voxel_size, shape,
                                          batch_size, out_dtype)


@torch.library.register_fake("uno::voxelize_scatter")
def _voxelize_scatter_fake(coords, feats, batch, lower, voxel_size, shape, batch_size,
                           out_dtype=None):
    _check_args(coords, feats, batch, lower, voxel_size, shape, batch_size, out_dtype)
    sizes = [batch_size] + list(reversed(shape))
    grid = feats.new_empty(sizes + [feats.shape[1]],
                           dtype=feats.dtype if out_dtype is None else out_dtype)
    count = feats.new_empty(sizes, dtype=torch.int32)
    cell = feats.new_empty([coords.shape[0]], dtype=torch.int64)
    return grid, count, cell


@torch.library.register_fake("uno::voxelize_scatter_backward")
def _voxelize_scatter_backward_fake(grad_grid, cell, feats_dtype):
    # The checks of csrc/voxelize_scatter.cpp, in its order.
    _checks.tensor(BACKWARD_OP, "grad_grid", grad_grid, dtypes=_checks.FLOATS_AND_HALF)
    if grad_grid.dim() not in (4, 5):
        _checks.fail(BACKWARD_OP, "grad_grid", "must have 4 or 5 dimensions [B, (nz,) ny, nx, C], "
                     f"got shape {tuple(grad_grid.shape)}")
    _checks.tensor(BACKWARD_OP, "cell", cell)
    _checks.same_device(BACKWARD_OP, "cell", cell, "grad_grid", grad_grid)
    _checks.tensor(BACKWARD_OP, "cell", cell, dim=1, dtypes=(torch.int64,))
    if feats_dtype not in _checks.FLOATS_AND_HALF:
        _checks.fail(BACKWARD_OP, "feats_dtype",
                     f"must be float32, float64, bfloat16 or float16, got {feats_dtype}")
    return grad_grid.new_empty([cell.shape[0], grad_grid.shape[-1]], dtype=feats_dtype)


def _setup_context(ctx, inputs, output):
    ctx.feats_dtype = inputs[1].dtype
    ctx.save_for_backward(output[2])


def _backward(ctx, grad_grid, grad_count, grad_cell):
    (cell,) = ctx.saved_tensors
    grad_feats = None
    if ctx.needs_input_grad[1]:
        grad_feats = torch.ops.uno.voxelize_scatter_backward(grad_grid, cell, ctx.feats_dtype)
    # Cells are piecewise constant in coords: no gradient to them (or to anything but feats).
    return None, grad_feats, None, None, None, None, None, None


torch.library.register_autograd("uno::voxelize_scatter", _backward, setup_context=_setup_context)
