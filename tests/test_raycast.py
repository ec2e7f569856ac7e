"""grid_raycast_first_hit and grid_raycast_visibility: kernels vs the reference, an exact traversal in
rational arithmetic (fractions; segments on faces, edges and corners, subnormal and overflowing
ranges), hand-worked edge cases, opcheck, torch.compile, bad input, threads, > 2**31 elements."""

import bisect
import math
import random
from fractions import Fraction

import pytest
import torch

import uno_ext
from uno_ext import reference

from conftest import cuda_only, strided_views

DTYPES = [torch.float32, torch.float64]
SIZES = [(1, (1, 1, 1)), (40, (9, 7, 5)), (300, (24, 16, 10))]  # (rays, (nx, ny, nz))
INF = float("inf")


def make_inputs(gen, n_rays, shape=(9, 7, 5), voxel_size=(0.5, 0.25, 0.75), dtype=torch.float64,
                device="cpu", occupied=0.1, snap=None, lidar=False, lower=None):
    """Rays and an occupancy grid: the one input builder of these tests and bench/bench_raycast.py.

    The grid (``shape`` = (nx, ny, nz) cells of ``voxel_size`` metres) is centred on the origin in
    x and y; in z it is centred too, or for ``lidar`` spans [-1 m, ...) with the ground at z = 0.
    Random rays have both ends uniform in a box 1.5 times the grid's, so they start outside, enter,
    leave or miss it; ``snap`` rounds their coordinates to multiples of snap * voxel_size, which puts
    many on cell faces, through cell corners, parallel to axes or at zero length. ``lidar`` casts
    rays from a sensor 1.8 m above the ground (azimuth uniform, elevation in [-25, 10] degrees) to
    the ground or to a return 2-70 m away, whichever is nearer, and occupies the layer of cells
    holding z = 0.

    Returns a dict: origins, ends [R, 3] (dtype, device), occupancy [nz, ny, nx] bool, and the
    lists lower, voxel_size (metres, (x, y, z)) and shape.
    """
    extent = torch.tensor(shape, dtype=torch.float64) * torch.tensor(voxel_size, dtype=torch.float64)
    if lower is None:
        lower = (-extent / 2).tolist()
        if lidar:
            lower[2] = -1.0
    low = torch.tensor(lower, dtype=torch.float64)
    if lidar:
        origins = torch.tensor([0.0, 0.0, 1.8]) + 0.05 * torch.randn(n_rays, 3, generator=gen)
        azimuth = 2 * math.pi * torch.rand(n_rays, generator=gen)
        elevation = torch.deg2rad(-25 + 35 * torch.rand(n_rays, generator=gen))
        direction = torch.stack([elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(),
                                 elevation.sin()], 1)
        to_ground = torch.where(elevation < 0, origins[:, 2] / -elevation.sin(), INF)
        distance = torch.minimum(to_ground, 2 + 68 * torch.rand(n_rays, generator=gen))
        ends = origins + distance[:, None] * direction
    else:
        centre = low + extent / 2
        origins = centre + 1.5 * extent * (torch.rand(n_rays, 3, generator=gen, dtype=torch.float64) - 0.5)
        ends = centre + 1.5 * extent * (torch.rand(n_rays, 3, generator=gen, dtype=torch.float64) - 0.5)
    if snap is not None:
        unit = snap * torch.tensor(voxel_size, dtype=torch.float64)
        origins = torch.round((origins - low) / unit) * unit + low
        ends = torch.round((ends - low) / unit) * unit + low
    nx, ny, nz = shape
    occupancy = torch.rand(nz, ny, nx, generator=gen) < occupied
    if lidar:
        ground = int(math.floor((0.0 - lower[2]) / voxel_size[2]))  # the layer holding z = 0
        if 0 <= ground < nz:
            occupancy[ground] = True
    return {
        "origins": origins.to(dtype).to(device), "ends": ends.to(dtype).to(device),
        "occupancy": occupancy.to(device), "lower": list(lower), "voxel_size": list(voxel_size),
        "shape": list(shape),
    }


def first_hit_args(x):
    return x["origins"], x["ends"], x["occupancy"], x["lower"], x["voxel_size"]


def visibility_args(x):
    return x["origins"], x["ends"], x["lower"], x["voxel_size"], x["shape"]


def cpu(args):
    return tuple(a.cpu() if isinstance(a, torch.Tensor) else a for a in args)


def assert_depth_equal(actual, expected):
    """Same cells give the same ray parameter bit for bit; the depth may differ by an ulp because
    torch's vectorized sqrt is not correctly rounded."""
    assert actual.dtype == expected.dtype
    torch.testing.assert_close(actual.cpu(), expected.cpu(), rtol=4 * torch.finfo(actual.dtype).eps,
                               atol=0)


def assert_depth_close(actual, exact):
    """Depths against exact rational ones: the same cells (inf in the same places), distances to
    a few ulps (the kernels round the crossing and the length)."""
    assert torch.equal(actual.isinf().cpu(), exact.isinf())
    torch.testing.assert_close(actual.cpu(), exact.to(actual.dtype), atol=0,
                               rtol=8 * torch.finfo(actual.dtype).eps)


