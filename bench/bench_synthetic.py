"""Synthetic world benchmark: a 6-second window (10 Hz, ~100k points per sweep) in < 2 s on one core.

Checks first (returns on the oracle's surfaces), then times on one core: the world's construction,
the 60 sweeps of 6 s of log, one training window (5 history + 30 future sweeps, into the ego frame
at t') and the oracle on 1M queries. CPU time is reported beside wall time because the shared
machines are loaded. ``--logs N --preset P`` also times the construction of the N worlds of a training set
of preset P (what every run that builds that dataset pays first, before any sweep is read from the cache).

    python bench/bench_synthetic.py [--seed 0] [--logs 96 --preset cpu]
"""

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from uno.data import SyntheticConfig, SyntheticWorld, build_window  # noqa: E402
from uno.data.synthetic import LidarConfig  # noqa: E402


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def check(seed: int) -> float:
    """Fraction of noise-free returns that the oracle finds occupied 1 cm past the surface."""
    world = SyntheticWorld(seed, SyntheticConfig(lidar=replace(LidarConfig(), range_noise_m=0, dropout=0)))
    sweep, _ = world.sweep(30)
    log = world.log()
    R, t = log.poses.interpolate(np.array([sweep.timestamp_ns]))
    p = sweep.points @ R[0].T + t[0]
    emit = sweep.timestamp_ns + np.round(sweep.offset_s.astype(np.float64) * 1e9).astype(np.int64)
    Re, te = log.poses.interpolate(emit)
    o = np.einsum("nij,nj->ni", Re, log.sensor_origins()[sweep.sensor]) + te
    u = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    return float(world.occupancy(p + 0.01 * u, sweep.offset_s + 3.0).mean())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--logs", type=int, default=0, help="also time building this many worlds of --preset")
    p.add_argument("--preset", default="cpu", help="synthetic preset of the --logs worlds")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    inside = check(a.seed)
    assert inside > 0.995, f"returns off the oracle's surfaces: {inside:.4f}"
    print(f"check: {100 * inside:.2f}% of returns occupied 1 cm past their surface")

    cfg = SyntheticConfig()
    world, w_build, c_build = timed(lambda: SyntheticWorld(a.seed, cfg))
    log = world.log()
    sweeps, w_6s, c_6s = timed(lambda: [world.sweep(k) for k in range(60, 120)])
    n_pts = np.mean([len(s) for s, _ in sweeps])
    ref = 24 + 60
    window, w_win, c_win = timed(lambda: build_window(log, ref, cfg.window))
    rng = np.random.default_rng(0)
    ex, ey, _ = world.ego.pose(np.zeros(1, np.int64), np.array([8.0]))
    q = np.column_stack([ex + rng.uniform(-40, 40, 1_000_000), ey + rng.uniform(-40, 40, 1_000_000),
                         rng.uniform(0, 4, 1_000_000)])
    _, w_occ, c_occ = timed(lambda: world.occupancy(q, rng.uniform(6, 11, 1_000_000)))
    rows = [("world construction", w_build, c_build, ""),
            ("6 s of log: 60 sweeps", w_6s, c_6s, f"{n_pts:.0f} points per sweep"),
            ("one window: 35 sweeps -> ego frame", w_win, c_win,
             f"{len(window['points'])} history points, {len(window['rays_time'])} rays"),
            ("oracle, 1M queries", w_occ, c_occ, "")]
    if a.logs:
        preset = SyntheticConfig.preset(a.preset)
        _, w_set, c_set = timed(lambda: [SyntheticWorld(a.seed + i, preset) for i in range(a.logs)])
        rows.append((f"{a.logs} worlds of preset {a.preset}", w_set, c_set, "a training set's construction"))
    print(f"{'step':<38}{'wall s':>8}{'cpu s':>8}  note")
    for name, w, c, note in rows:
        print(f"{name:<38}{w:>8.2f}{c:>8.2f}  {note}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
