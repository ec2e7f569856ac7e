"""Reference grid_raycast: every plane crossing of every ray, sorted into intervals.

The same contract and float64 formulas as the kernels (csrc/grid_raycast.h), computed another way:
per axis, the planes a segment crosses are those strictly between its end coordinates (exact
comparisons with the float64 planes), each crossing's parameter is (P - o) / (e - o); all crossings
of a ray are sorted, and the cell of the interval after the i-th crossing is the start cell moved by
the crossings counted per axis. The first and the last interval are always visited (when inside the
grid), the others when their rounded length is positive. Memory is O(rays x (nx + ny + nz)),
processed in chunks of rays: meant for tests and benchmarks.
"""

import torch

_RAYS_PER_CHUNK = 2048


def _planes(lower, voxel_size, shape, device):
    """Per axis the float64 planes lower + k * voxel, k = 0..n (as the kernels round them)."""
    return [float(lo) + torch.arange(n + 1, dtype=torch.float64, device=device) * float(v)
            for lo, v, n in zip(lower, voxel_size, shape)]


def _axis_cell(planes, x, closed_above):
    """Cell k in [-1, n] with planes[k] <= x < planes[k + 1] (closed_above: planes[k] < x <=
    planes[k + 1]); x [R] float64."""
    return torch.searchsorted(planes, x.contiguous(), right=not closed_above) - 1


def _line(o, e):
    """(d, scale) per axis: e - o, at half scale where it overflows; o, e [R, 3]."""
    d = e - o
    overflow = ~torch.isfinite(d)
    half = e * 0.5 - o * 0.5
    return torch.where(overflow, half, d), torch.where(overflow, 0.5, 1.0)


def _at(o, d, scale, t):
    """o + t (e - o) per axis ([R, 3]), at half scale where e - o overflows."""
    return torch.where(scale == 1.0, o + t[:, None] * d, (o * 0.5 + t[:, None] * d) * 2.0)


def _enter_box(o, d, scale, planes):
    """(t0 [R], r [R, 3]): where each segment that starts far outside the grid's box (travelling
    more than 2^20 box extents along some axis before it enters) enters it, the largest crossing of
    a near face, and the point there, from which crossings are measured (kernel: enter_box);
    t0 = 0 and r = o otherwise."""
    t0 = torch.zeros(len(o), dtype=torch.float64, device=o.device)
    entry = torch.full_like(t0, -1, dtype=torch.int64)
    face = torch.zeros_like(t0)
    for a, p in enumerate(planes):
        forward = d[:, a] > 0
        f = torch.where(forward, p[0], p[-1])
        outside = (d[:, a] != 0) & torch.where(forward, o[:, a] < f, o[:, a] > f)
        t = (f * scale[:, a] - o[:, a] * scale[:, a]) / torch.where(d[:, a] == 0, 1.0, d[:, a])
        later = outside & (t > t0)
        t0, entry = torch.where(later, t, t0), torch.where(later, a, entry)
        face = torch.where(later, f, face)
    half_d = torch.where(scale == 1.0, d * 0.5, d)
    half_extent = torch.stack([p[-1] * 0.5 - p[0] * 0.5 for p in planes])
    far = ((t0[:, None] * half_d).abs() > 2.0**20 * half_extent[None, :]).any(1) & (entry >= 0)
    t0 = torch.where(far, t0, 0.0)
    axis = torch.arange(3, device=o.device)[None, :]
    r = torch.where(entry[:, None] == axis, face[:, None], _at(o, d, scale, t0))
    return t0, torch.where(far[:, None], r, o)