def exact_cells(o, e, lower, voxel_size, shape):
    """The cells segment o -> e passes through, in exact rational arithmetic (an independent
    traversal): [(flat index, t_enter, t_leave)] in ray order, t as Fractions.

    The planes are the float64 values lower + k * voxel (as the contract defines them); every
    crossing (P - o) / (e - o) is exact, the breakpoints are sorted exactly, and each interval of
    positive length belongs to the cell holding its midpoint (half-open cells).
    """
    o = [Fraction(float(x)) for x in o]
    e = [Fraction(float(x)) for x in e]
    planes = [[Fraction(float(lower[a]) + k * float(voxel_size[a])) for k in range(n + 1)]
              for a, n in enumerate(shape)]
    breaks = {Fraction(0), Fraction(1)}
    for a in range(3):
        if e[a] != o[a]:
            breaks.update(t for t in ((p - o[a]) / (e[a] - o[a]) for p in planes[a]) if 0 < t < 1)
    breaks = sorted(breaks)
    cells = []
    for t0, t1 in zip(breaks, breaks[1:]):
        mid = (t0 + t1) / 2
        index = [bisect.bisect_right(planes[a], o[a] + mid * (e[a] - o[a])) - 1 for a in range(3)]
        if not all(0 <= i < n for i, n in zip(index, shape)):
            continue
        flat = (index[2] * shape[1] + index[1]) * shape[0] + index[0]
        if cells and cells[-1][0] == flat and cells[-1][2] == t0:
            cells[-1] = (flat, cells[-1][1], t1)
        else:
            cells.append((flat, t0, t1))
    return cells


def exact_point_cell(p, lower, voxel_size, shape):
    """Flat index of the half-open cell holding point p, or None outside the grid."""
    index = []
    for a, n in enumerate(shape):
        planes = [float(lower[a]) + k * float(voxel_size[a]) for k in range(n + 1)]
        index.append(bisect.bisect_right(planes, float(p[a])) - 1)
    if not all(0 <= i < n for i, n in zip(index, shape)):
        return None
    return (index[2] * shape[1] + index[1]) * shape[0] + index[0]


def exact_length(o, e, t=1):
    """t |e - o| as a float (inf past the float64 range), from the exact sum of squares."""
    d = [Fraction(float(b)) - Fraction(float(a)) for a, b in zip(o, e)]
    m = max(abs(x) for x in d)
    if m == 0:
        return 0.0
    return float(t * m / 2) * 2.0 * math.sqrt(float(sum((x / m) ** 2 for x in d)))


def brute_force_first_hit(origins, ends, occupancy, lower, voxel_size):
    nz, ny, nx = occupancy.shape
    occupied = occupancy.cpu().reshape(-1)
    depth = []
    for o, e in zip(origins.double().cpu().tolist(), ends.double().cpu().tolist()):
        if not all(math.isfinite(x) for x in o + e):
            depth.append(INF)
            continue
        hits = [t for cell, t, _ in exact_cells(o, e, lower, voxel_size, (nx, ny, nz))
                if occupied[cell]]
        depth.append(float(hits[0]) * exact_length(o, e) if hits else INF)
    return torch.tensor(depth, dtype=origins.dtype)


def brute_force_visibility(origins, points, lower, voxel_size, shape):
    nx, ny, nz = shape
    codes = torch.zeros(nz * ny * nx, dtype=torch.uint8)
    rays = [(o, p) for o, p in zip(origins.double().cpu().tolist(), points.double().cpu().tolist())
            if all(math.isfinite(x) for x in o + p)]
    for o, p in rays:
        for cell, _, _ in exact_cells(o, p, lower, voxel_size, shape):
            codes[cell] = 1
    for _, p in rays:
        cell = exact_point_cell(p, lower, voxel_size, shape)
        if cell is not None:
            codes[cell] = 2
    return codes.view(nz, ny, nx)


# ---------------------------------------------------------------- kernels vs reference


@pytest.mark.parametrize("snap", [None, 0.5])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}rays_{s[1][0]}x{s[1][1]}x{s[1][2]}")
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_first_hit_matches_reference(device, dtype, size, snap, gen):
    n_rays, shape = size
    x = make_inputs(gen, n_rays, shape, dtype=dtype, device=device, snap=snap, occupied=0.15)
    depth = uno_ext.grid_raycast_first_hit(*first_hit_args(x))
    assert depth.shape == (n_rays,) and depth.dtype == dtype and depth.device == x["origins"].device
    assert_depth_equal(depth, reference.grid_raycast_first_hit(*cpu(first_hit_args(x))))
    if n_rays > 1:
        assert depth.isfinite().any() and not depth.isfinite().all()
    if depth.is_cuda:
        assert torch.equal(depth.cpu(), torch.ops.uno.grid_raycast_first_hit(*cpu(first_hit_args(x))))


