"""sample_ray_queries: the op against its reference in distribution, the statistics of UnO's
pseudo-labels, the counter-based RNG, edge cases, bad input, threads, compile and 64-bit sizes."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

import uno_ext
from conftest import cuda_only, strided_views
from uno_ext import reference

op = torch.ops.uno.sample_ray_queries
ARG_NAMES = ("origins", "points", "times", "pos_mask", "neg_mask", "n_pos", "n_neg", "delta",
             "seed", "mode")
P_MIN = 1e-3  # p-value below which a statistical test fails


def make_inputs(num_rays, n_pos, n_neg, *, gen, dtype=torch.float32, device="cpu",
                mode="balanced", delta=0.1, seed=0, lengths=(2.0, 80.0),
                time_range=(-0.6, 3.0)):
    """All arguments of the op, in schema order, for LiDAR-like rays.

    A sensor at 1.8 m height drives forward at 10 m/s; rays leave it at elevations in
    [-25, 15] deg with lengths uniform in ``lengths`` (m) and times uniform in ``time_range`` (s):
    past rays (t <= -0.1) are in neither mask, current rays (-0.1 < t <= 0) only in ``neg_mask``,
    future rays (t > 0) in both.
    """
    f64 = dict(generator=gen, dtype=torch.float64)
    times = time_range[0] + torch.rand(num_rays, **f64) * (time_range[1] - time_range[0])
    origins = torch.stack([10.0 * times, 0.5 * torch.sin(times),
                           1.8 + 0.01 * torch.randn(num_rays, **f64)], dim=1)
    azimuth = torch.rand(num_rays, **f64) * 2 * math.pi
    elevation = torch.deg2rad(torch.rand(num_rays, **f64) * 40.0 - 25.0)
    direction = torch.stack([torch.cos(elevation) * torch.cos(azimuth),
                             torch.cos(elevation) * torch.sin(azimuth), torch.sin(elevation)], 1)
    length = lengths[0] + torch.rand(num_rays, **f64) * (lengths[1] - lengths[0])
    points = origins + direction * length[:, None]
    as_dtype = dict(dtype=dtype, device=device)
    return dict(origins=origins.to(**as_dtype), points=points.to(**as_dtype),
                times=times.to(**as_dtype), pos_mask=(times > 0).to(device),
                neg_mask=(times > -0.1).to(device), n_pos=n_pos, n_neg=n_neg, delta=delta,
                seed=seed, mode=mode)


def segment_lengths(args, use_neg=True, use_pos=True):
    """Per-ray lengths (m, float64 numpy) of the R- and R+ segments rays may be drawn from."""
    s = args["origins"].double().cpu().numpy()
    p = args["points"].double().cpu().numpy()
    with np.errstate(invalid="ignore"):  # inf - inf in rays that are never eligible
        length = np.linalg.norm(p - s, axis=1)
    valid = np.isfinite(length) & (length > 0) & np.isfinite(args["times"].double().cpu().numpy())
    neg = np.where(valid & args["neg_mask"].cpu().numpy() & use_neg, length, 0.0)
    pos = np.where(valid & args["pos_mask"].cpu().numpy() & use_pos, args["delta"], 0.0)
    return neg, pos, length


def arc_coordinates(args, out, use_neg=True, use_pos=True):
    """Each query's position in [0, 1) along the concatenation of the rays' segments (ray by ray:
    its R- then its R+), divided by the total length: uniform when the queries are."""
    queries, labels, ray = (t.cpu() for t in out)
    neg, pos, _ = segment_lengths(args, use_neg, use_pos)
    start = np.concatenate([[0.0], np.cumsum(neg + pos)])
    q = queries[:, :3].double().numpy()
    ray, labels = ray.numpy(), labels.numpy()
    s = args["origins"].double().cpu().numpy()[ray]
    p = args["points"].double().cpu().numpy()[ray]
    along = np.where(labels, neg[ray] + np.linalg.norm(q - p, axis=1),
                     np.linalg.norm(q - s, axis=1))
    return (start[ray] + along) / start[-1]


def balanced_parts(args, out):
    """The positive and the negative rows of a balanced output, each with the arguments of
    :func:`arc_coordinates` for the segment set it is uniform on."""
    n = args["n_pos"]
    return (([t[:n] for t in out], dict(use_neg=False)),
            ([t[n:] for t in out], dict(use_pos=False)))


def check_on_segments(args, out):
    """Every query lies on its ray's segment: positives within delta behind the return, negatives
    strictly between origin and return; t is the ray's time."""
    queries, labels, ray = (t.cpu() for t in out)
    dtype = args["origins"].dtype
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    s = args["origins"].cpu().double()[ray]
    p = args["points"].cpu().double()[ray]
    q = queries[:, :3].double()
    d = p - s
    length = d.norm(dim=1)
    unit = d / length[:, None]
    v = ((q - s) * unit).sum(1) / length  # position along the ray in ray lengths
    off_line = ((q - s) - (v * length)[:, None] * unit).norm(dim=1)
    assert (off_line < tol * (1 + length)).all()
    behind = (v - 1) * length  # metres past the return
    pos, neg = labels, ~labels
    assert (behind[pos] >= -tol * length[pos]).all()
    assert (behind[pos] <= args["delta"] + tol * length[pos]).all()
    if dtype == torch.float64:
        assert ((v[neg] > 0) & (v[neg] < 1)).all()
    else:  # a float32 point may round onto the segment's end
        assert ((v[neg] > -tol) & (v[neg] < 1 + tol)).all()
    assert torch.equal(queries[:, 3], args["times"].cpu()[ray])


