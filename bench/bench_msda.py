"""Benchmark of uno::msda_gather, the multi-scale deformable attention's sampling, against
(a) the per-level path the model used before it: one uno::deformable_gather per level with the heads
folded into the batch, and the permute copies that folding needs, and (b) the plain PyTorch a user
would write: per-level F.grid_sample (Deformable DETR's PyTorch fallback).

Paper shapes on CUDA: levels 320 x 400, 160 x 200, 80 x 100 (every one of the N = 168,000 tokens
is a query), 8 heads x 16 channels, 4 points per level within 2 pixels of each query's reference
point, batch 1, float32 and bfloat16 value (float32 loc and weight, attention weights from a
softmax). On the CPU the levels are 4x smaller per side (80 x 100, 40 x 50, 20 x 25). ``--scale``
multiplies the query count. Every path starts from the op's inputs ([B, N, heads, D] value,
[B, Q, heads, L, P, 2] loc) and ends with [B, Q, heads, D]. Bytes are the least the op must move:
value, loc, weight read and out written (forward), plus grad_out, value, loc, weight read and
grad_value, grad_loc, grad_weight written (backward). ``peak`` is the most memory a fwd+bwd call
allocates beyond its inputs (CUDA).

    python bench/bench_msda.py [--device cpu|cuda] [--threads N] [--scale S] [--markdown]
"""

import pathlib
import sys

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import uno_ext  # noqa: E402
from common import Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_gather import TOLERANCE  # noqa: E402
from test_msda_gather import (assert_all_close, attention_inputs, grid_sample_msda,  # noqa: E402
                              output_and_grads)

PAPER_LEVELS = ((320, 400), (160, 200), (80, 100))
CPU_LEVELS = ((80, 100), (40, 50), (20, 25))
HEADS, HEAD_CHANNELS, POINTS = 8, 16, 4
CHECKED_QUERIES = 20_000


def per_level_gather(value, shapes, loc, weight):
    """The model's former path: per level, [B * heads, rows, cols, D] maps, loc and weight with
    heads folded into the batch, one deformable_gather each, summed, heads unfolded."""
    B, _, heads, D = value.shape
    Q, P = loc.shape[1], loc.shape[4]
    out, start = 0, 0
    for level, (rows, cols) in enumerate(shapes):
        level_value = value[:, start:start + rows * cols].reshape(B, rows, cols, heads, D)
        level_value = level_value.permute(0, 3, 1, 2, 4).reshape(B * heads, rows, cols, D)
        level_loc = loc[:, :, :, level].transpose(1, 2).reshape(B * heads, Q, P, 2)
        level_weight = weight[:, :, :, level].transpose(1, 2).reshape(B * heads, Q, P)
        out = out + uno_ext.deformable_gather(level_value.contiguous(), level_loc.contiguous(),
                                              level_weight.contiguous())
        start += rows * cols
    return out.view(B, heads, Q, D).transpose(1, 2)


def check(value, shapes, loc, weight):
    """Ours against uno_ext.reference on the first queries (forward and gradients), and both timed
    baselines against ours on every query (forward)."""
    q = min(CHECKED_QUERIES, loc.shape[1])
    few = [t[:, :q].contiguous() for t in (loc, weight)]
    grad = torch.randn(1, q, HEADS, HEAD_CHANNELS, device=value.device).to(value.dtype)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, few[0], few[1], grad)
    expected = output_and_grads(uno_ext.reference.msda_gather, value, shapes, few[0], few[1], grad)
    assert_all_close(ours, expected, value.dtype)
    out = uno_ext.msda_gather(value, shapes, loc, weight)
    # grid_sample's normalised locations round in float32 (~1e-5 pixels): float16's tolerance.
    loose = torch.bfloat16 if value.dtype == torch.bfloat16 else torch.float16
    for baseline in (per_level_gather, grid_sample_msda):
        torch.testing.assert_close(baseline(value, shapes, loc, weight).double(), out.double(), **TOLERANCE[loose],
                                   msg=lambda m, name=baseline.__name__: f"{name}: {m}")


def forward_of(fn, inputs, shapes):
    value, loc, weight = inputs
    return lambda: fn(value, shapes, loc, weight)


def forward_backward_of(fn, inputs, shapes):
    value, loc, weight = [t.detach().clone().requires_grad_() for t in inputs]
    grad = torch.randn(value.shape[0], loc.shape[1], value.shape[2], value.shape[3],
                       device=value.device).to(value.dtype)

    def run():
        return torch.autograd.grad(fn(value, shapes, loc, weight), (value, loc, weight), grad)

    return run


def bytes_moved(inputs, backward):
    value, loc, weight = inputs
    v, l, w = (t.numel() * t.element_size() for t in (value, loc, weight))
    out = loc.shape[1] * value.shape[2] * value.shape[3] * value.element_size()
    return v + l + w + out + ((out + v + l + w) + (v + l + w) if backward else 0)


def peak_bytes(run, device):
    """Memory a call allocates beyond what is allocated before it (CUDA; None elsewhere)."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    run()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() - before


def main():
    args = parse_args(__doc__)
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    cuda = device.type == "cuda"
    levels = PAPER_LEVELS if cuda else CPU_LEVELS
    table = Table(copy_bandwidth(device) if cuda else None)
    baselines = (("per-level deformable_gather", per_level_gather),
                 ("per-level F.grid_sample", grid_sample_msda))
    for dtype in (torch.float32, torch.bfloat16):
        inputs = attention_inputs(levels, HEADS, HEAD_CHANNELS, POINTS, args.scale, dtype, device,
                                  gen)
        check(inputs[0], levels, inputs[1], inputs[2])
        size = (f"{inputs[1].shape[1] / 1e3:.1f}k q, levels {'/'.join(f'{r}x{c}' for r, c in levels)}, "
                f"{HEADS} heads x {HEAD_CHANNELS} ch, {POINTS} pts, {str(dtype)[6:]}")
        for label, make, backward in (("fwd", forward_of, False),
                                      ("fwd+bwd", forward_backward_of, True)):
            ours_run = make(uno_ext.msda_gather, inputs, levels)
            ours = timeit(ours_run, device, args.repeats)
            ours_peak = peak_bytes(ours_run, device) if backward else None
            for name, fn in baselines:
                ref_run = make(fn, inputs, levels)
                ref = timeit(ref_run, device, args.repeats)
                note = f"vs {name}"
                if ours_peak is not None:
                    ref_peak = peak_bytes(ref_run, device)
                    note += f"; peak {ours_peak / 2**20:.0f} MiB vs {ref_peak / 2**20:.0f} MiB"
                table.add(f"msda_gather {label}", size, ours, ref, bytes_moved(inputs, backward),
                          note=note)
    print(f"msda_gather on {describe(device)}, torch {torch.__version__}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