@pytest.mark.parametrize("snap", [None, 0.5])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}rays_{s[1][0]}x{s[1][1]}x{s[1][2]}")
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_visibility_matches_reference(device, dtype, size, snap, gen):
    n_rays, shape = size
    x = make_inputs(gen, n_rays, shape, dtype=dtype, device=device, snap=snap)
    codes = uno_ext.grid_raycast_visibility(*visibility_args(x))
    assert codes.shape == (shape[2], shape[1], shape[0]) and codes.dtype == torch.uint8
    assert torch.equal(codes.cpu(), reference.grid_raycast_visibility(*cpu(visibility_args(x))))
    if n_rays > 1:
        assert set(codes.unique().tolist()) == {0, 1, 2}
    if codes.is_cuda:
        assert torch.equal(codes.cpu(), torch.ops.uno.grid_raycast_visibility(*cpu(visibility_args(x))))


def test_lidar_rays_match_reference(device, gen):
    x = make_inputs(gen, 300, (80, 80, 16), (0.2, 0.2, 0.25), device=device, lidar=True,
                    occupied=0.002)
    depth = uno_ext.grid_raycast_first_hit(*first_hit_args(x))
    assert_depth_equal(depth, reference.grid_raycast_first_hit(*cpu(first_hit_args(x))))
    assert depth.isfinite().float().mean() > 0.25  # the ground and some obstacles
    codes = uno_ext.grid_raycast_visibility(*visibility_args(x))
    assert torch.equal(codes.cpu(), reference.grid_raycast_visibility(*cpu(visibility_args(x))))


@pytest.mark.parametrize("snap", [None, 0.5, 0.25])
def test_kernel_and_reference_match_brute_force(snap, gen):
    x = make_inputs(gen, 150, (6, 5, 4), (0.5, 0.25, 0.75), snap=snap, occupied=0.2)
    expected = brute_force_first_hit(*first_hit_args(x))
    assert_depth_close(uno_ext.grid_raycast_first_hit(*first_hit_args(x)), expected)
    assert_depth_close(reference.grid_raycast_first_hit(*first_hit_args(x)), expected)
    x["origins"], x["ends"] = x["origins"][:20], x["ends"][:20]  # fewer rays: some cells unknown
    expected = brute_force_visibility(*visibility_args(x))
    assert torch.equal(uno_ext.grid_raycast_visibility(*visibility_args(x)), expected)
    assert torch.equal(reference.grid_raycast_visibility(*visibility_args(x)), expected)


def test_mode_dispatch(gen):
    x = make_inputs(gen, 50)
    o, e, occ, lower, voxel = first_hit_args(x)
    assert torch.equal(uno_ext.grid_raycast(o, e, lower, voxel, mode="first_hit", occupancy=occ),
                       uno_ext.grid_raycast_first_hit(o, e, occ, lower, voxel))
    assert torch.equal(uno_ext.grid_raycast(o, e, lower, voxel, mode="visibility", shape=x["shape"]),
                       uno_ext.grid_raycast_visibility(o, e, lower, voxel, x["shape"]))


# ---------------------------------------------------------------- hand-worked edge cases
# Grid: x in [-1, 1) by 0.5 (4 cells), y in [-2, -1.25) by 0.25 (3), z in [0.5, 2.5) by 1 (2).
# Every coordinate below is a binary fraction, so expected depths are exact.
LOWER, VOXEL, SHAPE = [-1.0, -2.0, 0.5], [0.5, 0.25, 1.0], [4, 3, 2]


def face(axis, k):
    """Coordinate of plane k of an axis."""
    return LOWER[axis] + k * VOXEL[axis]


def centre(ix, iy, iz):
    return [face(0, ix + 0.5), face(1, iy + 0.5), face(2, iz + 0.5)]


def run_both(device, origins, ends, occupied_cells=()):
    """(depth [R], codes [nz, ny, nx]) for rays origins -> ends (lists of xyz); occupied_cells are
    (ix, iy, iz) for first_hit."""
    o = torch.tensor(origins, dtype=torch.float64, device=device)
    e = torch.tensor(ends, dtype=torch.float64, device=device)
    occupancy = torch.zeros(SHAPE[2], SHAPE[1], SHAPE[0], dtype=torch.bool, device=device)
    for ix, iy, iz in occupied_cells:
        occupancy[iz, iy, ix] = True
    depth = uno_ext.grid_raycast_first_hit(o, e, occupancy, LOWER, VOXEL)
    codes = uno_ext.grid_raycast_visibility(o, e, LOWER, VOXEL, SHAPE)
    assert_depth_equal(depth, reference.grid_raycast_first_hit(o.cpu(), e.cpu(), occupancy.cpu(),
                                                               LOWER, VOXEL))
    assert torch.equal(codes.cpu(), reference.grid_raycast_visibility(o.cpu(), e.cpu(), LOWER, VOXEL,
                                                                      SHAPE))
    return depth.cpu(), codes.cpu()


def codes_with(free=(), occupied=()):
    codes = torch.zeros(SHAPE[2], SHAPE[1], SHAPE[0], dtype=torch.uint8)
    for ix, iy, iz in free:
        codes[iz, iy, ix] = 1
    for ix, iy, iz in occupied:
        codes[iz, iy, ix] = 2
    return codes


