"""Pure-PyTorch reference of ``voxelize_scatter``: cell indices in float64, ``index_add`` sums."""

from typing import Optional, Sequence, Tuple

import torch


def voxel_cells(coords: torch.Tensor, batch: torch.Tensor, lower: Sequence[float],
                voxel_size: Sequence[float], shape: Sequence[int],
                batch_size: int) -> torch.Tensor:
    """Flat cell index [N] int64 of (b, [iz,] iy, ix) per point, -1 for dropped points.

    ``i_d = floor((coord_d - lower_d) / voxel_d)`` in float64; a point is kept when every
    ``0 <= i_d < shape_d`` (NaN and inf fail this) and ``0 <= batch < batch_size``.
    """
    dev = coords.device
    lower_t = torch.tensor(lower, dtype=torch.float64, device=dev)
    voxel_t = torch.tensor(voxel_size, dtype=torch.float64, device=dev)
    shape_t = torch.tensor(shape, dtype=torch.float64, device=dev)
    idx = torch.floor((coords.double() - lower_t) / voxel_t)  # [N, D]
    inside = ((idx >= 0) & (idx < shape_t)).all(dim=1) & (batch >= 0) & (batch < batch_size)
    idx = torch.where(inside[:, None], idx, 0).long()
    flat = batch.clone()
    for d in reversed(range(len(shape))):  # row-major over (b, [z,] y, x)
        flat = flat * shape[d] + idx[:, d]
    return torch.where(inside, flat, -1)


def voxelize_scatter(coords: torch.Tensor, feats: torch.Tensor, batch: torch.Tensor,
                     lower: Sequence[float], voxel_size: Sequence[float], shape: Sequence[int],
                     batch_size: int, out_dtype: Optional[torch.dtype] = None
                     ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Same contract as :func:`uno_ext.voxelize_scatter`: returns (grid [B, (nz,) ny, nx, C],
    count [B, (nz,) ny, nx] int32, cell [N] int64). Sums accumulate in float32 (float64 for
    float64 feats) and are cast to ``out_dtype`` (default ``feats.dtype``) at the end."""
    cell = voxel_cells(coords, batch, lower, voxel_size, shape, batch_size)
    sizes = [batch_size] + list(reversed(list(shape)))
    num_cells = batch_size
    for s in shape:
        num_cells *= s
    acc_dtype = torch.float64 if feats.dtype == torch.float64 else torch.float32
    kept = cell >= 0
    grid = torch.zeros(num_cells, feats.shape[1], dtype=acc_dtype, device=feats.device)
    grid = grid.index_add(0, cell[kept], feats[kept].to(acc_dtype))
    count = torch.bincount(cell[kept], minlength=num_cells).int()
    out_dtype = feats.dtype if out_dtype is None else out_dtype
    return grid.to(out_dtype).view(*sizes, feats.shape[1]), count.view(sizes), cell
