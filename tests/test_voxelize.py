"""voxelize_scatter: native kernels vs the pure-PyTorch reference, edge cases, gradients, opcheck,
torch.compile, bad input, threads and a grid above 2**31 elements."""

import math

import numpy as np
import pytest
import torch

import uno_ext
from uno_ext import reference

from conftest import assert_same_result, cuda_only, strided_views

GRID_2D = dict(lower=[-3.0, -2.0], voxel_size=[0.5, 0.25], shape=[13, 9])
GRID_3D = dict(lower=[-3.0, -2.0, -1.0], voxel_size=[0.5, 0.25, 0.5], shape=[13, 9, 5])
# The paper's BEV grid: x in [-100, 150), y in [-100, 100) at 0.15625 m -> 1600 x 1280 cells.
GRID_BEV = dict(lower=[-100.0, -100.0], voxel_size=[0.15625, 0.15625], shape=[1600, 1280])

KEYS = ("coords", "feats", "batch", "lower", "voxel_size", "shape", "batch_size")


def make_inputs(n, channels, grid=GRID_2D, batch_size=1, *, gen, device="cpu",
                coord_dtype=torch.float32, feats_dtype=torch.float32, margin=0.15,
                border_fraction=0.25, lidar=False):
    """Random ``voxelize_scatter`` arguments as a dict (all drawn on the CPU from ``gen``).

    Points are uniform over the grid's box widened by ``margin`` of its extent on each side (so
    some fall outside), and each coordinate is snapped exactly onto a cell border (the grid's
    upper border included) with probability ``border_fraction``; the test grids use power-of-two
    voxels so borders are exact in float32. ``lidar`` draws the (x, y) of points instead at
    ranges dense near the origin (range = 100 m * u**2), like a LiDAR sweep. feats ~ N(0, 1).
    """
    lower = torch.tensor(grid["lower"], dtype=torch.float64)
    voxel = torch.tensor(grid["voxel_size"], dtype=torch.float64)
    shape = torch.tensor(grid["shape"], dtype=torch.float64)
    dims = len(grid["shape"])
    extent = voxel * shape
    u = torch.rand(n, dims, generator=gen, dtype=torch.float64)
    coords = lower - margin * extent + u * (1 + 2 * margin) * extent
    if lidar:
        rng = 100.0 * torch.rand(n, generator=gen, dtype=torch.float64) ** 2
        azimuth = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
        coords[:, 0], coords[:, 1] = rng * azimuth.cos(), rng * azimuth.sin()
    k = torch.floor(torch.rand(n, dims, generator=gen, dtype=torch.float64) * (shape + 1))
    snap = torch.rand(n, dims, generator=gen) < border_fraction
    coords = torch.where(snap, lower + k * voxel, coords)
    feats = torch.randn(n, channels, generator=gen, dtype=torch.float64)
    batch = torch.randint(0, batch_size, (n,), generator=gen)
    return dict(coords=coords.to(device, coord_dtype), feats=feats.to(device, feats_dtype),
                batch=batch.to(device), lower=list(grid["lower"]),
                voxel_size=list(grid["voxel_size"]), shape=list(grid["shape"]),
                batch_size=batch_size)


def op_args(inputs, out_dtype=None):
    """Positional arguments of ``torch.ops.uno.voxelize_scatter``."""
    return tuple(inputs[k] for k in KEYS) + (out_dtype,)


def assert_matches(ours, ref, rtol, atol):
    """Cells and counts exactly, grids (compared in float64) to the tolerance."""
    grid, count, cell = ours
    grid_ref, count_ref, cell_ref = ref
    assert grid.shape == grid_ref.shape
    torch.testing.assert_close(cell.cpu(), cell_ref.cpu(), rtol=0, atol=0)
    torch.testing.assert_close(count.cpu(), count_ref.cpu(), rtol=0, atol=0)
    torch.testing.assert_close(grid.cpu().double(), grid_ref.cpu().double(), rtol=rtol, atol=atol)