def along(axis, fixed, indices):
    """Cells (ix, iy, iz) with the index of `axis` running over `indices`, others from `fixed`."""
    cells = []
    for i in indices:
        c = list(fixed)
        c[axis] = i
        cells.append(tuple(c))
    return cells


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_ray_parallel_to_each_axis(device, axis):
    fixed = (1, 2, 1)
    n = SHAPE[axis]
    first, last = along(axis, fixed, [0, n - 1])
    depth, codes = run_both(device, [centre(*first)], [centre(*last)], [along(axis, fixed, [1])[0]])
    assert depth.tolist() == [0.5 * VOXEL[axis]]
    assert torch.equal(codes, codes_with(free=along(axis, fixed, range(n - 1)), occupied=[last]))


def test_ray_lying_on_cell_faces_belongs_to_the_upper_cells(device):
    # Along x at y on the plane between rows 0 and 1 and z on the plane between layers 0 and 1.
    y, z = face(1, 1), face(2, 1)
    depth, codes = run_both(device, [[face(0, 0.5), y, z]], [[face(0, 3.5), y, z]], [(2, 1, 1)])
    assert depth.tolist() == [1.5 * VOXEL[0]]
    assert torch.equal(codes, codes_with(free=[(0, 1, 1), (1, 1, 1), (2, 1, 1)], occupied=[(3, 1, 1)]))
    # On the grid's upper y face the ray is outside (cells are half-open), on the lower face inside.
    depth, codes = run_both(device, [[face(0, 0.5), face(1, 3), z], [face(0, 0.5), face(1, 0), z]],
                            [[face(0, 3.5), face(1, 3), z], [face(0, 3.5), face(1, 0), z]],
                            [(2, 2, 1), (1, 0, 1)])
    assert depth.tolist() == [INF, 0.5 * VOXEL[0]]
    assert torch.equal(codes, codes_with(free=[(0, 0, 1), (1, 0, 1), (2, 0, 1)], occupied=[(3, 0, 1)]))


def test_ray_starting_outside_enters_the_grid(device):
    y, z = face(1, 1.5), face(2, 0.5)
    depth, codes = run_both(device, [[-3.0, y, z]], [[face(0, 2.5), y, z]], [(1, 1, 0)])
    assert depth.tolist() == [face(0, 1) + 3.0]
    assert torch.equal(codes, codes_with(free=[(0, 1, 0), (1, 1, 0)], occupied=[(2, 1, 0)]))
    # From outside, diagonally, through the far end of the box and out again.
    depth, codes = run_both(device, [[-2.0, -3.0, 0.0]], [[2.0, -0.5, 3.0]], [(3, 2, 1)])
    assert depth.isfinite().all()


def test_ray_missing_the_grid(device):
    depth, codes = run_both(device, [[-3.0, -1.0, 1.0], [0.0, -3.0, 3.0]],
                            [[3.0, -1.0, 1.0], [0.0, 0.0, 3.0]], [(i, j, k) for i in range(4)
                                                                  for j in range(3) for k in range(2)])
    assert depth.tolist() == [INF, INF]
    assert not codes.any()


def test_ray_ending_exactly_on_a_cell_face(device):
    y, z = face(1, 0.5), face(2, 0.5)
    # Forward to the face between cells 1 and 2: it never enters cell 2, which holds the point.
    depth, codes = run_both(device, [[face(0, 0.5), y, z]], [[face(0, 2), y, z]], [(2, 0, 0)])
    assert depth.tolist() == [INF]
    assert torch.equal(codes, codes_with(free=[(0, 0, 0), (1, 0, 0)], occupied=[(2, 0, 0)]))
    # Backward to the same face: it passes through cell 2, entering it at x = face 3.
    depth, codes = run_both(device, [[face(0, 3.5), y, z]], [[face(0, 2), y, z]], [(2, 0, 0)])
    assert depth.tolist() == [0.5 * VOXEL[0]]
    assert torch.equal(codes, codes_with(free=[(3, 0, 0)], occupied=[(2, 0, 0)]))


def test_ray_through_a_cell_corner_skips_the_cells_it_touches(device):
    start, end = centre(0, 0, 0), centre(2, 2, 0)  # crosses x and y planes at the same points
    depth, codes = run_both(device, [start], [end], [(1, 0, 0), (0, 1, 0), (2, 1, 0)])
    assert depth.tolist() == [INF]
    assert torch.equal(codes, codes_with(free=[(0, 0, 0), (1, 1, 0)], occupied=[(2, 2, 0)]))
    depth, _ = run_both(device, [start], [end], [(1, 1, 0)])
    dx, dy = end[0] - start[0], end[1] - start[1]
    assert_depth_equal(depth, torch.tensor([0.25 * math.sqrt(dx * dx + dy * dy)], dtype=torch.float64))


def test_origin_in_an_occupied_cell_gives_zero(device):
    depth, _ = run_both(device, [centre(1, 1, 1)], [centre(3, 0, 0)], [(1, 1, 1), (3, 0, 0)])
    assert depth.tolist() == [0.0]


