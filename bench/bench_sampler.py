"""Benchmark of sample_ray_queries against its searchsorted reference at paper scale: 1.8M queries
(900k positives + 900k negatives) from 500k LiDAR-like rays (lengths 2-80 m, half of them future).

    python bench/bench_sampler.py [--device cpu|cuda] [--threads 2] [--scale 0.1] [--markdown]
"""

import sys
from pathlib import Path

import torch
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import uno_ext  # noqa: E402
from common import Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_sampler import (P_MIN, arc_coordinates, assert_counts, balanced_parts,  # noqa: E402
                          check_on_segments, make_inputs)


def check(args) -> None:
    """Ours and the reference agree in distribution on the benchmark's own inputs."""
    ours = uno_ext.sample_ray_queries(**args)
    ref = uno_ext.reference.sample_ray_queries(**args)
    for out in (ours, ref):
        assert_counts(args, out)
        check_on_segments(args, out)
    for (rows, use), (ref_rows, _) in zip(balanced_parts(args, ours), balanced_parts(args, ref)):
        p = stats.ks_2samp(arc_coordinates(args, rows, **use),
                           arc_coordinates(args, ref_rows, **use)).pvalue
        assert p > P_MIN, f"ours and the reference differ in distribution (KS p = {p:.2g})"


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    num_rays = int(500_000 * args.scale)
    n = int(900_000 * args.scale)
    gen = torch.Generator().manual_seed(0)
    inputs = make_inputs(num_rays, n, n, gen=gen, device=args.device, seed=1,
                         time_range=(-3.0, 3.0))  # half the rays are future
    check(inputs)

    bytes_per_ray = 2 * 3 * inputs["origins"].element_size() + inputs["times"].element_size() + 2
    bytes_per_query = 4 * inputs["points"].element_size() + 1 + 8
    peak = copy_bandwidth(args.device) if torch.device(args.device).type == "cuda" else None
    table = Table(peak)
    size = f"{2 * n} q / {num_rays} rays"
    nbytes = bytes_per_ray * num_rays + bytes_per_query * 2 * n
    ref_s = {}
    for mode in ("balanced", "unbalanced"):
        run = {**inputs, "mode": mode}
        ours = timeit(lambda: uno_ext.sample_ray_queries(**run), args.device, args.repeats)
        ref = timeit(lambda: uno_ext.reference.sample_ray_queries(**run), args.device,
                     args.repeats)
        table.add(f"sample_ray_queries {mode}", size, ours, ref, nbytes,
                  note="bytes: rays read once + outputs")
        ref_s[mode] = ref
    # The op without the wrapper's Python argument checks (the C++ kernel checks them too).
    raw = timeit(lambda: torch.ops.uno.sample_ray_queries(**inputs), args.device, args.repeats)
    table.add("torch.ops.uno.sample_ray_queries balanced", size, raw, ref_s["balanced"], nbytes,
              note="no wrapper checks")
    print(f"# sample_ray_queries on {describe(args.device)}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