SIZES = [  # (points, channels, grid, batch size)
    (1, 1, GRID_2D, 1),
    (57, 3, GRID_2D, 2),
    (2000, 16, GRID_2D, 3),
    (3000, 5, GRID_3D, 2),
    (4000, 128, GRID_3D, 1),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,channels,grid,batch_size", SIZES)
def test_matches_reference(device, gen, dtype, n, channels, grid, batch_size):
    inputs = make_inputs(n, channels, grid, batch_size, gen=gen, device=device,
                         coord_dtype=dtype, feats_dtype=dtype)
    inputs["feats"].requires_grad_(True)
    ours = uno_ext.voxelize_scatter(**inputs)
    ref = reference.voxelize_scatter(**inputs)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert ours[0].dtype == dtype
    assert_matches(ours, ref, tol, tol)
    if n >= 50:
        assert (ours[2] >= 0).any() and (ours[2] < 0).any(), "inputs must keep and drop points"

    grad_grid = torch.randn(ours[0].shape, generator=gen, dtype=dtype).to(device)
    (grad_ours,) = torch.autograd.grad(ours[0], inputs["feats"], grad_grid)
    (grad_ref,) = torch.autograd.grad(ref[0], inputs["feats"], grad_grid)
    torch.testing.assert_close(grad_ours, grad_ref, rtol=0, atol=0)


HALF_CASES = [  # (feats dtype, out dtype, rtol, atol): out dtype's rounding of float32 sums
    (torch.bfloat16, torch.bfloat16, 2 ** -7, 1e-3),
    (torch.bfloat16, torch.float32, 1e-5, 1e-5),
    (torch.float16, torch.float16, 2 ** -10, 1e-4),
    (torch.float32, torch.bfloat16, 2 ** -7, 1e-3),
    (torch.float32, torch.float16, 2 ** -10, 1e-4),
    (torch.float64, torch.float32, 1e-6, 1e-6),
]


@pytest.mark.parametrize("feats_dtype,out_dtype,rtol,atol", HALF_CASES)
def test_half_dtypes_vs_float64_reference(device, gen, feats_dtype, out_dtype, rtol, atol):
    inputs = make_inputs(3000, 24, GRID_3D, 2, gen=gen, device=device, feats_dtype=feats_dtype)
    grid, count, cell = uno_ext.voxelize_scatter(**inputs, out_dtype=out_dtype)
    exact = reference.voxelize_scatter(**{**inputs, "feats": inputs["feats"].double()})
    assert grid.dtype == out_dtype
    assert_matches((grid, count, cell), exact, rtol, atol)

    grad_grid = torch.randn(grid.shape, generator=gen).to(device, out_dtype)
    grad = torch.ops.uno.voxelize_scatter_backward(grad_grid, cell, feats_dtype)
    assert grad.dtype == feats_dtype
    rows = torch.where((cell >= 0)[:, None], grad_grid.reshape(-1, 24)[cell.clamp(min=0)], 0)
    torch.testing.assert_close(grad, rows.to(feats_dtype), rtol=0, atol=0)


@cuda_only
@pytest.mark.parametrize("feats_dtype,out_dtype", [
    (torch.float32, torch.float32), (torch.float64, torch.float64),
    (torch.bfloat16, torch.float32), (torch.bfloat16, torch.bfloat16),
    (torch.float32, torch.bfloat16), (torch.float16, torch.float16)])
@pytest.mark.parametrize("n,channels,grid,batch_size", SIZES)
def test_cuda_matches_cpu(gen, feats_dtype, out_dtype, n, channels, grid, batch_size):
    inputs = make_inputs(n, channels, grid, batch_size, gen=gen, feats_dtype=feats_dtype)
    cpu = torch.ops.uno.voxelize_scatter(*op_args(inputs, out_dtype))
    cuda_inputs = {k: v.cuda() if torch.is_tensor(v) else v for k, v in inputs.items()}
    cuda = torch.ops.uno.voxelize_scatter(*op_args(cuda_inputs, out_dtype))
    # The CUDA sort path sums in the CPU's order; only the float32/64 atomic path reorders.
    exact = out_dtype != (torch.float64 if feats_dtype == torch.float64 else torch.float32)
    tol = 0 if exact else (1e-5 if out_dtype == torch.float32 else 1e-12)
    assert_matches(cuda, cpu, tol, tol)

    grad_grid = torch.randn(cpu[0].shape, generator=gen).to(out_dtype)
    grad_cpu = torch.ops.uno.voxelize_scatter_backward(grad_grid, cpu[2], feats_dtype)
    grad_cuda = torch.ops.uno.voxelize_scatter_backward(grad_grid.cuda(), cuda[2], feats_dtype)
    torch.testing.assert_close(grad_cuda.cpu(), grad_cpu, rtol=0, atol=0)


def test_cells_on_borders_and_outside(device, gen):
    # Grid: x in [0, 4), y in [0, 3), unit cells, B = 2; expected cells worked out by hand.
    inf, nan = float("inf"), float("nan")
    points = [  # (x, y, batch, flat cell = (b * 3 + iy) * 4 + ix, or -1)
        (0.0, 0.0, 0, 0),            # the grid's lower corner is inside
        (1.0, 1.0, 0, 5),            # a cell's lower corner belongs to that cell
        (3.999, 2.5, 0, 11),
        (2.0, 0.5, 1, 14),           # second batch item
        (4.0, 0.0, 0, -1),           # the grid's upper x border is outside (half-open)
        (0.5, 3.0, 1, -1),           # the grid's upper y border
        (-1e-9, 1.0, 0, -1),
        (nan, 1.0, 0, -1), (1.0, inf, 1, -1), (-inf, 1.0, 0, -1),
        (1e30, 1.0, 0, -1),
    ]
    coords = torch.tensor([p[:2] for p in points], device=device)
    batch = torch.tensor([p[2] for p in points], device=device)
    feats = torch.randn(len(points), 3, generator=gen).to(device)
    grid, count, cell = uno_ext.voxelize_scatter(coords, feats, batch, [0.0, 0.0], [1.0, 1.0],
                                                 [4, 3], 2)
    assert cell.tolist() == [p[3] for p in points]
    assert count.shape == (2, 3, 4) and count.sum() == 4
    assert count.flatten()[[0, 5, 11, 14]].tolist() == [1, 1, 1, 1]
    torch.testing.assert_close(grid.reshape(-1, 3)[[0, 5, 11, 14]], feats[:4], rtol=0, atol=0)


def test_empty_input(device):
    coords = torch.empty(0, 3, device=device)
    feats = torch.empty(0, 4, device=device)
    batch = torch.empty(0, dtype=torch.long, device=device)
    for out_dtype in (None, torch.bfloat16):
        grid, count, cell = uno_ext.voxelize_scatter(coords, feats, batch, **GRID_3D,
                                                     batch_size=2, out_dtype=out_dtype)
        assert grid.shape == (2, 5, 9, 13, 4) and not grid.any() and not count.any()
        assert cell.shape == (0,)


def test_batch_outside_range_dropped_by_op(device, gen):
    inputs = make_inputs(200, 4, GRID_2D, 2, gen=gen, device=device)
    bad = inputs["batch"].clone()
    bad[:3] = torch.tensor([-1, 2, 1 << 40])
    grid, count, cell = torch.ops.uno.voxelize_scatter(*op_args({**inputs, "batch": bad}))
    assert (cell[:3] == -1).all()
    ref = reference.voxelize_scatter(**{**inputs, "batch": bad})
    assert_matches((grid, count, cell), ref, 1e-5, 1e-5)
    with pytest.raises(ValueError, match="'batch'"):
        uno_ext.voxelize_scatter(**{**inputs, "batch": bad})


@pytest.mark.parametrize("grid", [GRID_2D, GRID_3D], ids=["2d", "3d"])
def test_gradcheck(device, gen, grid):
    inputs = make_inputs(40, 3, grid, 2, gen=gen, device=device, coord_dtype=torch.float64,
                         feats_dtype=torch.float64, margin=0.05)
    # Pile points into few cells so the gradient gathers rows shared by several points.
    inputs["coords"] = inputs["coords"][torch.arange(40) % 7]
    inputs["feats"].requires_grad_(True)

    def grid_of(feats):
        return uno_ext.voxelize_scatter(**{**inputs, "feats": feats})[0]

    assert torch.autograd.gradcheck(grid_of, (inputs["feats"],))


def test_opcheck(device, gen):
    inputs = make_inputs(300, 8, GRID_3D, 2, gen=gen, device=device)
    inputs["feats"].requires_grad_(True)
    torch.library.opcheck(torch.ops.uno.voxelize_scatter.default, op_args(inputs))
    inputs["feats"].requires_grad_(False)
    torch.library.opcheck(torch.ops.uno.voxelize_scatter.default, op_args(inputs, torch.bfloat16))
    _, _, cell = torch.ops.uno.voxelize_scatter(*op_args(inputs))
    grad_grid = torch.randn(2, 5, 9, 13, 8, generator=gen).to(device)
    torch.library.opcheck(torch.ops.uno.voxelize_scatter_backward.default,
                          (grad_grid, cell, torch.float32))


# Strided inputs: the kernels read a contiguous copy, so every layout gives the same bits (on CUDA a
# float32 grid is summed with atomics in no fixed order: the same values to float32 rounding).
@pytest.mark.parametrize("name", ["coords", "feats", "batch"])
@pytest.mark.parametrize("out_dtype", [None, torch.bfloat16])  # on CUDA: atomics, cell-sorted sums
def test_a_strided_input_gives_the_contiguous_result_and_gradient(device, gen, name, out_dtype):
    inputs = make_inputs(300, 8, GRID_3D, 2, gen=gen, device=device)
    grad_grid = torch.randn(2, 5, 9, 13, 8, generator=gen).to(device)

    def run(args):
        feats = args["feats"].detach().requires_grad_()  # strides kept
        grid, count, cell = uno_ext.voxelize_scatter(**{**args, "feats": feats}, out_dtype=out_dtype)
        grid.backward(grad_grid.to(grid.dtype))
        return [grid.detach(), count, cell, feats.grad]

    expected = run(inputs)
    views = strided_views(inputs[name])
    assert views
    exact = device == "cpu" or out_dtype == torch.bfloat16  # bf16: cell-sorted sums
    for layout, view in views.items():
        for got, want in zip(run({**inputs, name: view}), expected, strict=True):
            assert_same_result(got, want, exact)


def test_backward_of_strided_arguments_equals_the_contiguous_one(device, gen):
    inputs = make_inputs(300, 8, GRID_3D, 2, gen=gen, device=device)
    _, _, cell = torch.ops.uno.voxelize_scatter(*op_args(inputs))
    grad_grid = torch.randn(2, 5, 9, 13, 8, generator=gen).to(device)
    backward = torch.ops.uno.voxelize_scatter_backward
    expected = backward(grad_grid, cell, torch.float32)
    for layout in strided_views(cell):  # "sliced": the one layout of a 1-D tensor
        got = backward(strided_views(grad_grid)[layout], strided_views(cell)[layout], torch.float32)
        assert torch.equal(got, expected), layout


def test_torch_compile_fullgraph(gen):
    inputs = make_inputs(500, 8, GRID_2D, 2, gen=gen)

    def pooled(coords, feats, batch):
        grid, count, _ = uno_ext.voxelize_scatter(coords, 2 * feats, batch, GRID_2D["lower"],
                                                  GRID_2D["voxel_size"], GRID_2D["shape"], 2)
        return grid / count.clamp(min=1)[..., None]

    args = (inputs["coords"], inputs["feats"], inputs["batch"])
    compiled = torch.compile(pooled, fullgraph=True)
    torch.testing.assert_close(compiled(*args), pooled(*args), rtol=0, atol=0)


def test_threads_agree(gen):
    inputs = make_inputs(20000, 32, GRID_3D, 2, gen=gen)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = torch.ops.uno.voxelize_scatter(*op_args(inputs))
        grad_one = torch.ops.uno.voxelize_scatter_backward(one[0], one[2], torch.float32)
        torch.set_num_threads(2)
        two = torch.ops.uno.voxelize_scatter(*op_args(inputs))
        grad_two = torch.ops.uno.voxelize_scatter_backward(two[0], two[2], torch.float32)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one + (grad_one,), two + (grad_two,)):
        assert torch.equal(a, b)  # each cell sums its points in point order: bitwise equal