def draw_sets_respected(args, out):
    """Positives come from positive-eligible rays, negatives from negative-eligible ones."""
    _, labels, ray = (t.cpu() for t in out)
    neg, pos, _ = segment_lengths(args)
    ray, labels = ray.numpy(), labels.numpy()
    assert (pos[ray[labels]] > 0).all()
    assert (neg[ray[~labels]] > 0).all()


def assert_counts(args, out):
    queries, labels, ray = out
    n = args["n_pos"] + args["n_neg"]
    assert queries.shape == (n, 4) and labels.shape == (n,) and ray.shape == (n,)
    assert queries.dtype == args["points"].dtype and labels.dtype == torch.bool
    assert ray.dtype == torch.int64
    if args["mode"] == "balanced":
        assert labels[: args["n_pos"]].all() and not labels[args["n_pos"]:].any()


def assert_same(a, b):
    for x, y in zip(a, b):
        assert torch.equal(x, y)


# --- the op against the reference -------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
@pytest.mark.parametrize("num_rays,n", [(40, 3000), (500, 4000), (20000, 6000)])
def test_op_matches_reference_in_distribution(device, gen, dtype, mode, num_rays, n):
    lengths = (2.0, 80.0) if mode == "balanced" else (0.5, 4.0)  # unbalanced: see both labels
    args = make_inputs(num_rays, n, n, gen=gen, dtype=dtype, device=device, mode=mode, seed=11,
                       delta=0.1 if mode == "balanced" else 0.5, lengths=lengths)
    ours = uno_ext.sample_ray_queries(**args)
    ref = reference.sample_ray_queries(**args)
    for out in (ours, ref):
        assert_counts(args, out)
        check_on_segments(args, out)
        draw_sets_respected(args, out)
    if mode == "balanced":
        pairs = zip(balanced_parts(args, ours), balanced_parts(args, ref))
        for (rows, use), (ref_rows, _) in pairs:
            x, y = arc_coordinates(args, rows, **use), arc_coordinates(args, ref_rows, **use)
            assert stats.ks_2samp(x, y).pvalue > P_MIN
    else:
        x, y = arc_coordinates(args, ours), arc_coordinates(args, ref)
        assert stats.ks_2samp(x, y).pvalue > P_MIN
        table = [[ours[1].sum().item(), (~ours[1]).sum().item()],
                 [ref[1].sum().item(), (~ref[1]).sum().item()]]
        assert stats.fisher_exact(table).pvalue > P_MIN


