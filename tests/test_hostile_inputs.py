"""Hostile inputs found by fuzzing (issue: "no silent garbage"): extreme magnitudes give exact answers,
computed in a scaled form; an expanded occupancy grid is traversed in place, without a copy.

Every expected value is computed independently, in exact rational arithmetic (fractions.Fraction of
the float inputs), never with the kernels' formulas.
"""

import math
import random
from fractions import Fraction

import pytest
import torch

import uno_ext
from uno_ext import reference

F64 = torch.float64
INF = float("inf")


# ---------------------------------------------------------------- exact oracles (fractions)

def planes(lower, voxel, n):
    """The grid's planes as the contract defines them (csrc/grid_raycast.h): the float64 values
    lower + k * voxel, taken exactly as rationals."""
    return [Fraction(float(lower) + k * float(voxel)) for k in range(n + 1)]


def cell_intervals(o, e, lower, voxel, shape):
    """{flat cell: t_enter} for the cells the segment o -> e spends a positive range of t in (brute
    force over every cell: the segment's parameter interval inside each box, exactly). An axis the
    segment is parallel to puts it in the half-open cell [plane k, plane k + 1)."""
    o = [Fraction(float(x)) for x in o]
    e = [Fraction(float(x)) for x in e]
    p = [planes(lower[a], voxel[a], shape[a]) for a in range(3)]
    per_axis = []  # per axis: [(cell, t_lo, t_hi)] with t clipped to [0, 1]
    for a in range(3):
        d = e[a] - o[a]
        cells = []
        for k in range(shape[a]):
            lo, hi = p[a][k], p[a][k + 1]
            if d == 0:
                if lo <= o[a] < hi:
                    cells.append((k, Fraction(0), Fraction(1)))
                continue
            t0, t1 = sorted(((lo - o[a]) / d, (hi - o[a]) / d))
            t0, t1 = max(t0, Fraction(0)), min(t1, Fraction(1))
            if t1 > t0:
                cells.append((k, t0, t1))
        per_axis.append(cells)
    out = {}
    for ix, x0, x1 in per_axis[0]:
        for iy, y0, y1 in per_axis[1]:
            for iz, z0, z1 in per_axis[2]:
                t0, t1 = max(x0, y0, z0), min(x1, y1, z1)
                if t1 > t0:
                    out[(iz * shape[1] + iy) * shape[0] + ix] = t0
    return out


def exact_length(o, e, t=Fraction(1)):
    """t |e - o| rounded to float64 (inf past its range), from the exact sum of squares."""
    d = [Fraction(float(b)) - Fraction(float(a)) for a, b in zip(o, e)]
    m = max(abs(x) for x in d)
    if m == 0 or t == 0:
        return 0.0
    return float(t * m / 4) * 4.0 * math.sqrt(float(sum((x / m) ** 2 for x in d)))


def exact_first_hit(o, e, occupancy, lower, voxel):
    nz, ny, nx = occupancy.shape
    occupied = occupancy.reshape(-1)
    hits = [t for cell, t in cell_intervals(o, e, lower, voxel, (nx, ny, nz)).items()
            if occupied[cell]]
    return exact_length(o, e, min(hits)) if hits else INF


def one_ray(o, e, dtype=F64):
    return torch.tensor([o], dtype=dtype), torch.tensor([e], dtype=dtype)


# ---------------------------------------------------------------- 1. far segments through the grid

GRID = ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [4, 4, 4])


@pytest.mark.parametrize("far", [1e16, 1e17, 1e100, 1e300, 1.7e308])
def test_far_segment_first_hit_is_the_distance_to_the_occupied_cell(far):
    lower, voxel, _ = GRID
    occupancy = torch.zeros(4, 4, 4, dtype=torch.bool)
    occupancy[1, 1, 2] = True  # x in [2, 3)
    for o, e in [((-far, 1.5, 1.5), (far, 1.5, 1.5)), ((far, 1.5, 1.5), (-far, 1.5, 1.5))]:
        depth = uno_ext.grid_raycast_first_hit(*one_ray(o, e), occupancy, lower, voxel).item()
        expected = exact_first_hit(o, e, occupancy, lower, voxel)
        assert math.isfinite(expected) and math.isclose(depth, expected, rel_tol=1e-15), (o, e, depth)


