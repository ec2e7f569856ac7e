"""Where the GPU ops' time goes: torch.profiler's per-kernel CUDA time for one call at the
bench_<op>.py shapes, after warm-up, next to the wall time of the same call (their difference is
host work, launches and synchronizations). Cases: deformable_gather fwd+bwd (decoder K = 1 float32,
multi-scale deformable attention), sample_ray_queries (balanced), render_depth free_space fwd+bwd,
msda_gather fwd+bwd (paper levels, bfloat16 value; not in the default cases).

    python bench/profile_ops.py [--scale S] [--rows N] [--cases gather sampler free_space msda]
"""

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import uno_ext  # noqa: E402
from bench_gather import decoder_case, forward_backward_of, msda_case  # noqa: E402
from bench_msda import HEAD_CHANNELS, HEADS, PAPER_LEVELS, POINTS  # noqa: E402
from bench_msda import forward_backward_of as msda_forward_backward_of  # noqa: E402
from bench_render import forward_backward as render_forward_backward  # noqa: E402
from common import timeit  # noqa: E402
from test_render import render_inputs  # noqa: E402
from test_msda_gather import attention_inputs  # noqa: E402
from test_sampler import make_inputs as sampler_inputs  # noqa: E402


def cases(names, scale, device, gen):
    """(label, callable) for each case named."""
    if "gather" in names:
        for size, levels in (decoder_case(torch.float32, scale, device, gen),
                             msda_case(scale, device, gen)):
            yield f"deformable_gather fwd+bwd, {size}", forward_backward_of(
                uno_ext.deformable_gather, levels)
    if "sampler" in names:
        rays, n = int(500_000 * scale), int(900_000 * scale)
        inputs = sampler_inputs(rays, n, n, gen=gen, device=device, seed=1, time_range=(-3.0, 3.0))
        yield (f"sample_ray_queries balanced, {2 * n} q / {rays} rays",
               lambda: uno_ext.sample_ray_queries(**inputs))
    if "free_space" in names:
        occ = render_inputs(max(1, int(100_000 * scale)), 2000, torch.float32, device, gen)
        grad = torch.randn_like(occ)
        yield (f"render_depth free_space fwd+bwd, {occ.shape[0]} x {occ.shape[1]}",
               render_forward_backward(uno_ext.render_depth, occ, "free_space", grad))
    if "msda" in names:
        inputs = attention_inputs(PAPER_LEVELS, HEADS, HEAD_CHANNELS, POINTS, scale, torch.bfloat16,
                                  device, gen)
        yield (f"msda_gather fwd+bwd, {inputs[1].shape[1]} q, bfloat16",
               msda_forward_backward_of(uno_ext.msda_gather, inputs, PAPER_LEVELS))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--rows", type=int, default=12)
    p.add_argument("--cases", nargs="+", default=["gather", "sampler", "free_space"])
    args = p.parse_args()
    gen = torch.Generator().manual_seed(0)
    device = torch.device("cuda")
    for label, run in cases(args.cases, args.scale, device, gen):
        wall = timeit(run, device, repeats=10, warmup=3)
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            run()
            torch.cuda.synchronize()
        # The table ends with the total CUDA time ("Self CUDA time total").
        print(f"\n## {label}: wall {wall * 1e3:.3f} ms (median of 10)")
        print(prof.key_averages().table(sort_by="self_device_time_total", row_limit=args.rows,
                                        max_name_column_width=70))


if __name__ == "__main__":
    main()