# --- statistics of the pseudo-labels ------------------------------------------------------------

@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
def test_positions_uniform_on_union_of_segments(device, gen, mode):
    n = 20000
    args = make_inputs(300, n, n, gen=gen, device=device, mode=mode, delta=1.0, seed=5,
                       dtype=torch.float64)
    out = uno_ext.sample_ray_queries(**args)
    parts = balanced_parts(args, out) if mode == "balanced" else [(out, {})]
    for rows, use in parts:
        assert stats.kstest(arc_coordinates(args, rows, **use), "uniform").pvalue > P_MIN


def test_uniformity_test_rejects_a_biased_sampler(gen):
    # The KS check above has power: choosing rays uniformly instead of by length fails it.
    n = 20000
    args = make_inputs(300, 0, n, gen=gen, seed=5)
    neg, _, _ = segment_lengths(args, use_pos=False)
    eligible = np.flatnonzero(neg > 0)
    ray = torch.from_numpy(eligible[torch.randint(len(eligible), (n,), generator=gen).numpy()])
    u = torch.rand(n, 1, generator=gen, dtype=torch.float64)
    s, p = args["origins"].double()[ray], args["points"].double()[ray]
    biased = (torch.cat([s + u * (p - s), args["times"].double()[ray, None]], 1),
              torch.zeros(n, dtype=torch.bool), ray)
    assert stats.kstest(arc_coordinates(args, biased, use_pos=False), "uniform").pvalue < P_MIN


def test_unbalanced_positive_fraction_is_the_length_fraction(device, gen):
    n = 20000
    args = make_inputs(400, n // 2, n // 2, gen=gen, device=device, mode="unbalanced", delta=2.0,
                       lengths=(2.0, 10.0), seed=3)
    _, labels, _ = uno_ext.sample_ray_queries(**args)
    neg, pos, _ = segment_lengths(args)
    expected = pos.sum() / (neg.sum() + pos.sum())
    assert 0.05 < expected < 0.5
    assert stats.binomtest(int(labels.sum()), n, expected).pvalue > P_MIN


def test_balanced_has_exact_counts_and_unbalanced_follows_lengths(device, gen):
    # Paper §3.1: balanced gives N+ = n_pos however short R+ is; unbalanced gives about
    # N * |R+| / (|R-| + |R+|), far fewer with delta = 0.1 m.
    args = make_inputs(1000, 5000, 7000, gen=gen, device=device)
    _, labels, _ = uno_ext.sample_ray_queries(**args)
    assert labels.sum().item() == 5000
    _, labels, _ = uno_ext.sample_ray_queries(**{**args, "mode": "unbalanced"})
    assert labels.sum().item() < 0.05 * 12000


def test_eligibility_masks_and_invalid_rays(device, gen):
    args = make_inputs(400, 3000, 3000, gen=gen, device=device)
    o, p, t = args["origins"], args["points"], args["times"]
    o[0, 1] = float("nan")
    p[1, 2] = float("inf")
    t[2] = float("inf")
    p[3] = o[3]  # zero length
    o[4, 0], p[4, 0] = float("inf"), float("inf")
    for m in (args["pos_mask"], args["neg_mask"]):
        m[:5] = True
    for mode in ("balanced", "unbalanced"):
        out = uno_ext.sample_ray_queries(**{**args, "mode": mode})
        ray = out[2].cpu()
        assert not (ray < 5).any()
        draw_sets_respected(args, out)
        assert torch.isfinite(out[0]).all()


