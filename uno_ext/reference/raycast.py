"""Reference grid_raycast: all plane crossings of every ray, sorted into intervals.

A ray's crossings with every cell plane split its part inside the grid into intervals, each inside
one cell: the cell holding the interval's midpoint. That cell is found by counting, per axis, the
planes the ray has crossed by the interval's start, which stays exact where rounding the midpoint's
position would not (intervals of a few ulps next to cell corners). Arithmetic is float64 with the kernels' formulas
(csrc/grid_raycast.h), so the crossing parameters agree with theirs bit for bit. Memory is
O(rays x (nx + ny + nz)), processed in chunks of rays: meant for tests and benchmarks.
"""

import torch

_RAYS_PER_CHUNK = 2048


def _grid(lower, voxel_size, shape, device):
    lower = torch.tensor([float(x) for x in lower], dtype=torch.float64, device=device)
    voxel = torch.tensor([float(x) for x in voxel_size], dtype=torch.float64, device=device)
    return lower, voxel, [int(n) for n in shape]


def _intervals(o, e, lower, voxel, shape):
    """Cells along segments o -> e ([R, 3] float64, finite).

    Returns (start [R, M] ray parameter where each interval begins, cell [R, M] flat index,
    valid [R, M]: the interval has positive length inside the grid), intervals in ray order.
    """
    d = e - o
    parallel = d == 0
    inv_d = torch.where(parallel, torch.zeros_like(d), 1.0 / torch.where(parallel, 1.0, d))
    t_enter = torch.zeros_like(d[:, 0])
    t_exit = torch.ones_like(d[:, 0])
    inside = torch.ones_like(parallel[:, 0])
    crossings = []  # per axis: [R, n + 1] parameter at which the ray crosses plane k
    for a, n in enumerate(shape):
        planes = lower[a] + torch.arange(n + 1, dtype=torch.float64, device=o.device) * voxel[a]
        t = (planes[None, :] - o[:, a, None]) * inv_d[:, a, None]
        crossings.append(t)
        near, far = torch.minimum(t[:, 0], t[:, -1]), torch.maximum(t[:, 0], t[:, -1])
        t_enter = torch.where(parallel[:, a], t_enter, torch.maximum(t_enter, near))
        t_exit = torch.where(parallel[:, a], t_exit, torch.minimum(t_exit, far))
        in_slab = (o[:, a] >= planes[0]) & (o[:, a] < planes[-1])
        inside &= ~parallel[:, a] | in_slab
    inside &= t_enter < t_exit

    # Breakpoints: entry, exit and every crossing strictly between them, sorted.
    between = [torch.where((t > t_enter[:, None]) & (t < t_exit[:, None]) & ~parallel[:, a, None],
                           t, t_exit[:, None]) for a, t in enumerate(crossings)]
    breaks = torch.cat([t_enter[:, None], *between, t_exit[:, None]], 1).sort(1).values
    start, stop = breaks[:, :-1], breaks[:, 1:]

    cell = torch.zeros_like(start, dtype=torch.int64)
    for a in reversed(range(3)):
        n = shape[a]
        t = crossings[a]
        forward = d[:, a] > 0
        ascending = torch.where(forward[:, None], t, t.flip(1))
        crossed = torch.searchsorted(ascending.contiguous(), start.contiguous(), right=True)
        index = torch.where(forward[:, None], crossed - 1, n - crossed)
        at_origin = torch.floor((o[:, a] - lower[a]) / voxel[a]).long()
        index = torch.where(parallel[:, a, None], at_origin[:, None], index).clamp(0, n - 1)
        cell = cell * n + index
    return start, cell, (stop > start) & inside[:, None]


def _finite_rays(origins, ends):
    o, e = origins.double(), ends.double()
    finite = torch.isfinite(o).all(1) & torch.isfinite(e).all(1)
    return o, e, finite.nonzero()[:, 0]


def grid_raycast_first_hit(origins, ends, occupancy, lower, voxel_size):
    """Same contract as :func:`uno_ext.grid_raycast_first_hit`."""
    nz, ny, nx = occupancy.shape
    lower, voxel, shape = _grid(lower, voxel_size, (nx, ny, nz), origins.device)
    o, e, rays = _finite_rays(origins, ends)
    depth = torch.full((origins.shape[0],), float("inf"), dtype=torch.float64,
                       device=origins.device)
    if occupancy.numel() == 0:
        return depth.to(origins.dtype)
    occupied = occupancy.reshape(-1)
    for chunk in rays.split(_RAYS_PER_CHUNK):
        start, cell, valid = _intervals(o[chunk], e[chunk], lower, voxel, shape)
        hit = valid & occupied[cell]
        first = hit.int().argmax(1)  # argmax returns the first maximum
        t = start.gather(1, first[:, None])[:, 0]
        d = e[chunk] - o[chunk]
        length = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]).sqrt()
        depth[chunk] = torch.where(hit.any(1), t * length, float("inf"))
    return depth.to(origins.dtype)


def grid_raycast_visibility(origins, points, lower, voxel_size, shape):
    """Same contract as :func:`uno_ext.grid_raycast_visibility`."""
    lower, voxel, shape = _grid(lower, voxel_size, shape, origins.device)
    nx, ny, nz = shape
    codes = torch.zeros(nz * ny * nx, dtype=torch.uint8, device=origins.device)
    o, p, rays = _finite_rays(origins, points)
    for chunk in rays.split(_RAYS_PER_CHUNK):
        _, cell, valid = _intervals(o[chunk], p[chunk], lower, voxel, shape)
        codes[cell[valid]] = 1
    index = torch.floor((p[rays] - lower) / voxel)
    n = torch.tensor(shape, dtype=torch.float64, device=origins.device)
    inside = ((index >= 0) & (index < n)).all(1)
    index = index[inside].long()
    codes[(index[:, 2] * ny + index[:, 1]) * nx + index[:, 0]] = 2
    return codes.view(nz, ny, nx)
