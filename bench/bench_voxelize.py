"""Benchmark voxelize_scatter against a plain index_add_ into a zero grid, at paper scale.

500k LiDAR-like points (dense near the origin) x 128 channels into the 1600 x 1280 BEV grid
(x in [-100, 150), y in [-100, 100), 0.15625 m), B = 1: forward, and forward + backward (the
backward is a gather), with a float32 grid and with a bfloat16 grid accumulated in float32.
``--scale s`` multiplies the point count and the grid's cell count by s.

The reference column is the fastest of the plain PyTorch versions in ``PLAIN`` (what a user would
write: cells by floor in float64 as the op's contract says, ``index_add_``, ``scatter_add_`` or
``index_put_(accumulate=True)`` into a zero float32 grid with autograd, counts by ``bincount``,
then the cast to the grid's dtype); each is checked against ours before timing, on the
benchmark's inputs and on a small case with dropped points and points on cell borders.
``--uno-reference`` also times ``uno_ext.reference.voxelize_scatter`` (the readable reference
ours is checked against; it also returns each point's cell).

    PYTHONPATH=python:. python bench/bench_voxelize.py --threads 2
"""

import math
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import uno_ext  # noqa: E402
from uno_ext import reference  # noqa: E402
from common import UNO_REFERENCE, Table, copy_bandwidth, describe, fastest, parse_args, timeit  # noqa: E402
from test_voxelize import GRID_BEV, make_inputs  # noqa: E402

CHANNELS = 128
POINTS = 500_000


def scaled_grid(scale: float) -> dict:
    """The BEV grid with its cell count times ``scale`` over the same extent."""
    nx = max(1, round(GRID_BEV["shape"][0] * math.sqrt(scale)))
    ny = max(1, round(GRID_BEV["shape"][1] * math.sqrt(scale)))
    return dict(lower=GRID_BEV["lower"], voxel_size=[250.0 / nx, 200.0 / ny], shape=[nx, ny])


def plain_cells(coords, batch, lower, voxel_size, shape, batch_size):
    """(flat cell [N] int64, inside [N] bool) by the op's rule, floor((x - lower) / voxel) in
    float64, without a boolean mask (no host synchronization)."""
    lower_t = torch.tensor(lower, dtype=torch.float64, device=coords.device)
    voxel_t = torch.tensor(voxel_size, dtype=torch.float64, device=coords.device)
    idx = torch.floor((coords.double() - lower_t) / voxel_t)
    inside = ((idx >= 0) & (idx < torch.tensor(shape, device=coords.device))).all(1)
    inside &= (batch >= 0) & (batch < batch_size)
    idx = torch.where(inside[:, None], idx, 0).long()
    flat = batch
    for d in reversed(range(len(shape))):
        flat = flat * shape[d] + idx[:, d]
    return flat, inside


def plain_voxelize(coords, feats, batch, lower, voxel_size, shape, batch_size, out_dtype, how):
    """(grid [B, (nz,) ny, nx, C] out_dtype, count [B, (nz,) ny, nx] int64) the plain way:
    dropped points' features zeroed, summed into cell 0 by ``how`` (one of ``PLAIN``) in a
    float32 zero grid, counted by ``bincount`` with dropped points in a spare last bin."""
    flat, inside = plain_cells(coords, batch, lower, voxel_size, shape, batch_size)
    sizes = [batch_size] + list(reversed(shape))
    cells = math.prod(sizes)
    src = torch.where(inside[:, None], feats.float(), 0.0)
    grid = torch.zeros(cells, feats.shape[1], device=feats.device)
    if how == "index_add_":
        grid = grid.index_add_(0, flat, src)
    elif how == "scatter_add_":  # the index expanded over the channels (a view, no copy)
        grid = grid.scatter_add_(0, flat[:, None].expand_as(src), src)
    else:
        grid = grid.index_put_((flat,), src, accumulate=True)
    count = torch.bincount(torch.where(inside, flat, cells), minlength=cells + 1)[:cells]
    return grid.to(out_dtype).view(*sizes, feats.shape[1]), count.view(sizes)


PLAIN = ("index_add_", "scatter_add_", "index_put_")


def bytes_moved(inputs: dict, out_dtype: torch.dtype, backward: bool) -> int:
    """What the op must read and write: points in, every grid cell and count out once, and for
    the backward one grid row per point in and the feature gradient out."""
    n, c = inputs["feats"].shape
    feat_bytes = inputs["feats"].element_size()
    out_bytes = torch.empty(0, dtype=out_dtype).element_size()
    cells = inputs["batch_size"] * math.prod(inputs["shape"])
    fwd = (inputs["coords"].nbytes + inputs["batch"].nbytes + inputs["feats"].nbytes
           + cells * (c * out_bytes + 4) + n * 8)
    bwd = n * 8 + n * c * (out_bytes + feat_bytes)
    return fwd + (bwd if backward else 0)


