"""grid_raycast benchmark: 100k LiDAR-like rays through 400 x 400 x 16 cells (0.2 x 0.2 x 0.25 m).

Checks first_hit and visibility against the pure-PyTorch reference on the first 4096 rays, then
times ours against it on all rays (neither op has a gradient, so forward only; the reference, at
~1 ms per ray on a CPU, once) and reports rays/s. On CUDA it also times the CPU kernel on the same
rays (goal: visibility >= 20x the CPU kernel).
"""

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import uno_ext  # noqa: E402
from uno_ext import reference  # noqa: E402
from common import Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_raycast import first_hit_args, make_inputs, visibility_args  # noqa: E402

SHAPE, VOXEL = (400, 400, 16), (0.2, 0.2, 0.25)


def check(x, n_rays: int = 4096) -> None:
    x = dict(x, origins=x["origins"][:n_rays], ends=x["ends"][:n_rays])
    depth = uno_ext.grid_raycast_first_hit(*first_hit_args(x))
    expected = reference.grid_raycast_first_hit(*first_hit_args(x))
    torch.testing.assert_close(depth, expected, rtol=1e-6, atol=0)
    codes = uno_ext.grid_raycast_visibility(*visibility_args(x))
    assert torch.equal(codes, reference.grid_raycast_visibility(*visibility_args(x))), "visibility"


def moved_bytes(x, out_bytes: int) -> int:
    """Bytes the op must move at least: the rays in, the output out, the grid once."""
    return 2 * x["origins"].nbytes + out_bytes + SHAPE[0] * SHAPE[1] * SHAPE[2]


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    n_rays = max(1, int(100_000 * args.scale))
    gen = torch.Generator().manual_seed(0)
    x = make_inputs(gen, n_rays, SHAPE, VOXEL, dtype=torch.float32, device=args.device,
                    lidar=True, occupied=0.001)
    check(x)

    on_cuda = torch.device(args.device).type == "cuda"
    table = Table(copy_bandwidth(args.device) if on_cuda else None)
    size = f"{n_rays} rays, {SHAPE[0]}x{SHAPE[1]}x{SHAPE[2]}"
    ops = {
        "first_hit": (uno_ext.grid_raycast_first_hit, reference.grid_raycast_first_hit,
                      first_hit_args(x), n_rays * 4),
        "visibility": (uno_ext.grid_raycast_visibility, reference.grid_raycast_visibility,
                       visibility_args(x), SHAPE[0] * SHAPE[1] * SHAPE[2]),
    }
    for name, (ours, ref, op_args, out_bytes) in ops.items():
        t_ours = timeit(lambda: ours(*op_args), args.device, args.repeats)
        t_ref = timeit(lambda: ref(*op_args), args.device, repeats=1, warmup=0)
        note = f"ours {n_rays / t_ours / 1e6:.2f} Mrays/s, reference {n_rays / t_ref / 1e6:.3f} Mrays/s"
        table.add(name, size, t_ours, t_ref, moved_bytes(x, out_bytes) if on_cuda else None, note)
        if on_cuda:
            cpu_args = tuple(a.cpu() if isinstance(a, torch.Tensor) else a for a in op_args)
            t_cpu = timeit(lambda: ours(*cpu_args), "cpu", args.repeats)
            table.add(f"{name} vs CPU kernel", size, t_ours, t_cpu, moved_bytes(x, out_bytes),
                      f"reference column: our CPU kernel, {torch.get_num_threads()} threads")
    print(f"# grid_raycast on {describe(args.device)}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