def _intervals(o, e, planes, shape):
    """Cells along segments o -> e ([R, 3] float64, finite).

    Returns (start [R, M + 1] ray parameter where each interval begins, cell [R, M + 1] flat index,
    visited [R, M + 1]), intervals in ray order; M = number of planes. Crossings are measured from
    the box entry (as the kernels do), start = t0 + crossing clamped to [0, 1] (0 for the first).
    """
    d, scale = _line(o, e)
    t0, r = _enter_box(o, d, scale, planes)
    rays = len(o)
    start_cell, crossings = [], []
    for a, n in enumerate(shape):
        p = planes[a]
        forward, parallel = d[:, a] > 0, d[:, a] == 0
        first = torch.where(forward | parallel, _axis_cell(p, o[:, a], False),
                            _axis_cell(p, o[:, a], True))
        last = torch.where(forward, _axis_cell(p, e[:, a], True), _axis_cell(p, e[:, a], False))
        k = torch.arange(n + 1, device=o.device)
        crossed = torch.where(forward[:, None], (k > first[:, None]) & (k <= last[:, None]),
                              (k <= first[:, None]) & (k > last[:, None])) & ~parallel[:, None]
        t = (p[None, :] * scale[:, a, None] - r[:, a, None] * scale[:, a, None]) / \
            torch.where(parallel, 1.0, d[:, a])[:, None]
        crossings.append(torch.where(crossed, t, torch.inf).sort(1).values)
        start_cell.append((first, torch.where(forward, 1, -1)))
    breaks = torch.cat([torch.zeros(rays, 1, dtype=torch.float64, device=o.device),
                        torch.cat(crossings, 1).sort(1).values], 1)
    count = torch.isfinite(breaks).sum(1)  # intervals per ray (crossings + 1)
    index = torch.arange(breaks.shape[1], device=o.device)[None, :]
    following = torch.cat([breaks[:, 1:], torch.full_like(breaks[:, :1], torch.inf)], 1)
    visited = (index < count[:, None]) & (
        (index == 0) | (index == count[:, None] - 1) | (following > breaks))

    cell = torch.zeros_like(breaks, dtype=torch.int64)
    inside = torch.ones_like(visited)
    for a in reversed(range(3)):
        first, direction = start_cell[a]
        # Crossings of axis a by the start of each interval (none for the first interval).
        passed = torch.searchsorted(crossings[a].contiguous(), breaks.contiguous(), right=True)
        passed[:, 0] = 0
        passed = torch.minimum(passed, torch.isfinite(crossings[a]).sum(1, keepdim=True))
        c = first[:, None] + direction[:, None] * passed
        inside &= (c >= 0) & (c < shape[a])
        cell = cell * shape[a] + c.clamp(0, shape[a] - 1)
    start = (t0[:, None] + breaks).clamp(0.0, 1.0)
    start[:, 0] = 0.0
    return start, cell, visited & inside


def _finite_rays(origins, ends):
    o, e = origins.double(), ends.double()
    finite = torch.isfinite(o).all(1) & torch.isfinite(e).all(1)
    return o, e, finite.nonzero()[:, 0]


def _length(o, e):
    """|e - o| by a scaled norm, at half scale where a difference overflows; [R]."""
    d, scale = _line(o, e)
    half = torch.where(scale == 1.0, d * 0.5, d)
    full = (scale == 1.0).all(1)
    v = torch.where(full[:, None], d, half)
    m = v.abs().amax(1)
    u = v / torch.where(m == 0, 1.0, m)[:, None]
    norm = m * (u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2]).sqrt()
    return norm, full


def grid_raycast_first_hit(origins, ends, occupancy, lower, voxel_size):
    """Same contract as :func:`uno_ext.grid_raycast_first_hit`."""
    nz, ny, nx = occupancy.shape
    shape = (nx, ny, nz)
    planes = _planes(lower, voxel_size, shape, origins.device)
    o, e, rays = _finite_rays(origins, ends)
    depth = torch.full((origins.shape[0],), float("inf"), dtype=torch.float64,
                       device=origins.device)
    if occupancy.numel() == 0:
        return depth.to(origins.dtype)
    occupied = occupancy.reshape(-1)
    for chunk in rays.split(_RAYS_PER_CHUNK):
        start, cell, valid = _intervals(o[chunk], e[chunk], planes, shape)
        hit = valid & occupied[cell]
        first = hit.int().argmax(1)  # argmax returns the first maximum
        t = start.gather(1, first[:, None])[:, 0]
        norm, full = _length(o[chunk], e[chunk])
        depth_t = torch.where(full, t * norm, (t * norm) * 2.0)
        depth_t = torch.where(t == 0, 0.0, depth_t)
        depth[chunk] = torch.where(hit.any(1), depth_t, float("inf"))
    return depth.to(origins.dtype)


def grid_raycast_visibility(origins, points, lower, voxel_size, shape):
    """Same contract as :func:`uno_ext.grid_raycast_visibility`."""
    shape = [int(n) for n in shape]
    planes = _planes(lower, voxel_size, shape, origins.device)
    nx, ny, nz = shape
    codes = torch.zeros(nz * ny * nx, dtype=torch.uint8, device=origins.device)
    o, p, rays = _finite_rays(origins, points)
    for chunk in rays.split(_RAYS_PER_CHUNK):
        _, cell, valid = _intervals(o[chunk], p[chunk], planes, shape)
        codes[cell[valid]] = 1
    index = torch.stack([_axis_cell(planes[a], p[rays, a], False) for a in range(3)], 1)
    inside = ((index >= 0) & (index < torch.tensor(shape, device=origins.device))).all(1)
    index = index[inside]
    codes[(index[:, 2] * ny + index[:, 1]) * nx + index[:, 0]] = 2
    return codes.view(nz, ny, nx)