@pytest.mark.parametrize("far", [1e16, 1e17, 1e100, 1e300])
def test_far_segment_visibility_marks_every_cell_it_crosses(far):
    lower, voxel, shape = GRID
    codes = uno_ext.grid_raycast_visibility(*one_ray((-far, 1.5, 2.5), (far, 1.5, 2.5)), lower, voxel,
                                            shape)
    expected = torch.zeros(4, 4, 4, dtype=torch.uint8)
    expected[2, 1, :] = 1  # free
    assert torch.equal(codes, expected)


def test_far_slanted_segments_match_the_exact_traversal():
    """Segments with one or both ends 1e17 to 1e300 m away along a random axis (the others inside or
    near the grid): the cells and the depth of entering each equal the exact ones."""
    rng = random.Random(0)
    lower, voxel, shape = [-0.3, 0.1, -2.0], [0.25, 0.5, 0.75], [5, 4, 3]
    for _ in range(60):
        axis, far = rng.randrange(3), 10.0 ** rng.choice([17, 30, 150, 300])
        ends = []
        for side in (-1, 1):
            p = [lower[a] + rng.uniform(-0.2, 1.2) * shape[a] * voxel[a] for a in range(3)]
            if side == -1 or rng.random() < 0.5:
                p[axis] = side * far * rng.uniform(0.5, 1.0)
            ends.append(p)
        if rng.random() < 0.5:
            ends.reverse()
        o, e = ends
        exact = cell_intervals(o, e, lower, voxel, shape)
        codes = uno_ext.grid_raycast_visibility(*one_ray(o, e), lower, voxel, shape).flatten()
        assert torch.equal(codes, reference.grid_raycast_visibility(*one_ray(o, e), lower, voxel,
                                                                    shape).flatten())
        free = set((codes >= 1).nonzero().flatten().tolist())
        point_cell = (codes == 2).nonzero().flatten().tolist()
        assert free - set(point_cell) == set(exact) - set(point_cell), (o, e)
        for cell, t in exact.items():
            occupancy = torch.zeros(shape[2] * shape[1] * shape[0], dtype=torch.bool)
            occupancy[cell] = True
            occupancy = occupancy.view(shape[2], shape[1], shape[0])
            for module in (uno_ext, reference):
                depth = module.grid_raycast_first_hit(*one_ray(o, e), occupancy, lower, voxel).item()
                assert math.isclose(depth, exact_length(o, e, t), rel_tol=1e-13), (module, o, e, cell)


# ---------------------------------------------------------------- 2. samples on extreme rays

def on_segment(s, p, x, positive, delta, rel, tiny):
    """Whether x lies on R+ = [p, p + delta unit(p - s)] (positive) or on [s, p], up to the rounding
    of x's coordinates: rel times their magnitude plus a few of the dtype's smallest subnormals.
    Exact rationals: the offset from the segment's start, split into along and across the line."""
    s, p, x = ([Fraction(float(v)) for v in a] for a in (s, p, x))
    d = [p[c] - s[c] for c in range(3)]
    dd = sum(v * v for v in d)
    base = p if positive else s
    w = [x[c] - base[c] for c in range(3)]
    t = sum(w[c] * d[c] for c in range(3)) / dd  # along, in units of |p - s|
    across = [w[c] - t * d[c] for c in range(3)]
    slack = rel * max(abs(v) for v in x + base) + 4 * tiny
    if sum(v * v for v in across) > slack ** 2:
        return "off the line"
    if t < 0 and t * t * dd > slack ** 2:
        return "before the segment"
    if positive and t > 0 and t * t * dd > (Fraction(delta) + slack) ** 2:
        return "past p + delta"
    if not positive and t > 1 and (t - 1) ** 2 * dd > slack ** 2:
        return "past p"
    return None


