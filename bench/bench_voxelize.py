"""Benchmark voxelize_scatter against its index_add reference at paper scale.

500k LiDAR-like points (dense near the origin) x 128 channels into the 1600 x 1280 BEV grid
(x in [-100, 150), y in [-100, 100), 0.15625 m), B = 1: forward, and forward + backward (the
backward is a gather), with a float32 grid and with a bfloat16 grid accumulated in float32.
``--scale s`` multiplies the point count and the grid's cell count by s.

    PYTHONPATH=python:. python bench/bench_voxelize.py --threads 2
"""

import math
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import uno_ext  # noqa: E402
from uno_ext import reference  # noqa: E402
from common import Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_voxelize import GRID_BEV, make_inputs  # noqa: E402

CHANNELS = 128
POINTS = 500_000


def scaled_grid(scale: float) -> dict:
    """The BEV grid with its cell count times ``scale`` over the same extent."""
    nx = max(1, round(GRID_BEV["shape"][0] * math.sqrt(scale)))
    ny = max(1, round(GRID_BEV["shape"][1] * math.sqrt(scale)))
    return dict(lower=GRID_BEV["lower"], voxel_size=[250.0 / nx, 200.0 / ny], shape=[nx, ny])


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


def check(inputs: dict, out_dtype: torch.dtype) -> None:
    grid, count, cell = uno_ext.voxelize_scatter(**inputs, out_dtype=out_dtype)
    grid_ref, count_ref, cell_ref = reference.voxelize_scatter(**inputs, out_dtype=out_dtype)
    assert torch.equal(cell, cell_ref) and torch.equal(count, count_ref)
    # Dense cells sum hundreds of points; float32 atomics (CUDA) add them in any order.
    tol = 1e-3 if out_dtype == torch.float32 else 2 ** -7
    torch.testing.assert_close(grid.float(), grid_ref.float(), rtol=tol, atol=tol)


def forward_backward(fn, inputs: dict, out_dtype: torch.dtype, grad: torch.Tensor) -> None:
    feats = inputs["feats"].detach().requires_grad_(True)
    grid = fn(**{**inputs, "feats": feats}, out_dtype=out_dtype)[0]
    grid.backward(grad)


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    device = args.device
    peak = copy_bandwidth(device) if torch.device(device).type == "cuda" else None
    table = Table(peak)
    grid_spec = scaled_grid(args.scale)
    n = max(1, round(POINTS * args.scale))
    size = f"{n} pts x {CHANNELS} -> {grid_spec['shape'][0]} x {grid_spec['shape'][1]}"
    gen = torch.Generator().manual_seed(0)
    for feats_dtype, out_dtype in ((torch.float32, torch.float32),
                                   (torch.bfloat16, torch.bfloat16)):
        inputs = make_inputs(n, CHANNELS, grid_spec, 1, gen=gen, device=device,
                             feats_dtype=feats_dtype, margin=0.0, border_fraction=0.0,
                             lidar=True)
        check(inputs, out_dtype)
        name = f"voxelize_scatter {str(feats_dtype)[6:]}->{str(out_dtype)[6:]}"
        ours = timeit(lambda: uno_ext.voxelize_scatter(**inputs, out_dtype=out_dtype), device,
                      args.repeats)
        ref = timeit(lambda: reference.voxelize_scatter(**inputs, out_dtype=out_dtype), device,
                     args.repeats)
        table.add(f"{name} fwd", size, ours, ref, bytes_moved(inputs, out_dtype, False))
        grad = torch.randn([1] + grid_spec["shape"][::-1] + [CHANNELS], generator=gen)
        grad = grad.to(device, out_dtype)
        ours = timeit(lambda: forward_backward(uno_ext.voxelize_scatter, inputs, out_dtype, grad),
                      device, args.repeats)
        ref = timeit(lambda: forward_backward(reference.voxelize_scatter, inputs, out_dtype,
                                              grad), device, args.repeats)
        table.add(f"{name} fwd+bwd", size, ours, ref, bytes_moved(inputs, out_dtype, True))
        del grad
    print(f"voxelize_scatter on {describe(device)}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