def test_zero_length_rays_mark_only_their_cell(device):
    inside, outside = centre(2, 1, 0), [5.0, -1.5, 1.0]
    depth, codes = run_both(device, [inside, inside, outside], [inside, inside, outside], [(2, 1, 0)])
    assert depth.tolist() == [0.0, 0.0, INF]
    assert torch.equal(codes, codes_with(occupied=[(2, 1, 0)]))
    depth, _ = run_both(device, [inside], [inside], [(1, 1, 0)])
    assert depth.tolist() == [INF]


def test_non_finite_rays_are_inf_and_skipped(device):
    finite = (centre(0, 0, 0), centre(3, 2, 1))
    bad = [[math.nan, -1.5, 1.0], [INF, -1.5, 1.0], [0.0, -INF, 1.0]]
    all_cells = [(i, j, k) for i in range(4) for j in range(3) for k in range(2)]
    origins = [finite[0]] + bad + [centre(1, 1, 1)] * 3
    ends = [finite[1]] + [centre(1, 1, 1)] * 3 + bad
    depth, codes = run_both(device, origins, ends, all_cells)
    assert depth.tolist() == [0.0] + [INF] * 6
    _, alone = run_both(device, [finite[0]], [finite[1]])
    assert torch.equal(codes, alone)


def test_empty_inputs(device):
    none = torch.empty(0, 3, dtype=torch.float64, device=device)
    occupancy = torch.ones(2, 3, 4, dtype=torch.bool, device=device)
    assert uno_ext.grid_raycast_first_hit(none, none, occupancy, LOWER, VOXEL).shape == (0,)
    codes = uno_ext.grid_raycast_visibility(none, none, LOWER, VOXEL, SHAPE)
    assert codes.shape == (2, 3, 4) and not codes.any()
    # An empty occupancy grid: every ray misses.
    o = torch.tensor([centre(1, 1, 1)], dtype=torch.float64, device=device)
    empty_grid = torch.zeros(0, 3, 4, dtype=torch.bool, device=device)
    assert uno_ext.grid_raycast_first_hit(o, o + 1, empty_grid, LOWER, VOXEL).tolist() == [INF]


# ---------------------------------------------------------------- registration


def test_opcheck(device, gen):
    x = make_inputs(gen, 64, (9, 7, 5), device=device, snap=0.5)
    torch.library.opcheck(torch.ops.uno.grid_raycast_first_hit.default, first_hit_args(x))
    needs_grad = dict(x, origins=x["origins"].clone().requires_grad_())
    torch.library.opcheck(torch.ops.uno.grid_raycast_first_hit.default, first_hit_args(needs_grad))
    torch.library.opcheck(torch.ops.uno.grid_raycast_visibility.default, visibility_args(x))


@pytest.mark.parametrize("name", ["origins", "ends", "occupancy"])
def test_a_strided_input_gives_the_contiguous_result(device, gen, name):
    # The kernels read a contiguous copy, so every layout gives the same bits.
    x = make_inputs(gen, 64, (9, 7, 5), device=device, snap=0.5)
    first_hit = uno_ext.grid_raycast_first_hit(*first_hit_args(x))
    codes = uno_ext.grid_raycast_visibility(*visibility_args(x))
    for view in strided_views(x[name]).values():
        strided = dict(x, **{name: view})
        assert torch.equal(uno_ext.grid_raycast_first_hit(*first_hit_args(strided)), first_hit)
        if name != "occupancy":
            assert torch.equal(uno_ext.grid_raycast_visibility(*visibility_args(strided)), codes)


def test_outputs_do_not_require_grad(gen):
    x = make_inputs(gen, 16)
    x["origins"].requires_grad_()
    assert not uno_ext.grid_raycast_first_hit(*first_hit_args(x)).requires_grad
    assert not uno_ext.grid_raycast_visibility(*visibility_args(x)).requires_grad


def test_compile_fullgraph_matches_eager(device, gen):
    x = make_inputs(gen, 64, (9, 7, 5), dtype=torch.float32, device=device)
    lower, voxel, shape = x["lower"], x["voxel_size"], x["shape"]

    def raycast_both(origins, ends, occupancy):
        depth = uno_ext.grid_raycast(origins, ends, lower, voxel, mode="first_hit",
                                     occupancy=occupancy)
        codes = uno_ext.grid_raycast(origins, ends, lower, voxel, mode="visibility", shape=shape)
        return depth * 2, codes

    compiled = torch.compile(raycast_both, fullgraph=True)
    args = (x["origins"], x["ends"], x["occupancy"])
    for got, want in zip(compiled(*args), raycast_both(*args)):
        assert torch.equal(got, want)


# ---------------------------------------------------------------- bad input


def _set(key, value):
    return lambda x: dict(x, **{key: value(x[key]) if callable(value) else value})