def test_grid_above_2_pow_31_elements(device, gen):
    # A bfloat16 grid of 1 x 1024 x 16400 x 128 = 2.15e9 elements (4.3 GB), points in its last rows.
    big = dict(lower=[-10.0, -4.0], voxel_size=[0.5, 0.25], shape=[16400, 1024])
    rows, channels = 4, 128
    n = 64
    ix = torch.randint(0, 16400, (n,), generator=gen).double()
    iy = torch.randint(1024 - rows, 1024, (n,), generator=gen).double()
    ix[0], iy[0] = 16399, 1023  # the very last cell, past element 2**31
    coords = torch.stack([-10.0 + (ix + 0.5) * 0.5, -4.0 + (iy + 0.5) * 0.25], 1).float()
    feats = torch.randn(n, channels, generator=gen).to(torch.bfloat16)
    batch = torch.zeros(n, dtype=torch.long)
    grid, count, cell = uno_ext.voxelize_scatter(coords.to(device), feats.to(device),
                                                 batch.to(device), **big, batch_size=1)
    assert grid.numel() > 2 ** 31 and cell[0] == 16400 * 1024 - 1
    # The reference on the touched region: the last rows as a grid of their own.
    top = dict(lower=[-10.0, -4.0 + (1024 - rows) * 0.25], voxel_size=big["voxel_size"],
               shape=[16400, rows])
    grid_ref, count_ref, _ = reference.voxelize_scatter(coords, feats, batch, **top, batch_size=1)
    torch.testing.assert_close(grid[0, -rows:].cpu(), grid_ref[0], rtol=0, atol=0)
    assert torch.equal(count[0, -rows:].cpu(), count_ref[0]) and count.sum() == n
    assert not grid[0, 0].any() and not grid[0, 1024 - rows - 1].any()

    grad = torch.ops.uno.voxelize_scatter_backward(grid, cell, torch.bfloat16)
    assert torch.equal(grad, grid.view(-1, channels)[cell])


