"""The synthetic spinning LiDAR: analytic, vectorized ray casting of the world's solids.

All beams of a column fire at the column's time from one spin axis, so a column is one planar ray
(sensor position and azimuth at that time, agents posed at that time) tested once against the
footprints of the solids in its angular range; only the beams whose elevation can reach a solid's
height interval are then tested exactly (per-beam part of :mod:`.primitives`). The ground is the
plane z = 0.
"""

from typing import Tuple

import numpy as np

from uno.data.log import Sweep, make_sweep
from uno.data.synthetic.config import LidarConfig
from uno.data.synthetic.primitives import (
    SPHEROID,
    planar_hits,
    posed,
    prism_beam_hits,
    ragged_arange,
    spheroid_beam_hits,
)

GROUND = -2  # hit label of ground returns; static solids are -1, agents their index


def beam_elevations(lo_deg: float, hi_deg: float, beams: int) -> np.ndarray:
    """Ascending beam elevations (radians), denser near the horizon, never exactly 0."""
    u = np.linspace(-1.0, 1.0, beams)
    e = np.where(u < 0, lo_deg, hi_deg) * np.abs(u) ** 1.6 if beams > 1 else np.zeros(1)
    e = np.radians(e)
    return np.where(np.abs(e) < 1e-4, 1e-4, e)


class LidarRig:
    """Precomputed beam tables of a :class:`LidarConfig`."""

    def __init__(self, cfg: LidarConfig):
        self.cfg = cfg
        self.period = 1.0 / cfg.rate_hz
        self.mount_xy = np.array(cfg.mounts[0][:2], np.float64)
        self.z = np.array([m[2] for m in cfg.mounts], np.float64)
        self.tau = np.stack([np.tan(beam_elevations(lo, hi, cfg.beams)) for lo, hi in cfg.elevation_deg])
        self.azimuth = np.pi + 2 * np.pi * np.arange(cfg.columns) / cfg.columns  # from the rear, CCW


def _column_ranges(omega: np.ndarray, alpha: np.ndarray, beta: np.ndarray):
    """Column index ranges [lo, hi) whose world azimuths ``omega`` (increasing, spanning ~2 pi) lie
    within alpha +- beta; three shifted copies cover the wrap-around (absent ones are empty)."""
    start = omega[0] + np.mod(alpha - beta - omega[0], 2 * np.pi)
    end = start + 2 * beta
    lo = np.stack([np.searchsorted(omega, start + k) for k in (-2 * np.pi, 0.0, 2 * np.pi)], 1)
    hi = np.stack([np.searchsorted(omega, end + k) for k in (-2 * np.pi, 0.0, 2 * np.pi)], 1)
    full = beta >= np.pi
    lo[full], hi[full] = [0, 0, 0], [0, len(omega), 0]
    return lo.ravel(), np.maximum(hi - lo, 0).ravel()