BAD_INPUTS = {  # case -> (op, change to valid inputs, argument the error must name)
    "origins_dtype": ("both", _set("origins", lambda t: t.half()), "origins"),
    "origins_int": ("both", _set("origins", lambda t: t.long()), "origins"),
    "origins_shape": ("both", _set("origins", lambda t: t[:, :2].contiguous()), "origins"),
    "origins_dim": ("both", _set("origins", lambda t: t[None]), "origins"),
    "ends_rows": ("first_hit", _set("ends", lambda t: t[1:].contiguous()), "ends"),
    "ends_dtype": ("first_hit", _set("ends", lambda t: t.float()), "ends"),
    "points_shape": ("visibility", _set("ends", lambda t: t[:, :2].contiguous()), "points"),
    "points_dtype": ("visibility", _set("ends", lambda t: t.float()), "points"),
    "occupancy_dtype": ("first_hit", _set("occupancy", lambda t: t.to(torch.uint8)), "occupancy"),
    "occupancy_dim": ("first_hit", _set("occupancy", lambda t: t[0]), "occupancy"),
    "lower_nan": ("both", _set("lower", [math.nan, 0.0, 0.0]), "lower"),
    "lower_inf": ("both", _set("lower", [0.0, -INF, 0.0]), "lower"),
    "lower_length": ("both", _set("lower", [0.0, 0.0]), "lower"),
    "voxel_size_nan": ("both", _set("voxel_size", [0.5, math.nan, 0.5]), "voxel_size"),
    "voxel_size_inf": ("both", _set("voxel_size", [0.5, 0.5, INF]), "voxel_size"),
    "voxel_size_zero": ("both", _set("voxel_size", [0.0, 0.5, 0.5]), "voxel_size"),
    "voxel_size_negative": ("both", _set("voxel_size", [0.5, -0.5, 0.5]), "voxel_size"),
    "shape_zero": ("visibility", _set("shape", [9, 0, 5]), "shape"),
    "shape_negative": ("visibility", _set("shape", [9, 7, -5]), "shape"),
    "shape_length": ("visibility", _set("shape", [9, 7]), "shape"),
}


def assert_both_raise(op, args, name):
    wrapper = {"first_hit": uno_ext.grid_raycast_first_hit,
               "visibility": uno_ext.grid_raycast_visibility}[op]
    native = {"first_hit": torch.ops.uno.grid_raycast_first_hit,
              "visibility": torch.ops.uno.grid_raycast_visibility}[op]
    for fn in (native, wrapper):
        with pytest.raises((RuntimeError, ValueError, TypeError), match=f"'{name}'"):
            fn(*args)


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_names_the_argument(case, gen):
    op, change, name = BAD_INPUTS[case]
    x = change(make_inputs(gen, 8))
    for which in (["first_hit", "visibility"] if op == "both" else [op]):
        args = first_hit_args(x) if which == "first_hit" else visibility_args(x)
        assert_both_raise(which, args, name)


@cuda_only
@pytest.mark.parametrize("case", ["ends", "points", "occupancy"])
def test_bad_device_names_the_argument(case, gen):
    x = make_inputs(gen, 8, device="cuda")
    key = "ends" if case == "points" else case
    x[key] = x[key].cpu()
    op = "visibility" if case == "points" else "first_hit"
    assert_both_raise(op, first_hit_args(x) if op == "first_hit" else visibility_args(x), case)


@pytest.mark.parametrize("mode, kwargs, name", [
    ("depth", lambda x: {"occupancy": x["occupancy"]}, "mode"),
    ("first_hit", lambda x: {}, "occupancy"),
    ("first_hit", lambda x: {"occupancy": x["occupancy"], "shape": x["shape"]}, "shape"),
    ("visibility", lambda x: {}, "shape"),
    ("visibility", lambda x: {"shape": x["shape"], "occupancy": x["occupancy"]}, "occupancy"),
], ids=["unknown_mode", "first_hit_without_occupancy", "first_hit_with_shape",
        "visibility_without_shape", "visibility_with_occupancy"])
def test_bad_mode_arguments_name_the_argument(mode, kwargs, name, gen):
    x = make_inputs(gen, 8)
    with pytest.raises(ValueError, match=f"'{name}'"):
        uno_ext.grid_raycast(x["origins"], x["ends"], x["lower"], x["voxel_size"], mode=mode,
                             **kwargs(x))


# ---------------------------------------------------------------- threads, > 2**31 elements


def test_one_and_two_threads_agree(gen):
    x = make_inputs(gen, 4000, (64, 64, 16), (0.5, 0.5, 0.25), lidar=True, occupied=0.001)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append((uno_ext.grid_raycast_first_hit(*first_hit_args(x)),
                            uno_ext.grid_raycast_visibility(*visibility_args(x))))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])
    assert (results[0][1] == 1).sum() > 1000


# A grid of (nx, ny, nz) = (2048, 1024, 1025) unit cells: 2.15e9 > 2**31 cells, 2.15 GB as bytes.
LARGE_SHAPE = [2048, 1024, 1025]
CORNER = [2040, 1016, 1017]  # the touched block: the last 8 x 8 x 8 cells, flat indices > 2**31


def corner_rays(gen, n, device):
    corner = torch.tensor(CORNER, dtype=torch.float64)
    o = corner + 8 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    e = corner + 8 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return o.to(device), e.to(device)