# Bad input: each case names the argument that the op and the wrapper must name in the error.
def _bad_cases(device):
    def case(name, **changes):
        return name, changes

    return [
        case("coords", coords=lambda x: x.int()),                         # dtype
        case("coords", coords=lambda x: x[:, :1].contiguous()),           # shape: D != len(shape)
        case("feats", feats=lambda x: x.int()),
        case("feats", feats=lambda x: x[:-1]),                            # N mismatch
        case("feats", feats=lambda x: x[:, :0]),                          # no channels
        case("batch", batch=lambda x: x.int()),
        case("batch", batch=lambda x: x[:, None]),
        case("lower", lower=lambda v: [float("nan"), 0.0]),               # non-finite grid spec
        case("lower", lower=lambda v: [0.0, 0.0, 0.0]),                   # wrong length
        case("voxel_size", voxel_size=lambda v: [0.5, float("inf")]),
        case("voxel_size", voxel_size=lambda v: [0.5, 0.0]),              # zero size
        case("voxel_size", voxel_size=lambda v: [-0.5, 0.25]),            # negative size
        case("shape", shape=lambda v: [13, -9]),
        case("shape", shape=lambda v: [13]),
        case("shape", shape=lambda v: [1 << 31, 1 << 31]),                # too large to index
        case("batch_size", batch_size=lambda v: 0),
    ]