EXTREME_RAYS = {  # name: (dtype, origins, points)
    "subnormal_length": (F64, [[0.0, 0.0, -1e-323], [0.0, -1e-323, 5e-324], [0.0, 0.0, 0.0]],
                         [[5e-324, -1e-323, -1e-323], [-5e-324, -5e-324, 5e-324], [3e-320, 1e-321, 0.0]]),
    "length_1e-300": (F64, [[0.0, 0.0, 0.0], [1e-300, -2e-300, 0.0]],
                      [[1e-300, 2e-300, -1e-300], [3e-300, 1e-300, 4e-300]]),
    "returns_at_1e200": (F64, [[1.0, 2.0, 3.0], [1e200, 1.0, -1.0]],
                         [[1e200, -2e200, 3e200], [-1e200, 3e199, 1e200]]),
    "float32_subnormal": (torch.float32, [[0.0, 0.0, 0.0], [1e-44, -3e-45, 0.0]],
                          [[1e-40, 3e-41, -2e-40], [-1e-44, 1e-44, 4e-45]]),
    "float32_1e30": (torch.float32, [[1.0, 2.0, 3.0]], [[1e30, -2e30, 3e29]]),
}


@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
@pytest.mark.parametrize("case", EXTREME_RAYS.values(), ids=EXTREME_RAYS.keys())
def test_samples_of_extreme_rays_lie_on_their_segments(case, mode):
    dtype, origins, points = case
    o, p = torch.tensor(origins, dtype=dtype), torch.tensor(points, dtype=dtype)
    rays = len(o)
    mask = torch.ones(rays, dtype=torch.bool)
    rel = Fraction(1, 2**50) if dtype == F64 else Fraction(1, 2**22)
    tiny = Fraction(1, 2**1074) if dtype == F64 else Fraction(1, 2**149)
    for delta in (0.1, 1e-300 if dtype == F64 else 1e-30):
        q, labels, ray = uno_ext.sample_ray_queries(o, p, torch.zeros(rays, dtype=dtype), mask, mask,
                                                    64, 64, delta, 7, mode)
        assert set(ray.tolist()) == set(range(rays))
        for i in range(len(q)):
            r = ray[i].item()
            why = on_segment(o[r].tolist(), p[r].tolist(), q[i, :3].tolist(), bool(labels[i]), delta,
                             rel, tiny)
            assert why is None, (why, o[r].tolist(), p[r].tolist(), q[i].tolist(), bool(labels[i]))


# ---------------------------------------------------------------- 3. origins on faces of a decimal grid

DECIMAL = ([0.1, -0.3, 0.7], [0.3, 0.2, 0.7], [10, 5, 4])


def test_origin_on_a_face_of_a_decimal_grid():
    """The fuzzed case: (2.5, -0.1, 2.1) lies on the float64 plane x = 0.1 + 8 * 0.3 = 2.5 (the
    contract's planes; exact rationals of 0.1 and 0.3 would put it 3e-17 m inside cell 8) and moves
    to -x: it starts in cell 7, and cell 8, whose face it only touches, is never entered."""
    lower, voxel, (nx, ny, nz) = DECIMAL
    o, e = (2.5, -0.1, 2.1), (0.7, 0.5, 2.1)
    O, E = one_ray(o, e)
    for cell in range(nx * ny * nz):
        occupancy = torch.zeros(nz * ny * nx, dtype=torch.bool)
        occupancy[cell] = True
        occupancy = occupancy.view(nz, ny, nx)
        depth = uno_ext.grid_raycast_first_hit(O, E, occupancy, lower, voxel).item()
        expected = exact_first_hit(o, e, occupancy, lower, voxel)
        assert depth == expected or math.isclose(depth, expected, rel_tol=1e-13), (cell, depth, expected)
    occupancy = torch.zeros(nz, ny, nx, dtype=torch.bool)
    occupancy[2, 0, 7] = True
    assert uno_ext.grid_raycast_first_hit(O, E, occupancy, lower, voxel).item() == 0.0