def grid_and_grad(fn, inputs: dict, out_dtype: torch.dtype, grad: torch.Tensor):
    """(grid, count, d(grid . grad)/d feats) of ``fn``."""
    feats = inputs["feats"].detach().requires_grad_(True)
    grid, count = fn(**{**inputs, "feats": feats}, out_dtype=out_dtype)[:2]
    grid.backward(grad)
    return grid.detach(), count, feats.grad


def check(inputs: dict, out_dtype: torch.dtype, gen) -> None:
    """Ours against uno_ext.reference (cells, counts, grid) and against each plain version (grid,
    counts, feature gradient)."""
    grid, count, cell = uno_ext.voxelize_scatter(**inputs, out_dtype=out_dtype)
    grid_ref, count_ref, cell_ref = reference.voxelize_scatter(**inputs, out_dtype=out_dtype)
    assert torch.equal(cell, cell_ref) and torch.equal(count, count_ref)
    # Dense cells sum hundreds of points; float32 atomics (CUDA) add them in any order.
    tol = 1e-3 if out_dtype == torch.float32 else 2 ** -7
    torch.testing.assert_close(grid.float(), grid_ref.float(), rtol=tol, atol=tol)
    grad = torch.randn(grid.shape, generator=gen).to(grid)
    ours = grid_and_grad(uno_ext.voxelize_scatter, inputs, out_dtype, grad)
    for how in PLAIN:
        plain = grid_and_grad(lambda **a: plain_voxelize(**a, how=how), inputs, out_dtype, grad)
        assert plain[0].dtype == ours[0].dtype, how
        torch.testing.assert_close(plain[0].float(), ours[0].float(), rtol=tol, atol=tol)
        assert torch.equal(plain[1].int(), ours[1]), how
        assert torch.equal(plain[2], ours[2]), how  # a gather: exact, dropped points get 0


def main() -> None:
    args = parse_args(__doc__.splitlines()[0], switches=(UNO_REFERENCE,))
    device = args.device
    table = Table(copy_bandwidth(device))
    grid_spec = scaled_grid(args.scale)
    n = max(1, round(POINTS * args.scale))
    size = f"{n} pts x {CHANNELS} -> {grid_spec['shape'][0]} x {grid_spec['shape'][1]}"
    gen = torch.Generator().manual_seed(0)
    for feats_dtype, out_dtype in ((torch.float32, torch.float32),
                                   (torch.bfloat16, torch.bfloat16)):
        # Edge cases first: points outside the grid and on cell borders (the benchmark's LiDAR
        # points all fall inside).
        check(make_inputs(3000, 16, scaled_grid(1e-3), 2, gen=gen, device=device,
                          feats_dtype=feats_dtype), out_dtype, gen)
        inputs = make_inputs(n, CHANNELS, grid_spec, 1, gen=gen, device=device,
                             feats_dtype=feats_dtype, margin=0.0, border_fraction=0.0,
                             lidar=True)
        check(inputs, out_dtype, gen)
        name = f"voxelize_scatter {str(feats_dtype)[6:]}->{str(out_dtype)[6:]}"
        grad = torch.randn([1] + grid_spec["shape"][::-1] + [CHANNELS], generator=gen)
        grad = grad.to(device, out_dtype)
        for label, backward in (("fwd", False), ("fwd+bwd", True)):
            def run(fn):
                if backward:
                    return lambda: grid_and_grad(fn, inputs, out_dtype, grad)
                return lambda: fn(**inputs, out_dtype=out_dtype)

            ours = timeit(run(uno_ext.voxelize_scatter), device, args.repeats)
            plain = {how: run(lambda how=how, **a: plain_voxelize(**a, how=how)) for how in PLAIN}
            ref, how = fastest(plain, device, args.repeats)
            extra = (timeit(run(reference.voxelize_scatter), device, args.repeats)
                     if args.uno_reference else None)
            table.add(f"{name} {label}", size, ours, ref, bytes_moved(inputs, out_dtype, backward),
                      note=f"vs {how} (fp32 sums, bincount)", uno_reference_s=extra)
        grad = None  # frees it before the next dtype's; the closures above are done with it
    print(f"voxelize_scatter on {describe(device)}, torch {torch.__version__}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