@pytest.mark.parametrize("case", range(len(_bad_cases("cpu"))))
def test_bad_input_names_argument(device, gen, case):
    name, changes = _bad_cases(device)[case]
    inputs = make_inputs(20, 8, GRID_2D, 2, gen=gen, device=device)
    bad = {k: changes[k](v) if k in changes else v for k, v in inputs.items()}
    errors = (RuntimeError, ValueError, TypeError)
    with pytest.raises(errors, match=f"'{name}'"):
        torch.ops.uno.voxelize_scatter(*op_args(bad))
    with pytest.raises(errors, match=f"'{name}'"):
        uno_ext.voxelize_scatter(**bad)


def test_bad_out_dtype_names_argument(device, gen):
    inputs = make_inputs(20, 8, GRID_2D, 2, gen=gen, device=device)
    with pytest.raises(RuntimeError, match="'out_dtype'"):
        torch.ops.uno.voxelize_scatter(*op_args(inputs, torch.int32))
    with pytest.raises(ValueError, match="'out_dtype'"):
        uno_ext.voxelize_scatter(**inputs, out_dtype=torch.int32)


@pytest.mark.parametrize("name", ["grad_grid", "cell", "feats_dtype"])
def test_bad_backward_input_names_argument(device, gen, name):
    grad_grid = torch.randn(2, 9, 13, 8, generator=gen).to(device)
    cell = torch.randint(-1, 2 * 9 * 13, (20,), generator=gen).to(device)
    args = {"grad_grid": grad_grid, "cell": cell, "feats_dtype": torch.float32}
    args[name] = {"grad_grid": grad_grid.reshape(-1, 8), "cell": cell.int(),
                  "feats_dtype": torch.int64}[name]
    with pytest.raises(RuntimeError, match=f"'{name}'"):
        torch.ops.uno.voxelize_scatter_backward(*args.values())