def test_random_on_face_origins_match_exact_first_hit():
    rng = random.Random(3)
    gen = torch.Generator().manual_seed(3)
    lower, voxel, shape = DECIMAL
    for _ in range(40):
        occupancy = torch.rand(shape[2], shape[1], shape[0], generator=gen) < 0.3
        axes = rng.sample(range(3), rng.randint(1, 3))  # on a face, an edge or a corner
        o = [float(lower[a]) + rng.randint(1, shape[a] - 1) * float(voxel[a]) if a in axes else
             lower[a] + rng.uniform(0, shape[a] * voxel[a]) for a in range(3)]
        e = [lower[a] + rng.uniform(-0.2, 1.2) * shape[a] * voxel[a] for a in range(3)]
        if rng.random() < 0.3:
            e[axes[0]] = o[axes[0]]  # parallel to the face it starts on
        depth = uno_ext.grid_raycast_first_hit(*one_ray(o, e), occupancy, lower, voxel).item()
        expected = exact_first_hit(o, e, occupancy, lower, voxel)
        assert depth == expected or math.isclose(depth, expected, rel_tol=1e-13), (o, e, depth, expected)


# ---------------------------------------------------------------- 4. expanded and strided grids

@pytest.mark.parametrize("shape", [(1, 1, 2**31), (2**10, 2**10, 2**40)], ids=["2^31", "2^60"])
def test_expanded_occupancy_is_traversed_without_a_copy(shape):
    """An expansion of one cell to [1, 1, 2^31] (the fuzzed case: a copy allocates 2 GiB) or to
    2^60 cells (a copy cannot be allocated at all): read in place, 20 short rays anywhere in the
    grid take no time. All free: no hit; all occupied: the depth of entering the grid."""
    nz, ny, nx = shape
    gen = torch.Generator().manual_seed(0)
    x = torch.randint(0, nx - 4, (20,), generator=gen).double() + 0.5
    z = torch.randint(0, max(nz - 1, 1), (20,), generator=gen).double() + 0.25
    origins = torch.stack([x, torch.full_like(x, -1.0), z], 1)
    ends = torch.stack([x + 3.0, torch.full_like(x, 2.0), z + 0.5], 1)
    lower, voxel = [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]
    free = torch.zeros(1, 1, 1, dtype=torch.bool).expand(*shape)
    occupied = torch.ones(1, 1, 1, dtype=torch.bool).expand(*shape)
    assert free.stride(2) == 0
    assert uno_ext.grid_raycast_first_hit(origins, ends, free, lower, voxel).isinf().all()
    depth = uno_ext.grid_raycast_first_hit(origins, ends, occupied, lower, voxel)
    # The exact answer on a window of occupied cells around each ray, inside the grid's y and z.
    window = torch.ones(min(nz, 4), 4, 8, dtype=torch.bool)
    expected = [exact_first_hit(o, e, window, [math.floor(o[0]) - 2.0, 0.0,
                                               max(math.floor(o[2]) - 1.0, 0.0)], voxel)
                for o, e in zip(origins.tolist(), ends.tolist())]
    assert all(math.isfinite(d) for d in expected)
    torch.testing.assert_close(depth, torch.tensor(expected, dtype=F64), rtol=1e-14, atol=0)


def test_strided_occupancy_gives_the_contiguous_result():
    gen = torch.Generator().manual_seed(1)
    nx, ny, nz = 9, 7, 5
    lower, voxel = [-2.25, -0.875, -1.875], [0.5, 0.25, 0.75]
    origins = torch.tensor(lower, dtype=F64) + 6 * torch.rand(200, 3, generator=gen, dtype=F64) - 1
    ends = torch.tensor(lower, dtype=F64) + 6 * torch.rand(200, 3, generator=gen, dtype=F64) - 1
    base = torch.rand(2 * nx + 1, ny, 3 * nz, generator=gen) < 0.15
    views = {
        "transposed": base[:nx, :, :nz].permute(2, 1, 0),  # [nz, ny, nx], x innermost in memory
        "sliced": base.permute(2, 1, 0)[1::3, :, ::2],
        "expanded": (torch.rand(nz, 1, nx, generator=gen) < 0.15).expand(nz, ny, nx),
    }
    for name, occupancy in views.items():
        assert not occupancy.is_contiguous()
        depth = uno_ext.grid_raycast_first_hit(origins, ends, occupancy, lower, voxel)
        dense = uno_ext.grid_raycast_first_hit(origins, ends, occupancy.contiguous(), lower, voxel)
        assert torch.equal(depth, dense), name