def test_large_visibility_grid(device, gen):
    o, p = corner_rays(gen, 40, device)
    codes = uno_ext.grid_raycast_visibility(o, p, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], LARGE_SHAPE)
    assert codes.numel() > 2**31
    expected = reference.grid_raycast_visibility(o.cpu(), p.cpu(), [float(c) for c in CORNER],
                                                 [1.0, 1.0, 1.0], [8, 8, 8])
    x0, y0, z0 = CORNER
    assert torch.equal(codes[z0:, y0:, x0:].cpu(), expected)
    assert codes.count_nonzero().item() == expected.count_nonzero().item()
    del codes


def test_large_first_hit_grid(device, gen):
    o, e = corner_rays(gen, 40, device)
    far = torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64, device=device).expand(10, 3)
    o, e = torch.cat([o, far]), torch.cat([e, e[:10]])  # 10 rays cross the whole grid first
    occupancy = torch.zeros(LARGE_SHAPE[::-1], dtype=torch.bool, device=device)
    block = torch.rand(8, 8, 8, generator=gen) < 0.2
    ends_cell = e[-10:].cpu().floor().long() - torch.tensor(CORNER)
    block[ends_cell[:, 2], ends_cell[:, 1], ends_cell[:, 0]] = True  # the long rays hit something
    x0, y0, z0 = CORNER
    occupancy[z0:, y0:, x0:] = block.to(device)
    depth = uno_ext.grid_raycast_first_hit(o, e, occupancy, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    del occupancy
    expected = reference.grid_raycast_first_hit(o.cpu(), e.cpu(), block,
                                                [float(c) for c in CORNER], [1.0, 1.0, 1.0])
    assert_depth_equal(depth, expected)
    assert depth[-10:].isfinite().all() and (depth[-10:] > 1000).all()


# ---------------------------------------------------------------- exact boundaries (fractions)
# Every case below is checked against exact_cells: which cells a segment passes through, exactly.

BOUNDARY_GRIDS = {  # name: (lower, voxel_size, shape)
    "power_of_two": ([-1.0, -2.0, 0.5], [0.5, 0.25, 1.0], [4, 3, 2]),
    "decimal": ([-4.1, 2.3, -0.7], [0.2, 0.3, 0.7], [5, 4, 3]),
    "ego_0.2m": ([-40.0, -40.0, 0.0], [0.2, 0.2, 0.2], [6, 5, 4]),
    "subnormal": ([0.0, 0.0, 0.0], [3e-320, 7e-321, 1.1e-319], [4, 3, 2]),
    "huge": ([-4e307, -2e307, 0.0], [2e307, 1e307, 3e307], [4, 4, 2]),  # lengths > 1e154
}


def grid_plane(grid, axis, k):
    lower, voxel, _ = grid
    return lower[axis] + k * voxel[axis]


def boundary_rays(rng, grid, end_snaps, n):
    """n segments whose end lies on a face (end_snaps = 1 coordinate on a plane), an edge (2) or a
    corner (3) of the grid's cells, on random axes and planes (so both directions along every axis
    occur); the start is random in a box 10% beyond the grid's, or on a face, edge or corner too."""
    lower, voxel, shape = grid
    rays = []
    for _ in range(n):
        ends = []
        for snaps in (rng.randint(0, 3), end_snaps):
            axes = set(rng.sample(range(3), snaps))
            ends.append([grid_plane(grid, a, rng.randint(0, shape[a])) if a in axes else
                         lower[a] + rng.uniform(-0.1, 1.1) * shape[a] * voxel[a] for a in range(3)])
        rays.append(tuple(ends))
    return rays


def cells_of(module, o, e, grid, device):
    """The set of cells ray o -> e passes through, read from `module`'s visibility codes (free
    cells) and, for the point's own cell, a first_hit probe of that cell alone."""
    lower, voxel, shape = grid
    O = torch.tensor([o], dtype=torch.float64, device=device)
    E = torch.tensor([e], dtype=torch.float64, device=device)
    codes = module.grid_raycast_visibility(O, E, lower, voxel, shape).cpu().flatten()
    cells = set((codes == 1).nonzero().flatten().tolist())
    point = (codes == 2).nonzero().flatten().tolist()
    if point:
        occupancy = torch.zeros(shape[2] * shape[1] * shape[0], dtype=torch.bool)
        occupancy[point[0]] = True
        occupancy = occupancy.view(shape[2], shape[1], shape[0]).to(device)
        if module.grid_raycast_first_hit(O, E, occupancy, lower, voxel).isfinite().item():
            cells.add(point[0])
    return cells


def first_hit_of_cell(module, o, e, grid, cell, device):
    lower, voxel, shape = grid
    occupancy = torch.zeros(shape[2] * shape[1] * shape[0], dtype=torch.bool)
    occupancy[cell] = True
    O = torch.tensor([o], dtype=torch.float64, device=device)
    E = torch.tensor([e], dtype=torch.float64, device=device)
    return module.grid_raycast_first_hit(O, E, occupancy.view(shape[2], shape[1], shape[0]).to(device),
                                         lower, voxel).item()


def assert_exact_traversal(o, e, grid, device):
    """Kernel and reference pass through exactly the cells of the exact traversal, and enter its
    first and last cell at the exact depth (to a few ulps)."""
    exact = exact_cells(o, e, *grid)
    expected = {cell for cell, _, _ in exact}
    for module in (uno_ext, reference):
        dev = device if module is uno_ext else "cpu"
        assert cells_of(module, o, e, grid, dev) == expected, (module.__name__, o, e)
        for cell, t_enter, _ in exact[:1] + exact[-1:]:
            depth = first_hit_of_cell(module, o, e, grid, cell, dev)
            assert math.isclose(depth, exact_length(o, e, t_enter), rel_tol=1e-13,
                                abs_tol=1e-321), (module.__name__, o, e, cell)
    point = exact_point_cell(e, *grid)
    if point is not None and point not in expected:  # touching the point's cell is not entering
        assert first_hit_of_cell(uno_ext, o, e, grid, point, device) == INF


@pytest.mark.parametrize("end_snaps", [1, 2, 3], ids=["face", "edge", "corner"])
@pytest.mark.parametrize("grid", BOUNDARY_GRIDS.values(), ids=BOUNDARY_GRIDS.keys())
def test_segments_ending_on_faces_edges_corners_are_exact(device, grid, end_snaps):
    rng = random.Random(end_snaps)
    for o, e in boundary_rays(rng, grid, end_snaps, 60):
        assert_exact_traversal(o, e, grid, device)


def test_boundary_rays_hit_the_rounding_that_used_to_enter_the_next_cell():
    """The cases above include segments for which (plane - o) * (1 / d), the former crossing,
    rounds below 1 at the face the segment ends on, so a kernel with it would enter the next cell."""
    grid = BOUNDARY_GRIDS["decimal"]
    rounded_below = 0
    for o, e in boundary_rays(random.Random(1), grid, 1, 400):
        for a in range(3):
            on_plane = any(e[a] == grid_plane(grid, a, k) for k in range(grid[2][a] + 1))
            if on_plane and e[a] != o[a]:
                rounded_below += (e[a] - o[a]) * (1.0 / (e[a] - o[a])) < 1.0
    assert rounded_below >= 10


def test_subnormal_direction_components(device):
    grid = ([-1.0, -1.0, -1.0], [0.5, 0.5, 0.5], [4, 4, 4])
    tiny = 5e-324
    # Starting on the y = 0 and z = 0 planes, moving by a subnormal step in y (up) and z (down):
    # 0 * (1 / tiny) was NaN; the cells are those above y = 0 and below z = 0.
    for o, e in [((-0.75, 0.0, 0.0), (0.75, tiny, -tiny)), ((0.75, 0.0, 0.0), (-0.75, -tiny, tiny)),
                 ((-0.75, -0.25, 0.0), (0.75, 0.0, tiny)), ((0.0, 0.0, 0.0), (tiny, tiny, tiny))]:
        assert_exact_traversal(o, e, grid, device)
    assert len(exact_cells((-0.75, 0.0, 0.0), (0.75, tiny, -tiny), *grid)) == 4


def test_long_segments_do_not_overflow(device):
    grid = ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [4, 2, 2])
    for o, e in [((0.5, 0.5, 0.5), (1e200, 0.5, 0.5)), ((3.5, 1.5, 0.5), (-1e300, 1.5, 0.5)),
                 ((0.5, 0.5, 0.5), (1.7e308, 0.5, 0.5))]:
        assert_exact_traversal(o, e, grid, device)
    # e - o overflows along x: crossings at half scale; the depth past 1.8e308 m is inf.
    huge = BOUNDARY_GRIDS["huge"]
    assert_exact_traversal((-1.5e308, -3e307, 1e307), (1.5e308, 3e307, 5e307), huge, device)
    o = torch.tensor([[-1.5e308, -1.5e307, 1e307]], dtype=torch.float64, device=device)
    e = torch.tensor([[1.5e308, -1.5e307, 1e307]], dtype=torch.float64, device=device)
    occupancy = torch.zeros(2, 4, 4, dtype=torch.bool, device=device)
    occupancy[0, 0, 1] = True  # x in [-2e307, 0): entered at x = -2e307, 1.3e308 m from o
    depth = uno_ext.grid_raycast_first_hit(o, e, occupancy, *huge[:2]).item()
    assert math.isclose(depth, 1.3e308, rel_tol=1e-15)


def test_grid_past_the_float64_range_names_voxel_size():
    o = torch.zeros(1, 3, dtype=torch.float64)
    occupancy = torch.zeros(1, 1, 4, dtype=torch.bool)
    for call in (lambda: uno_ext.grid_raycast_visibility(o, o, [0.0, 0.0, 0.0], [1e308, 1.0, 1.0], [4, 1, 1]),
                 lambda: uno_ext.grid_raycast_first_hit(o, o, occupancy, [0.0, 0.0, 0.0], [1e308, 1.0, 1.0])):
        with pytest.raises(RuntimeError, match="'voxel_size' puts the grid's upper corner"):
            call()
