"""render_depth vs its pure-PyTorch reference at paper scale: 100k rays x 2000 samples.

``--scale`` multiplies the number of rays (the 2000 samples per ray are the paper's N_r).
Subnormals are flushed to zero for the reference too (torch.set_flush_denormal), as our CPU kernels
do: transmittance decays through the subnormal range after a surface, where x86 is ~100x slower.
Run: ``PYTHONPATH=python:. python bench/bench_render.py --threads 2``
"""

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import uno_ext  # noqa: E402
from common import Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_render import render_inputs, tolerances  # noqa: E402
from uno_ext import reference  # noqa: E402

STEP = 0.1  # the paper's renderer samples every 0.1 m
CHECKED_RAYS = 2000  # gradients are checked on this many rays before timing


def forward(fn, occ, mode):
    return lambda: fn(occ, STEP, mode)


def forward_backward(fn, occ, mode, grad_out):
    x = occ.detach().requires_grad_()
    return lambda: torch.autograd.grad(fn(x, STEP, mode), x, grad_out)


def check(occ, mode):
    """Our op against the reference: forward on the whole input, gradients on its first rays."""
    tol = tolerances(occ.dtype)
    torch.testing.assert_close(uno_ext.render_depth(occ, STEP, mode),
                               reference.render_depth(occ, STEP, mode), **tol)
    if mode == "threshold":
        return
    head = occ[:CHECKED_RAYS]
    grad_out = torch.randn_like(reference.render_depth(head, STEP, mode))
    ours = forward_backward(uno_ext.render_depth, head, mode, grad_out)()
    ref = forward_backward(reference.render_depth, head, mode, grad_out)()
    torch.testing.assert_close(ours, ref, **tol)


def main():
    args = parse_args(__doc__)
    torch.set_flush_denormal(True)
    rays, samples = max(1, int(100_000 * args.scale)), 2000
    gen = torch.Generator().manual_seed(0)
    occ = render_inputs(rays, samples, torch.float32, args.device, gen)
    peak = copy_bandwidth(args.device) if torch.device(args.device).type == "cuda" else None
    table = Table(peak)
    size = f"{rays} x {samples}"
    rs_bytes = occ.numel() * occ.element_size()  # one pass over an [R, S] tensor
    # Bytes each op must move: fwd reads occ (and writes [R, S] for free_space); bwd reads occ and
    # grad and writes grad_occ.
    cases = [
        ("threshold", False, rs_bytes),
        ("expected", False, rs_bytes),
        ("expected", True, 3 * rs_bytes),
        ("free_space", False, 2 * rs_bytes),
        ("free_space", True, 5 * rs_bytes),
    ]
    for mode in ("threshold", "expected", "free_space"):
        check(occ, mode)
    for mode, backward, nbytes in cases:
        if backward:
            grad_out = torch.randn_like(uno_ext.render_depth(occ, STEP, mode))
            ours = forward_backward(uno_ext.render_depth, occ, mode, grad_out)
            ref = forward_backward(reference.render_depth, occ, mode, grad_out)
        else:
            ours = forward(uno_ext.render_depth, occ, mode)
            ref = forward(reference.render_depth, occ, mode)
        t_ours = timeit(ours, args.device, args.repeats)
        t_ref = timeit(ref, args.device, args.repeats)
        name = f"render_depth {mode} " + ("fwd+bwd" if backward else "fwd")
        table.add(name, size, t_ours, t_ref, nbytes)
    print(f"render_depth on {describe(args.device)}" +
          (f", copy bandwidth {peak / 1e9:.0f} GB/s" if peak else ""))
    table.print(args.markdown)


if __name__ == "__main__":
    main()