def test_single_eligible_ray_gets_every_sample(device, gen):
    args = make_inputs(50, 100, 100, gen=gen, device=device)
    args["pos_mask"][:] = False
    args["neg_mask"][:] = False
    args["pos_mask"][17] = True
    args["neg_mask"][17] = True
    out = uno_ext.sample_ray_queries(**args)
    assert (out[2] == 17).all()
    check_on_segments(args, out)


# --- the counter-based RNG ----------------------------------------------------------------------

def philox4x32_10(counter, key):
    """Philox4x32-10 in Python, for checking the op's stream (Salmon et al. 2011)."""
    c0, c1, c2, c3 = counter
    k0, k1 = key
    for _ in range(10):
        p0, p1 = 0xD2511F53 * c0, 0xCD9E8D57 * c2
        c0, c1, c2, c3 = ((p1 >> 32) ^ c1 ^ k0, p1 & 0xFFFFFFFF, (p0 >> 32) ^ c3 ^ k1,
                          p0 & 0xFFFFFFFF)
        k0, k1 = (k0 + 0x9E3779B9) & 0xFFFFFFFF, (k1 + 0xBB67AE85) & 0xFFFFFFFF
    return c0, c1, c2, c3


def test_python_philox_matches_random123_known_answers():
    # Known-answer vectors of Random123 (tests/kat_vectors, philox4x32 10).
    m = 0xFFFFFFFF
    assert philox4x32_10((0, 0, 0, 0), (0, 0)) == (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)
    assert philox4x32_10((m, m, m, m), (m, m)) == (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)
    assert philox4x32_10((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
                         (0xA4093822, 0x299F31D0)) == (0xD16CFE09, 0x94FDCCEB, 0x5001E420,
                                                       0x24126EA1)


def expected_uniforms(seed, stream, rows):
    """(u_ray, u_label, u_along) of each row of a stream, as csrc/sample_ray_queries.h says."""
    key = (seed & 0xFFFFFFFF, (seed >> 32) & 0xFFFFFFFF)
    out = []
    for j in range(rows):
        x = philox4x32_10((j & 0xFFFFFFFF, j >> 32, stream, 0), key)
        out.append((((x[0] << 32 | x[1]) >> 11) * 2.0**-53, x[2] * 2.0**-32,
                    (x[3] + 0.5) * 2.0**-32))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 0x123456789ABCDEF0, -5])
