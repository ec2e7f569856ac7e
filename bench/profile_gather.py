"""Where deformable_gather's time goes on the GPU: torch.profiler's per-kernel CUDA time for one
forward + backward at the bench_gather.py shapes (decoder K = 1 float32, and the multi-scale
deformable attention levels), after warm-up.

    python bench/profile_gather.py [--scale S] [--rows N]
"""

import argparse

import torch
from torch.profiler import ProfilerActivity, profile

from bench_gather import decoder_case, forward_backward_of, msda_case

import uno_ext


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--rows", type=int, default=12)
    args = p.parse_args()
    gen = torch.Generator().manual_seed(0)
    device = torch.device("cuda")
    for size, levels in (decoder_case(torch.float32, args.scale, device, gen),
                         msda_case(args.scale, device, gen)):
        run = forward_backward_of(uno_ext.deformable_gather, levels)
        for _ in range(3):
            run()
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            run()
            torch.cuda.synchronize()
        print(f"\n## {size}: fwd+bwd")
        print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=args.rows,
                                        max_name_column_width=60))


if __name__ == "__main__":
    main()
