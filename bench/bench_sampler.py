"""Benchmark of sample_ray_queries against a plain torch.searchsorted sampler at paper scale: 1.8M
queries (900k positives + 900k negatives) from 500k LiDAR-like rays (lengths 2-80 m, half of them
future).

The reference column is ``plain_sampler``, what a user would write for the same distribution:
the cumulative sum of the eligible segment lengths (float64, so that short rays keep their share
of the CDF), uniform draws, ``searchsorted``, and a ``lerp`` along the drawn ray; balanced
positives draw a uniform eligible ray index the same way. It is checked against ours before
timing (two-sample KS on the positions along the segments, label counts, every query on its ray).
``--uno-reference`` also times ``uno_ext.reference.sample_ray_queries`` (the float64 reference
ours is tested against).

    python bench/bench_sampler.py [--device cpu|cuda] [--threads 2] [--scale 0.1] [--markdown]
"""

import sys
from pathlib import Path

import torch
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import uno_ext  # noqa: E402
from common import UNO_REFERENCE, Table, copy_bandwidth, describe, parse_args, timeit  # noqa: E402
from test_sampler import (P_MIN, arc_coordinates, assert_counts, balanced_parts,  # noqa: E402
                          check_on_segments, draw_sets_respected, make_inputs)


def _draw(cum: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """n indices i drawn with probability (cum[i] - cum[i - 1]) / cum[-1]."""
    u = torch.rand(n, generator=gen, dtype=torch.float64, device=cum.device)
    return torch.searchsorted(cum, u * cum[-1], right=True).clamp_(max=cum.numel() - 1)


def plain_sampler(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta=0.1, seed=0,
                  mode="balanced"):
    """Queries [N, 4], labels [N] bool and ray index [N], in the distribution of
    :func:`uno_ext.sample_ray_queries` (no argument checks, no host synchronization)."""
    gen = torch.Generator(device=origins.device)
    gen.manual_seed(seed)
    d = points - origins
    length = d.norm(dim=1)
    valid = torch.isfinite(length) & (length > 0) & torch.isfinite(times)
    neg_len = torch.where(valid & neg_mask, length.double(), 0.0)
    n = n_pos + n_neg
    if mode == "balanced":
        ray = torch.cat([_draw(torch.cumsum(valid & pos_mask, 0).double(), n_pos, gen),
                         _draw(torch.cumsum(neg_len, 0), n_neg, gen)])
        positive = torch.arange(n, device=origins.device) < n_pos
    else:
        seg = neg_len + torch.where(valid & pos_mask, delta, 0.0)
        ray = _draw(torch.cumsum(seg, 0), n, gen)
        positive = torch.rand(n, generator=gen, dtype=torch.float64,
                              device=origins.device) * seg[ray] >= neg_len[ray]
    u = torch.rand(n, 1, generator=gen, dtype=points.dtype, device=origins.device)
    s, p = origins[ray], points[ray]
    behind = p + d[ray] * (delta / length[ray, None])
    xyz = torch.where(positive[:, None], torch.lerp(p, behind, u), torch.lerp(s, p, u))
    return torch.cat([xyz, times[ray, None]], dim=1), positive, ray


def drawn_statistics(args, out, use_neg=True, use_pos=True):
    """Per query: its position along the union of the segments (arc_coordinates), the length of
    its ray (length-weighted draws favour long rays), and its position within its own segment
    as a fraction of the segment (uniform): numpy arrays."""
    queries, labels, ray = (t.cpu() for t in out)
    s = args["origins"].cpu().double()[ray]
    p = args["points"].cpu().double()[ray]
    q = queries[:, :3].double()
    length = (p - s).norm(dim=1)
    within = torch.where(labels, (q - p).norm(dim=1) / args["delta"], (q - s).norm(dim=1) / length)
    return (arc_coordinates(args, out, use_neg, use_pos), length.numpy(), within.numpy())


def check_same_distribution(args, ours, other, name) -> None:
    """``other`` is a valid draw in the distribution of ``ours`` on these inputs: two-sample KS
    tests of each statistic of :func:`drawn_statistics`, per label in balanced mode."""
    assert_counts(args, other)
    check_on_segments(args, other)
    draw_sets_respected(args, other)
    if args["mode"] == "balanced":
        parts = list(zip(balanced_parts(args, ours), balanced_parts(args, other)))
    else:  # the arc coordinate over R- and R+ together also tests the share of positives
        parts = [((ours, {}), (other, {}))]
    for (rows, use), (other_rows, _) in parts:
        for what, x, y in zip(("position along all segments", "ray length", "position in segment"),
                              drawn_statistics(args, rows, **use),
                              drawn_statistics(args, other_rows, **use)):
            p = stats.ks_2samp(x, y).pvalue
            assert p > P_MIN, f"ours and {name} differ in {what} (KS p = {p:.2g})"


def check(args) -> None:
    """Ours, uno_ext.reference and the plain sampler agree in distribution on these inputs."""
    ours = uno_ext.sample_ray_queries(**args)
    assert_counts(args, ours)
    check_on_segments(args, ours)
    check_same_distribution(args, ours, uno_ext.reference.sample_ray_queries(**args),
                            "uno_ext.reference")
    check_same_distribution(args, ours, plain_sampler(**args), "the plain sampler")


def main() -> None:
    args = parse_args(__doc__.splitlines()[0], switches=(UNO_REFERENCE,))
    num_rays = max(1, int(500_000 * args.scale))
    n = max(1, int(900_000 * args.scale))
    gen = torch.Generator().manual_seed(0)
    inputs = make_inputs(num_rays, n, n, gen=gen, device=args.device, seed=1,
                         time_range=(-3.0, 3.0))  # half the rays are future

    bytes_per_ray = 2 * 3 * inputs["origins"].element_size() + inputs["times"].element_size() + 2
    bytes_per_query = 4 * inputs["points"].element_size() + 1 + 8
    table = Table(copy_bandwidth(args.device))
    size = f"{2 * n} q / {num_rays} rays"
    nbytes = bytes_per_ray * num_rays + bytes_per_query * 2 * n
    ref_s = {}
    for mode in ("balanced", "unbalanced"):
        run = {**inputs, "mode": mode}
        check(run)
        ours = timeit(lambda: uno_ext.sample_ray_queries(**run), args.device, args.repeats)
        ref = timeit(lambda: plain_sampler(**run), args.device, args.repeats)
        extra = (timeit(lambda: uno_ext.reference.sample_ray_queries(**run), args.device,
                        args.repeats) if args.uno_reference else None)
        table.add(f"sample_ray_queries {mode}", size, ours, ref, nbytes, uno_reference_s=extra,
                  note="vs plain searchsorted; bytes: rays read once + outputs")
        ref_s[mode] = ref
    # The op without the wrapper's Python argument checks (the C++ kernel checks them too).
    raw = timeit(lambda: torch.ops.uno.sample_ray_queries(**inputs), args.device, args.repeats)
    table.add("torch.ops.uno.sample_ray_queries balanced", size, raw, ref_s["balanced"], nbytes,
              note="no wrapper checks")
    print(f"# sample_ray_queries on {describe(args.device)}, torch {torch.__version__}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