def test_rows_follow_the_philox_stream(device, gen, seed):
    # Two eligible rays, float64: the ray, label and position of every row follow from the
    # documented Philox counters alone.
    args = make_inputs(6, 40, 40, gen=gen, device=device, dtype=torch.float64, seed=seed,
                       delta=0.3)
    for m in (args["pos_mask"], args["neg_mask"]):
        m[:] = False
        m[[1, 4]] = True
    _, _, length = segment_lengths(args)
    l1, l4 = length[1], length[4]
    for mode, streams in (("balanced", (0, 1)), ("unbalanced", (2,))):
        q, labels, ray = (t.cpu() for t in uno_ext.sample_ray_queries(**{**args, "mode": mode}))
        s, p = args["origins"].cpu()[ray], args["points"].cpu()[ray]
        u = np.concatenate([expected_uniforms(seed, st, 80 // len(streams)) for st in streams])
        if mode == "balanced":
            ray_pos = np.where(u[:40, 0] * 2 < 1, 1, 4)
            ray_neg = np.where(u[40:, 0] * (l1 + l4) < l1, 1, 4)
            expected_ray = np.concatenate([ray_pos, ray_neg])
            expected_label = np.arange(80) < 40
        else:
            w1, w4 = l1 + 0.3, l4 + 0.3
            expected_ray = np.where(u[:, 0] * (w1 + w4) < w1, 1, 4)
            expected_label = u[:, 1] * (length[expected_ray] + 0.3) >= length[expected_ray]
        assert np.array_equal(ray.numpy(), expected_ray)
        assert np.array_equal(labels.numpy(), expected_label)
        along = torch.where(labels, (q[:, :3] - p).norm(dim=1) / 0.3,
                            (q[:, :3] - s).norm(dim=1) / torch.from_numpy(length[ray.numpy()]))
        np.testing.assert_allclose(along.numpy(), u[:, 2], rtol=0, atol=1e-9)


def test_same_seed_same_output_other_seed_other_output(device, gen):
    args = make_inputs(3000, 5000, 5000, gen=gen, device=device, seed=42)
    for mode in ("balanced", "unbalanced"):
        a = uno_ext.sample_ray_queries(**{**args, "mode": mode})
        assert_same(a, uno_ext.sample_ray_queries(**{**args, "mode": mode}))
        b = uno_ext.sample_ray_queries(**{**args, "mode": mode, "seed": 43})
        assert (a[2] != b[2]).float().mean() > 0.9


def test_positives_do_not_depend_on_n_neg(device, gen):
    # Each kind of row has its own sub-stream, indexed by the row within it.
    args = make_inputs(300, 500, 200, gen=gen, device=device)
    a = uno_ext.sample_ray_queries(**args)
    b = uno_ext.sample_ray_queries(**{**args, "n_neg": 900})
    assert_same([t[:500] for t in a], [t[:500] for t in b])
    assert_same([t[500:] for t in a], [t[500:700] for t in b])


def test_threads_1_and_2_give_identical_output(gen):
    args = make_inputs(20000, 30000, 30000, gen=gen)
    threads = torch.get_num_threads()
    try:
        for mode in ("balanced", "unbalanced"):
            torch.set_num_threads(1)
            one = op(**{**args, "mode": mode})
            torch.set_num_threads(2)
            two = op(**{**args, "mode": mode})
            assert_same(one, two)
    finally:
        torch.set_num_threads(threads)


@cuda_only
@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
@pytest.mark.parametrize("num_rays,n", [(5000, 10000), (50000, 100000)], ids=["small", "large"])
def test_cuda_agrees_with_cpu(gen, mode, num_rays, n):
    args = make_inputs(num_rays, n, n, gen=gen, mode=mode)
    cpu = uno_ext.sample_ray_queries(**args)
    cuda_args = {k: v.cuda() if torch.is_tensor(v) else v for k, v in args.items()}
    gpu = [t.cpu() for t in uno_ext.sample_ray_queries(**cuda_args)]
    same = cpu[2] == gpu[2]
    assert same.float().mean() > 0.999
    assert torch.equal(cpu[1][same], gpu[1][same])
    torch.testing.assert_close(cpu[0][same], gpu[0][same], rtol=1e-6, atol=1e-5)


# --- edge cases ---------------------------------------------------------------------------------

def test_no_rays_and_no_queries(device, gen):
    for num_rays, n_pos, n_neg in ((0, 0, 0), (10, 0, 0)):
        args = make_inputs(num_rays, n_pos, n_neg, gen=gen, device=device)
        for mode in ("balanced", "unbalanced"):
            out = uno_ext.sample_ray_queries(**{**args, "mode": mode})
            assert_counts(args, out)
            assert out[0].shape == (0, 4)


def test_one_empty_set_is_fine_when_its_count_is_zero(device, gen):
    args = make_inputs(100, 0, 300, gen=gen, device=device)
    args["pos_mask"][:] = False
    out = uno_ext.sample_ray_queries(**args)
    assert_counts(args, out)
    args = make_inputs(100, 300, 0, gen=gen, device=device)
    args["neg_mask"][:] = False
    out = uno_ext.sample_ray_queries(**args)
    assert_counts(args, out)
    # Unbalanced draws all rows from the union: positives only when no ray is negative-eligible.
    out = uno_ext.sample_ray_queries(**{**args, "mode": "unbalanced"})
    assert out[1].all()


# --- counts and lengths at the edges of int64 and float64 ----------------------------------------

@pytest.mark.parametrize("n_pos, n_neg", [(2**62, 2**62), (2**63 - 1, 1), (1, 2**63 - 1)])
def test_counts_whose_sum_overflows_int64_name_them(device, gen, n_pos, n_neg):
    args = make_inputs(20, 0, 0, gen=gen, device=device)
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises((RuntimeError, ValueError), match="'n_pos'.*'n_neg'"):
            fn(**{**args, "n_pos": n_pos, "n_neg": n_neg})


@pytest.mark.parametrize("scale", [1e-300, 1e-310, 1e200, 1e300])
@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
def test_rays_whose_squared_length_leaves_float64_are_sampled(device, gen, scale, mode):
    # |p - s|^2 underflows to zero (1e-300, subnormal 1e-310) or overflows (1e200, 1e300), yet the
    # length is finite and positive: the only eligible ray gets every sample, on its segments.
    args = make_inputs(3, 20, 20, gen=gen, device=device, dtype=torch.float64, mode=mode)
    direction = torch.tensor([0.6, -0.8, 0.0], dtype=torch.float64)
    args["origins"] = torch.zeros(3, 3, dtype=torch.float64, device=device)
    args["origins"][1] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64) * scale
    args["points"] = args["origins"] + (direction * 2 * scale).to(device)
    args["points"][[0, 2]] = args["origins"][[0, 2]]  # zero length: never drawn
    args["times"] = torch.ones(3, dtype=torch.float64, device=device)
    args["pos_mask"][:] = True
    args["neg_mask"][:] = True
    q, labels, ray = (t.cpu() for t in uno_ext.sample_ray_queries(**args))
    assert (ray == 1).all() and torch.isfinite(q).all()
    s, p = args["origins"][1].cpu(), args["points"][1].cpu()
    # Position along the ray in ray lengths, from the x axis alone (0.6 of the length).
    along = (q[:, 0] - s[0]) / (p[0] - s[0])
    neg, pos = ~labels, labels
    assert ((along[neg] > -1e-9) & (along[neg] < 1 + 1e-9)).all()
    behind = (q[pos, :3] - p).norm(dim=1) if scale < 1 else (along[pos] - 1) * 2 * scale
    assert ((behind >= 0) & (behind <= args["delta"] * (1 + 1e-12))).all()
    if mode == "balanced":
        assert pos.sum() == 20
    if scale < 1:  # the buffer, 0.1 m, dwarfs the ray: positives lie off the return
        assert (behind > 0).any()


def test_total_length_overflowing_float64_names_points(device, gen):
    args = make_inputs(4, 10, 10, gen=gen, device=device, dtype=torch.float64)
    args["origins"] = torch.zeros(4, 3, dtype=torch.float64, device=device)
    args["points"] = torch.full((4, 3), 1e308, dtype=torch.float64, device=device)
    args["points"][:, 1:] = 0.0
    args["pos_mask"][:] = True
    args["neg_mask"][:] = True
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises(RuntimeError, match="'points'"):
            fn(**args)


def test_delta_beyond_the_points_dtype_names_delta(device, gen):
    args = make_inputs(20, 10, 10, gen=gen, device=device)  # float32
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises((RuntimeError, ValueError), match="'delta'"):
            fn(**{**args, "delta": 1e39})


def test_rays_whose_buffer_leaves_the_dtype_are_not_positives(device, gen):
    # Ray 0 returns at x = 1.5e308: its buffer of 1e308 m would end past float64's range (1.8e308),
    # so every positive comes from ray 1, and no query is inf.
    args = make_inputs(2, 30, 30, gen=gen, device=device, dtype=torch.float64, delta=1e308)
    args["origins"] = torch.zeros(2, 3, dtype=torch.float64, device=device)
    args["points"] = torch.tensor([[1.5e308, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64,
                                  device=device)
    args["times"] = torch.ones(2, dtype=torch.float64, device=device)
    args["pos_mask"][:] = True
    args["neg_mask"][:] = True
    q, labels, ray = uno_ext.sample_ray_queries(**args)
    assert torch.isfinite(q).all()
    assert (ray[labels] == 1).all() and labels.sum() == 30
    assert (ray[~labels] == 0).float().mean() > 0.9  # negatives follow length: ray 0's is 1.5e308


@pytest.mark.parametrize("name, value", [("delta", "0.1"), ("delta", None), ("seed", 1.5),
                                         ("seed", "0"), ("seed", None), ("n_pos", 2.5),
                                         ("n_neg", "3"), ("n_pos", None), ("mode", 1)])
def test_scalar_of_the_wrong_type_names_it(device, gen, name, value):
    args = make_inputs(20, 10, 10, gen=gen, device=device)
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises((RuntimeError, ValueError, TypeError), match=f"'{name}'"):
            fn(**{**args, name: value})


# --- bad input: one case each; op and wrapper both name the argument ----------------------------

def _set(key, value):
    return lambda a: {**a, key: value(a) if callable(value) else value}


def _masks_false(a):
    return {**a, "pos_mask": torch.zeros_like(a["pos_mask"]),
            "neg_mask": torch.zeros_like(a["neg_mask"])}


BAD_INPUTS = {
    "origins int dtype": (_set("origins", lambda a: a["origins"].int()), "origins"),
    "origins float16": (_set("origins", lambda a: a["origins"].half()), "origins"),
    "points other dtype": (_set("points", lambda a: a["points"].double()), "points"),
    "times other dtype": (_set("times", lambda a: a["times"].double()), "times"),
    "pos_mask not bool": (_set("pos_mask", lambda a: a["pos_mask"].to(torch.uint8)), "pos_mask"),
    "neg_mask not bool": (_set("neg_mask", lambda a: a["neg_mask"].float()), "neg_mask"),
    "origins [R, 2]": (_set("origins", lambda a: a["origins"][:, :2].contiguous()), "origins"),
    "origins 1-d": (_set("origins", lambda a: a["origins"].flatten()), "origins"),
    "points [R + 1, 3]": (_set("points", lambda a: torch.cat([a["points"], a["points"][:1]])),
                          "points"),
    "times [R, 1]": (_set("times", lambda a: a["times"][:, None]), "times"),
    "pos_mask [R - 1]": (_set("pos_mask", lambda a: a["pos_mask"][1:].contiguous()), "pos_mask"),
    "neg_mask [R + 1]": (_set("neg_mask", lambda a: torch.cat([a["neg_mask"], a["neg_mask"][:1]])),
                         "neg_mask"),
    "delta nan": (_set("delta", float("nan")), "delta"),
    "delta inf": (_set("delta", float("inf")), "delta"),
    "delta zero": (_set("delta", 0.0), "delta"),
    "delta negative": (_set("delta", -0.1), "delta"),
    "n_pos negative": (_set("n_pos", -1), "n_pos"),
    "n_neg negative": (_set("n_neg", -3), "n_neg"),
    "mode unknown": (_set("mode", "fair"), "mode"),
    "no positive-eligible ray": (_set("pos_mask", lambda a: torch.zeros_like(a["pos_mask"])),
                                 "pos_mask"),
    "no negative-eligible ray": (_set("neg_mask", lambda a: torch.zeros_like(a["neg_mask"])),
                                 "neg_mask"),
    "unbalanced, no eligible ray": (lambda a: {**_masks_false(a), "mode": "unbalanced"},
                                    "pos_mask"),
    "every ray non-finite": (_set("origins", lambda a: torch.full_like(a["origins"], math.nan)),
                             "pos_mask"),
    "no rays at all": (lambda a: {**a, **{k: a[k][:0] for k in ARG_NAMES[:5]}}, "pos_mask"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_names_the_argument(device, gen, case):
    mutate, name = BAD_INPUTS[case]
    args = mutate(make_inputs(20, 10, 10, gen=gen, device=device))
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises((RuntimeError, ValueError, TypeError), match=f"'{name}'"):
            fn(**args)


@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
@pytest.mark.parametrize("name", ARG_NAMES[:5])
def test_a_strided_input_gives_the_contiguous_queries(device, gen, mode, name):
    # The kernels read a contiguous copy, so every layout gives the same bits.
    args = make_inputs(64, 30, 50, gen=gen, device=device, mode=mode)
    expected = op(**args)
    views = strided_views(args[name])
    assert views
    for view in views.values():
        assert_same(op(**{**args, name: view}), expected)
        assert_same(uno_ext.sample_ray_queries(**{**args, name: view}), expected)


@cuda_only
@pytest.mark.parametrize("name", ["points", "times", "pos_mask", "neg_mask"])
def test_tensor_on_another_device_names_it(gen, name):
    args = make_inputs(20, 10, 10, gen=gen, device="cuda")
    args[name] = args[name].cpu()
    for fn in (op, uno_ext.sample_ray_queries):
        with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
            fn(**args)


# --- registration: opcheck, compile ---------------------------------------------------------------

@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
def test_opcheck(device, gen, mode):
    args = make_inputs(64, 30, 50, gen=gen, device=device, mode=mode, dtype=torch.float64)
    torch.library.opcheck(op.default, tuple(args.values()))


def test_compiled_wrapper_gives_the_eager_result(device, gen):
    args = make_inputs(64, 30, 50, gen=gen, device=device)

    def queries_and_labels(origins, points, times, pos_mask, neg_mask):
        q, labels, ray = uno_ext.sample_ray_queries(origins, points, times, pos_mask, neg_mask,
                                                    30, 50, delta=0.1, seed=9)
        return q * 2.0, labels, ray

    rays = [args[k] for k in ARG_NAMES[:5]]
    compiled = torch.compile(queries_and_labels, fullgraph=True)
    assert_same(compiled(*rays), queries_and_labels(*rays))


# --- more than 2**31 elements -------------------------------------------------------------------

def test_more_than_2_31_elements(device, gen):
    # origins and points have 3 R > 2**31 elements. Only the masks are filled; the geometry of
    # unselected rays is never read, so torch.empty leaves it unallocated on the CPU.
    num_rays = 2**31 // 3 + 1
    active = torch.tensor([5, num_rays // 2, num_rays - 2, num_rays - 1])
    small = make_inputs(len(active), 500, 500, gen=gen, device=device, seed=21)
    big = dict(small)
    for k in ("origins", "points"):
        big[k] = torch.empty(num_rays, 3, dtype=small[k].dtype, device=device)
    big["times"] = torch.empty(num_rays, dtype=small["times"].dtype, device=device)
    for k in ("pos_mask", "neg_mask"):
        big[k] = torch.zeros(num_rays, dtype=torch.bool, device=device)
    for k in ("origins", "points", "times", "pos_mask", "neg_mask"):
        big[k][active.to(device)] = small[k]
    for mode in ("balanced", "unbalanced"):
        q, labels, ray = uno_ext.sample_ray_queries(**{**big, "mode": mode})
        want = uno_ext.sample_ray_queries(**{**small, "mode": mode})
        assert torch.equal(ray.cpu(), active[want[2].cpu()])
        assert_same((q, labels), want[:2])
        # The touched region against the reference: the same rays, in distribution.
        ref = reference.sample_ray_queries(**{**small, "mode": mode})
        ours_counts = torch.bincount(want[2].cpu(), minlength=4)
        ref_counts = torch.bincount(ref[2].cpu(), minlength=4)
        keep = (ours_counts + ref_counts) > 0
        table = torch.stack([ours_counts[keep], ref_counts[keep]]).numpy()
        assert stats.chi2_contingency(table).pvalue > P_MIN
    del big
