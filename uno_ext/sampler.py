"""UnO's occupancy pseudo-labels: ``sample_ray_queries`` (native op ``uno::sample_ray_queries``).

Outputs are labels drawn from data, so the op has no gradient.
"""

from typing import Tuple

import torch

from . import _checks

OP = "sample_ray_queries"
MODES = ("balanced", "unbalanced")
MAX_QUERIES = (2**63 - 1) // 32  # N * 4 float64 coordinates must fit int64 bytes (kMaxQueries)


def check_args(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta, seed,
               mode) -> None:
    """The op's argument checks (shared by the wrapper and the fake kernel)."""
    _checks.tensor(OP, "origins", origins, dim=2, dtypes=_checks.FLOATS, sizes=(None, 3))
    num_rays = origins.shape[0]
    for name, t, dim in (("points", points, 2), ("times", times, 1), ("pos_mask", pos_mask, 1),
                         ("neg_mask", neg_mask, 1)):
        _checks.tensor(OP, name, t)
        _checks.same_device(OP, name, t, "origins", origins)
        _checks.tensor(OP, name, t, dim=dim, sizes=(num_rays, 3)[:dim])
    _checks.same_dtype(OP, "points", points, "origins", origins)
    _checks.same_dtype(OP, "times", times, "origins", origins)
    _checks.tensor(OP, "pos_mask", pos_mask, dtypes=(torch.bool,))
    _checks.tensor(OP, "neg_mask", neg_mask, dtypes=(torch.bool,))
    for name, n in (("n_pos", n_pos), ("n_neg", n_neg)):
        if _checks.integer(OP, name, n) < 0:
            _checks.fail(OP, name, f"must be >= 0, got {n}")
    if n_pos + n_neg > MAX_QUERIES:
        raise ValueError(f"{OP}: arguments 'n_pos' and 'n_neg' must sum to at most {MAX_QUERIES} "
                         f"(the queries' bytes must fit in int64), got n_pos = {n_pos}, "
                         f"n_neg = {n_neg}")
    delta = _checks.finite_scalar(OP, "delta", delta, positive=True)
    top = torch.finfo(origins.dtype).max
    if not isinstance(delta, torch.SymFloat) and delta > top:
        _checks.fail(OP, "delta", f"must lie in the range of the points' dtype {origins.dtype} "
                     f"({top}), got {delta}")
    _checks.integer(OP, "seed", seed)
    if not isinstance(mode, str) or mode not in MODES:
        _checks.fail(OP, "mode", f'must be "balanced" or "unbalanced", got {mode!r}')


def sample_ray_queries(
    origins: torch.Tensor,
    points: torch.Tensor,
    times: torch.Tensor,
    pos_mask: torch.Tensor,
    neg_mask: torch.Tensor,
    n_pos: int,
    n_neg: int,
    delta: float = 0.1,
    seed: int = 0,
    mode: str = "balanced",
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occupancy queries along LiDAR rays (UnO §3.1).

    A ray from sensor position ``s`` to return ``p`` is free on R- = (s, p) and occupied on
    R+ = [p, p + delta * unit(p - s)]. Rays of zero length or with a non-finite origin, point or
    time are never drawn; lengths are computed without squaring out of range, so that rays of
    any finite non-zero length can be (1e-300 m and 1e300 m alike).

    Args:
        origins: ``[R, 3]`` float32/float64, sensor position at each ray's emission time (m).
        points: ``[R, 3]`` same dtype, the rays' returns (m).
        times: ``[R]`` same dtype, emission times (s, relative to the reference time).
        pos_mask: ``[R]`` bool, rays eligible for positives (future rays).
        neg_mask: ``[R]`` bool, rays eligible for negatives (current and future rays).
        n_pos, n_neg: numbers of positive and negative queries (N = n_pos + n_neg, at most
            ``MAX_QUERIES``).
        delta: length of the occupied buffer behind each return (m), > 0 and within the
            points' dtype's range; rays whose return lies within delta of that range (a
            coordinate with ``|p| + delta`` above its largest value) are not drawn as positives.
        seed: key of the counter-based RNG; the same inputs and seed give the same output.
        mode: ``"balanced"``: rows ``[0, n_pos)`` uniform on the union of R+, rows
            ``[n_pos, N)`` uniform on the union of R- (UnO). ``"unbalanced"``: all N rows uniform
            on the union of R- and R+, labelled by the segment they fall in.

    Returns:
        ``queries [N, 4]`` (x, y, z, t) in the points' dtype, with t the ray's time;
        ``labels [N]`` bool (True = occupied); ``ray_index [N]`` int64.

    Raises when a mask selects no eligible ray while its count is > 0, and naming 'points' when
    the total length to draw from exceeds the float64 range.
    """
    check_args(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta, seed, mode)
    return torch.ops.uno.sample_ray_queries(origins, points, times, pos_mask, neg_mask, n_pos,
                                            n_neg, delta, seed, mode)


@torch.library.register_fake("uno::sample_ray_queries")
def _sample_ray_queries_fake(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta,
                             seed, mode="balanced"):
    check_args(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta, seed, mode)
    n = n_pos + n_neg
    return (origins.new_empty((n, 4)), origins.new_empty((n,), dtype=torch.bool),
            origins.new_empty((n,), dtype=torch.int64))