@cuda_only
@pytest.mark.parametrize("name", ["coords", "feats", "batch"])
def test_wrong_device_names_argument(gen, name):
    inputs = make_inputs(20, 8, GRID_2D, 2, gen=gen, device="cuda")
    inputs[name] = inputs[name].cpu()
    errors = (RuntimeError, ValueError)
    with pytest.raises(errors, match=f"'{name}'"):
        torch.ops.uno.voxelize_scatter(*op_args(inputs))
    with pytest.raises(errors, match=f"'{name}'"):
        uno_ext.voxelize_scatter(**inputs)


# Devices: a tensor alone on another device (meta here, which every machine has) must be named by
# every kernel the dispatcher may pick: the meta (fake) kernel wins over the CPU one.
@pytest.mark.parametrize("name", ["coords", "feats", "batch"])
def test_forward_names_a_tensor_on_another_device(gen, name):
    inputs = make_inputs(20, 8, GRID_2D, 2, gen=gen)
    inputs[name] = inputs[name].to("meta")
    for call in (lambda: torch.ops.uno.voxelize_scatter(*op_args(inputs)),
                 lambda: uno_ext.voxelize_scatter(**inputs)):
        with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
            call()


# (device of the call, device of the odd tensor out): meta among CPU tensors, and on a GPU
# machine a CPU or meta tensor among CUDA ones.
DEVICE_PAIRS = [("cpu", "meta")] + ([("cuda", "cpu"), ("cuda", "meta")]
                                    if torch.cuda.is_available() else [])


@pytest.mark.parametrize("base, other", DEVICE_PAIRS)
@pytest.mark.parametrize("name", ["grad_grid", "cell"])
def test_backward_names_a_tensor_on_another_device(gen, name, base, other):
    args = {"grad_grid": torch.randn(2, 9, 13, 8, generator=gen).to(base),
            "cell": torch.randint(-1, 2 * 9 * 13, (20,), generator=gen).to(base)}
    args[name] = args[name].to(other)
    with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
        torch.ops.uno.voxelize_scatter_backward(args["grad_grid"], args["cell"], torch.float32)


# Sizes: the wrapper takes integers only, as the raw op does, and never truncates.
@pytest.mark.parametrize("name, value", [("shape", [4.5, 4]), ("shape", [4, "4"]),
                                         ("shape", 4),
                                         ("batch_size", 2.5), ("batch_size", "2"),
                                         ("batch_size", None), ("lower", ["0", 0.0]),
                                         ("lower", 0.0), ("voxel_size", [0.5, None])])
def test_wrapper_rejects_sizes_of_the_wrong_type(gen, name, value):
    inputs = make_inputs(20, 3, GRID_2D, 2, gen=gen)
    inputs[name] = value
    with pytest.raises((ValueError, TypeError), match=f"'{name}'"):
        uno_ext.voxelize_scatter(**inputs)


def test_wrapper_takes_integer_like_sizes(gen):
    inputs = make_inputs(50, 3, GRID_2D, 2, gen=gen)
    want = uno_ext.voxelize_scatter(**inputs)
    got = uno_ext.voxelize_scatter(**{**inputs, "shape": [np.int64(s) for s in inputs["shape"]],
                                      "batch_size": np.int32(2),
                                      "lower": np.array(inputs["lower"])})
    for a, b in zip(got, want):
        assert torch.equal(a, b)


def test_wrapper_on_meta_tensors_gives_the_shapes(gen):
    # The batch-range check reads values, which meta tensors do not have; the raw op's contract
    # (out-of-range batch entries dropped) covers them.
    inputs = make_inputs(20, 3, GRID_3D, 2, gen=gen)
    meta = {k: v.to("meta") if torch.is_tensor(v) else v for k, v in inputs.items()}
    grid, count, cell = uno_ext.voxelize_scatter(**meta, out_dtype=torch.bfloat16)
    assert grid.device.type == "meta" and grid.shape == (2, 5, 9, 13, 3)
    assert grid.dtype == torch.bfloat16
    assert count.shape == (2, 5, 9, 13) and count.dtype == torch.int32
    assert cell.shape == (20,) and cell.dtype == torch.int64