def render_sweep(world, k: int, rng: np.random.Generator) -> Tuple[Sweep, np.ndarray]:
    """Sweep k of ``world`` (points in the ego frame at its start) and the hit label of each point
    (agent index, -1 static scenery, -2 ground)."""
    rig: LidarRig = world.rig
    cfg = rig.cfg
    prims, traj = world.solids, world.agents
    C, B, S = cfg.columns, cfg.beams, len(rig.z)
    t0 = k * rig.period
    t_col = t0 + (np.arange(C) + 0.5) / C * rig.period
    ex, ey, eyaw = world.ego.pose(np.zeros(C, np.int64), t_col)
    cos, sin = np.cos(eyaw), np.sin(eyaw)
    ox = ex + cos * rig.mount_xy[0] - sin * rig.mount_xy[1]
    oy = ey + sin * rig.mount_xy[0] + cos * rig.mount_xy[1]
    omega = eyaw + rig.azimuth
    ux, uy = np.cos(omega), np.sin(omega)

    # Solids in range and the columns that can see them (bounding circles inflated by the motion
    # of the solid and of the sensor within the sweep).
    mid = C // 2
    all_idx = np.arange(len(prims))
    cx, cy, _, _ = posed(prims, all_idx, np.full(len(prims), t_col[mid]), traj)
    moving = prims.owner >= 0
    v_agent = np.zeros(len(prims))
    v_agent[moving] = traj.speed(prims.owner[moving], t_col[mid])
    ego_move = np.hypot(ox[-1] - ox[0], oy[-1] - oy[0])
    radius = prims.radius_xy + v_agent * rig.period + ego_move + 0.05
    dist = np.hypot(cx - ox[mid], cy - oy[mid])
    near = dist - radius < cfg.max_range_m
    alpha = np.arctan2(cy - oy[mid], cx - ox[mid])[near]
    beta = np.where(dist[near] > radius[near], np.arcsin(np.minimum(radius[near] / np.maximum(dist[near], 1e-9), 1.0)), np.pi)
    lo, n = _column_ranges(omega, alpha, beta)
    row, local = ragged_arange(n)
    pid = np.repeat(all_idx[near], 3)[row]
    col = lo[row] + local

    # Planar stage, shared by all beams of a column.
    pcx, pcy, pcz, pyaw = posed(prims, pid, t_col[col], traj)
    kind, half = prims.kind[pid], prims.half[pid]
    d_in, d_out, b, chord = planar_hits(kind, pcx, pcy, pyaw, half, ox[col], oy[col], ux[col], uy[col])
    hit = (d_out >= np.maximum(d_in, 0.0)) & (d_in <= cfg.max_range_m)
    pid, col, kind, half, pcz = pid[hit], col[hit], kind[hit], half[hit], pcz[hit]
    d_in, d_out, b, chord = d_in[hit], d_out[hit], b[hit], chord[hit]
    # Height interval of each solid over the column's plane (spheroids: their cut ellipse).
    sph = kind == SPHEROID
    kappa = np.where(sph, half[:, 2] * chord / half[:, 0], half[:, 2])
    z_lo, z_hi = pcz - kappa, pcz + kappa
    d_near, d_far = np.maximum(d_in, 1e-3), np.maximum(d_out, 1e-3)
    owner = prims.owner[pid]

    depth = np.empty((S, C, B))
    label = np.full((S, C, B), GROUND, np.int64)
    for s in range(S):
        zs, tau = rig.z[s], rig.tau[s]
        depth[s] = np.where(tau < 0, zs / np.maximum(-tau, 1e-12), np.inf)[None]
        # Beams whose tangent can reach [z_lo, z_hi] somewhere in [d_near, d_far].
        t_lo = np.where(z_lo >= zs, (z_lo - zs) / d_far, (z_lo - zs) / d_near)
        t_hi = np.where(z_hi >= zs, (z_hi - zs) / d_near, (z_hi - zs) / d_far)
        b_lo = np.searchsorted(tau, t_lo, "left")
        n_beams = np.maximum(np.searchsorted(tau, t_hi, "right") - b_lo, 0)
        flat = depth[s].reshape(-1)
        for group in (~sph, sph):
            g = np.flatnonzero(group)
            r, beam = ragged_arange(n_beams[g])
            r = g[r]
            beam = beam + b_lo[r]
            if group is sph:
                d = spheroid_beam_hits(b[r], chord[r], kappa[r], pcz[r], zs, tau[beam])
            else:
                d = prism_beam_hits(d_in[r], d_out[r], z_lo[r], z_hi[r], zs, tau[beam])
            ray = col[r] * B + beam
            np.minimum.at(flat, ray, d)
            won = np.isfinite(d) & (d == flat[ray])
            label[s].reshape(-1)[ray[won]] = owner[r[won]]

    # Returns: range limits, dropout, range noise; points in the world, then the ego frame at t0.
    cos_el = 1.0 / np.sqrt(1.0 + rig.tau ** 2)  # [S, B]
    rng_m = depth / cos_el[:, None, :]
    keep = (rng_m >= cfg.min_range_m) & (rng_m <= cfg.max_range_m) & (rng.random(rng_m.shape) >= cfg.dropout)
    s_idx, c_idx, b_idx = np.nonzero(keep)
    r_noisy = rng_m[keep] + cfg.range_noise_m * rng.standard_normal(len(s_idx))
    d = r_noisy * cos_el[s_idx, b_idx]
    px = ox[c_idx] + d * ux[c_idx]
    py = oy[c_idx] + d * uy[c_idx]
    pz = rig.z[s_idx] + d * rig.tau[s_idx, b_idx]
    e0x, e0y, e0yaw = world.ego.pose(np.zeros(1, np.int64), np.array([t0]))
    c0, s0 = np.cos(e0yaw[0]), np.sin(e0yaw[0])
    dx, dy = px - e0x[0], py - e0y[0]
    pts = np.stack([c0 * dx + s0 * dy, -s0 * dx + c0 * dy, pz], 1)
    sweep = make_sweep(world.sweep_timestamp_ns(k), pts, t_col[c_idx] - t0, s_idx, source=f"synthetic sweep {k}")
    return sweep, label[keep]
