"""Synthetic world: determinism, LiDAR returns against the exact oracle, the oracle against brute
force, the analytic ray tests against ray marching, and how busy the scenes are."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from uno.data import SyntheticConfig, SyntheticDataset, SyntheticWorld, pseudo_labels
from uno.data.stats import scene_statistics
from uno.data.synthetic.agents import EGO_SIZE, MOVING_SPEED, footprints_overlap
from uno.data.synthetic.cache import world_key
from uno.data.synthetic.config import LidarConfig
from uno.data.synthetic.lidar import GROUND
from uno.data.synthetic.primitives import (BOX, CYLINDER, SPHEROID, inside, planar_hits, posed,
                                           prism_beam_hits, spheroid_beam_hits)

CLEAN = SyntheticConfig(lidar=replace(LidarConfig(), range_noise_m=0.0, dropout=0.0))


@pytest.fixture(scope="module")
def world():
    return SyntheticWorld(3, CLEAN)


def world_rays(world, k):
    sweep, label = world.sweep(k)
    log = world.log()
    R, t = log.poses.interpolate(np.array([sweep.timestamp_ns]))
    p = sweep.points.astype(np.float64) @ R[0].T + t[0]
    emit = sweep.timestamp_ns + np.round(sweep.offset_s.astype(np.float64) * 1e9).astype(np.int64)
    Re, te = log.poses.interpolate(emit)
    o = np.einsum("nij,nj->ni", Re, log.sensor_origins()[sweep.sensor]) + te
    return sweep, label, o, p, sweep.offset_s + k * world.rig.period


def test_same_seed_same_world_other_seed_other_world():
    cfg = SyntheticConfig.preset("small")
    a, b, c = SyntheticWorld(5, cfg).sweep(7)[0], SyntheticWorld(5, cfg).sweep(7)[0], SyntheticWorld(6, cfg).sweep(7)[0]
    np.testing.assert_array_equal(a.points, b.points)
    assert len(a) != len(c) or not np.array_equal(a.points, c.points)


def test_returns_lie_on_the_oracle_surfaces(world):
    sweep, label, o, p, t = world_rays(world, 40)
    assert 90_000 < len(sweep) < 130_000
    assert set(np.unique(sweep.sensor)) == {0, 1}
    assert 0 <= sweep.offset_s.min() and sweep.offset_s.max() < world.rig.period
    u = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    inward = world.occupancy(p + 0.01 * u, t)
    outward = world.occupancy(p - 0.01 * u, t)
    assert inward.mean() > 0.995 and inward[label >= 0].mean() > 0.99
    assert (~outward).mean() > 0.999
    along = o + np.random.default_rng(0).random((len(p), 1)) * 0.99 * (p - o)
    assert (~world.occupancy(along, t)).mean() > 0.999
    # Returns on moving agents are inside their moving boxes, at their own emission time.
    on_moving = (label >= 0) & (world.agents.speed(np.maximum(label, 0), t) > MOVING_SPEED)
    assert on_moving.mean() > 0.05
    assert world.moving(p[on_moving] + 0.01 * u[on_moving], t[on_moving]).mean() > 0.99
    assert not world.moving(p[label == -2] + 0.01 * u[label == -2], t[label == -2]).any()


def test_oracle_matches_brute_force(world, gen):
    rng = np.random.default_rng(gen.initial_seed())
    n_agents = len(world.agent_class)
    a = rng.integers(0, n_agents, 1500)
    t = rng.uniform(0, world.config.world.duration_s, 3000)
    ax, ay, _ = world.agents.pose(a, t[:1500])
    ex, ey, _ = world.ego.pose(np.zeros(1500, np.int64), t[1500:])
    xy = np.concatenate([np.stack([ax, ay], 1) + rng.normal(scale=1.5, size=(1500, 2)),
                         np.stack([ex, ey], 1) + rng.uniform(-60, 60, (1500, 2))])
    xyz = np.column_stack([xy, rng.uniform(-0.3, 6.0, 3000)])
    got = world.occupancy(xyz, t)
    s = world.solids
    want = xyz[:, 2] <= 0
    for i in range(len(s)):
        cx, cy, cz, yaw = posed(s, np.full(3000, i), t, world.agents)
        want |= inside(np.full(3000, s.kind[i]), cx, cy, cz, yaw, np.repeat(s.half[i:i + 1], 3000, 0),
                       xyz[:, 0], xyz[:, 1], xyz[:, 2])
    np.testing.assert_array_equal(got, want)
    assert 0.05 < want.mean() < 0.95


@pytest.mark.parametrize("kind", [BOX, CYLINDER, SPHEROID])
def test_analytic_hits_match_ray_marching(kind, gen):
    rng = np.random.default_rng(gen.initial_seed())
    n = 150
    half = np.column_stack([rng.uniform(0.3, 3, n), rng.uniform(0.3, 3, n), rng.uniform(0.3, 3, n)])
    if kind != BOX:
        half[:, 1] = half[:, 0]
    cx, cy, cz, yaw = rng.uniform(5, 15, n), rng.uniform(-3, 3, n), half[:, 2] + rng.uniform(0, 2, n), rng.uniform(-3, 3, n)
    az = np.arctan2(cy, cx) + rng.normal(scale=0.2, size=n)
    ux, uy = np.cos(az), np.sin(az)
    tau = rng.uniform(-0.3, 0.3, n)
    zs = 1.6
    kinds = np.full(n, kind)
    d_in, d_out, b, chord = planar_hits(kinds, cx, cy, yaw, half, np.zeros(n), np.zeros(n), ux, uy)
    if kind == SPHEROID:
        ok = d_out >= d_in
        d = np.full(n, np.inf)
        kappa = half[ok, 2] * chord[ok] / half[ok, 0]
        d[ok] = spheroid_beam_hits(b[ok], chord[ok], kappa, cz[ok], zs, tau[ok])
    else:
        d = prism_beam_hits(d_in, d_out, cz - half[:, 2], cz + half[:, 2], zs, tau)
    step = np.linspace(0, 25, 12501)[None]  # 2 mm ray marching
    x, y, z = ux[:, None] * step, uy[:, None] * step, zs + tau[:, None] * step
    rep = lambda v: np.repeat(v[:, None], step.shape[1], 1).ravel()  # noqa: E731
    occ = inside(rep(kinds), rep(cx), rep(cy), rep(cz), rep(yaw), np.repeat(half, step.shape[1], 0),
                 x.ravel(), y.ravel(), z.ravel()).reshape(n, -1)
    marched = np.where(occ.any(1), step[0][np.argmax(occ, 1)], np.inf)
    hit = np.isfinite(marched)
    assert 0.2 < hit.mean() < 0.95
    assert (np.isfinite(d) != hit).sum() <= 1  # a grazing ray may slip between 2 mm steps
    both = hit & np.isfinite(d)
    np.testing.assert_allclose(d[both], marched[both], atol=2.5e-3)


def test_footprints_overlap_matches_point_sampling(gen):
    rng = np.random.default_rng(gen.initial_seed())
    n = 300
    a = (np.zeros(n), np.zeros(n), rng.uniform(-3, 3, n), rng.uniform(0.5, 6, n), rng.uniform(0.5, 3, n))
    b = (rng.uniform(-5, 5, n), rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(0.5, 6, n),
         rng.uniform(0.5, 3, n))
    margin = 0.3
    got = footprints_overlap(a, b, margin)
    # Brute force: a dense grid over rectangle a, tested inside b grown by the margin.
    u = np.linspace(-0.5, 0.5, 161)
    gu, gv = (g.ravel() for g in np.meshgrid(u, u))
    want = np.zeros(n, bool)
    for i in range(n):
        ca, sa = np.cos(a[2][i]), np.sin(a[2][i])
        px, py = ca * gu * a[3][i] - sa * gv * a[4][i], sa * gu * a[3][i] + ca * gv * a[4][i]
        cb, sb = np.cos(b[2][i]), np.sin(b[2][i])
        dx, dy = px - b[0][i], py - b[1][i]
        want[i] = ((np.abs(cb * dx + sb * dy) <= b[3][i] / 2 + margin)
                   & (np.abs(-sb * dx + cb * dy) <= b[4][i] / 2 + margin)).any()
    assert 0.2 < want.mean() < 0.8
    assert (got != want).sum() <= 2  # a grid can miss a corner grazing the other rectangle


# Logs where a lane changer or a crossing pedestrian once went through the ego, its sensors inside
# them: sweeps of a few thousand points without ground (10000: the demo's held-out window 29), or
# none at all (8).
@pytest.mark.parametrize("seed", [8, 11, 10000])
def test_no_agent_drives_through_the_ego(seed):
    world = SyntheticWorld(seed, SyntheticConfig.preset("small"))
    # The oracle is free everywhere inside the ego car, at every trajectory sample.
    t = np.arange(0.0, world.config.world.duration_s, world.agents.dt)
    ex, ey, eyaw = world.ego.pose(np.zeros(len(t), np.int64), t)
    u = np.linspace(-0.5, 0.5, 9)
    gx, gy, gz = (g.ravel() for g in np.meshgrid(u * EGO_SIZE[0], u * EGO_SIZE[1], [0.3, 0.9, 1.5]))
    c, s = np.cos(eyaw)[:, None], np.sin(eyaw)[:, None]
    xyz = np.stack([ex[:, None] + c * gx - s * gy, ey[:, None] + s * gx + c * gy,
                    np.broadcast_to(gz, (len(t), len(gz)))], -1).reshape(-1, 3)
    assert not world.occupancy(xyz, np.repeat(t, len(gx))).any()
    # So the LiDAR, never inside a solid, sees the ground in every sweep.
    sweeps = [world.sweep(k) for k in range(world.n_sweeps)]
    counts = np.array([len(sweep) for sweep, _ in sweeps])
    assert counts.min() > 0.8 * np.median(counts)
    assert min((label == GROUND).mean() for _, label in sweeps) > 0.1


def test_cached_sweeps_equal_fresh_renders():
    cfg = SyntheticConfig.preset("small")
    assert cfg.cache_sweeps
    cached = SyntheticWorld(5, cfg)
    first = cached.sweep(7)
    assert cached.sweep(7) is first
    fresh = SyntheticWorld(5, replace(cfg, cache_sweeps=False))
    again = fresh.sweep(7)
    assert fresh.sweep(7) is not again
    np.testing.assert_array_equal(first[0].points, again[0].points)
    np.testing.assert_array_equal(first[1], again[1])


def test_scenes_are_busy():
    stats = [scene_statistics(seed, SyntheticConfig(), every_s=5.0) for seed in (11, 12, 13)]
    assert np.mean([s["moving_agents_50m"] for s in stats]) >= 20
    assert np.mean([s["moving_classes_50m"] for s in stats]) >= 4
    assert np.mean([s["moving_return_fraction_50m"] for s in stats]) >= 0.05
    assert 95_000 < np.mean([s["points"] for s in stats]) < 125_000


def test_dataset_oracle_in_the_window_frame():
    ds = SyntheticDataset(SyntheticConfig.preset("small"))
    i = len(ds) // 2
    s = ds[i]
    q, lab = pseudo_labels(s, 3000, 3000, seed=1)
    occ = ds.occupancy(i, q[0])
    assert occ.dtype == torch.bool and occ.shape == (6000,)
    assert (~occ[~lab[0]]).float().mean() > 0.99  # negatives: free space before returns
    assert occ[lab[0]].float().mean() > 0.75  # positives: within 0.1 m behind (noisy) returns
    # The oracle answers in the window's frame: returns of the current sweep pushed inward are occupied.
    cur = s["rays_sweep"] == 0
    o, p, t = s["rays_origin"][cur], s["rays_point"][cur], s["rays_time"][cur]
    u = (p - o) / (p - o).norm(dim=1, keepdim=True)
    assert ds.occupancy(i, torch.cat([p + 0.05 * u, t[:, None]], 1)).float().mean() > 0.9
    assert ds.moving_mask(i, torch.cat([p + 0.05 * u, t[:, None]], 1)).float().mean() > 0.03
    with pytest.raises(ValueError, match="'queries' must be"):
        ds.occupancy(i, q[0, :, :3])
    with pytest.raises(ValueError, match="must be finite"):
        ds.occupancy(i, torch.full((2, 4), float("nan")))


def _windows_equal(a, b, origin_atol=0.0):
    assert a.keys() == b.keys()
    for key in a:
        if key == "meta":
            assert a[key] == b[key]
        elif key == "rays_origin":  # stored in float32 in the sweep's frame
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=origin_atol)
        else:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_disk_cache_renders_once_and_reads_back_the_same_windows(tmp_path):
    small = SyntheticConfig.preset("small")
    base = replace(small, logs=1, cache_sweeps=False, world=replace(small.world, duration_s=3.0))  # 14 windows
    fresh = SyntheticDataset(base)[3]
    first = SyntheticDataset(replace(base, cache_dir=str(tmp_path)))
    filled = first[3]
    files = sorted(tmp_path.glob("*/sweep_*.npz"))
    assert len(files) > 0 and not list(tmp_path.glob("*/.sweep_*"))  # whole files only
    # A second dataset (another run or worker) reads the files instead of rendering.
    reader = SyntheticDataset(replace(base, cache_dir=str(tmp_path)))
    import uno.data.synthetic.world as world_module
    original = world_module.render_sweep
    world_module.render_sweep = lambda *a, **k: pytest.fail("a cached sweep was rendered again")
    try:
        read = reader[3]
    finally:
        world_module.render_sweep = original
    _windows_equal(filled, read)
    _windows_equal(fresh, read, origin_atol=1e-5)  # origins round to float32 in the sweep frame


def test_disk_cache_is_keyed_by_world_and_rewrites_unreadable_files(tmp_path):
    small = SyntheticConfig.preset("small")
    base = replace(small, logs=1, world=replace(small.world, duration_s=3.0))  # a few windows are enough
    SyntheticDataset(replace(base, cache_dir=str(tmp_path)))[0]
    other = replace(base, cache_dir=str(tmp_path), world=replace(base.world, parked_probability=0.9))
    SyntheticDataset(other)[0]
    assert len([p for p in tmp_path.iterdir() if p.is_dir()]) == 2  # another world, another folder
    victim = sorted((tmp_path / world_key(base.seed, base.world, base.lidar)).glob("sweep_*.npz"))[0]
    victim.write_bytes(b"not a zip file")
    world = SyntheticWorld(base.seed, replace(base, cache_dir=str(tmp_path), cache_sweeps=False))
    k = int(victim.stem.split("_")[1])
    sweep, labels = world.sweep(k)
    expected, expected_labels = SyntheticWorld(base.seed, replace(base, cache_sweeps=False)).sweep(k)
    np.testing.assert_array_equal(sweep.points, expected.points)
    np.testing.assert_array_equal(labels, expected_labels)
    with np.load(victim) as f:  # rendered again and written back whole
        np.testing.assert_array_equal(f["points"], expected.points)
