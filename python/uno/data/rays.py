"""Ray geometry shared by pseudo-labelling, the ray-objective training and the held-out evaluation; a window's
future rays, those of the sweeps nearest given horizons, and seeded per-sweep picks."""

import statistics
from typing import Dict, Optional, Sequence

import numpy as np
import torch


def clip_rays_to_roi(origins: torch.Tensor, points: torch.Tensor, pos_mask: torch.Tensor, roi):
    """Keeps the part of each ray inside the BEV region ``roi`` = ((x_lo, x_hi), (y_lo, y_hi)).

    A ray is the segment origin -> point (return); both ends move onto the ROI's edge where the ray
    crosses it (slab clipping). A return beyond the ROI still proves the ray free up to the edge, so
    the clipped ray keeps its negatives there but loses its positive; a ray that misses the ROI
    becomes zero-length, which the query sampler never draws. Without this, rays to far returns,
    picked in proportion to their length, would spend most negatives outside a small ROI, and the
    sensor itself leaves a small ROI within the 3 s horizon. Returns (origins [R, 3], points [R, 3],
    pos_mask [R]).
    """
    # The bounds made on the host and copied without waiting for the device's stream (a tensor made on
    # the device from a list is a blocking copy: the host waits for the stream's queued work).
    lo, hi = torch.tensor([[roi[0][0], roi[1][0]], [roi[0][1], roi[1][1]]], dtype=points.dtype).to(
        points.device, non_blocking=True)
    o, d = origins[:, :2], points[:, :2] - origins[:, :2]
    # Fractions of the ray at which it crosses each slab's near and far side; a ray parallel to a
    # slab is inside it everywhere or nowhere.
    inside = (o >= lo) & (o < hi)
    across = d != 0  # not parallel to the slab
    safe = torch.where(across, d, 1.0)
    to_lo, to_hi = (lo - o) / safe, (hi - o) / safe
    inf = torch.full_like(d, float("inf"))
    enter = torch.where(across, torch.minimum(to_lo, to_hi), torch.where(inside, -inf, inf))
    leave = torch.where(across, torch.maximum(to_lo, to_hi), torch.where(inside, inf, -inf))
    u_in = enter.amax(dim=1).clamp(min=0.0)
    u_out_raw = leave.amin(dim=1)
    u_out = torch.maximum(u_out_raw.clamp(max=1.0), u_in.clamp(max=1.0))
    u_in = u_in.clamp(max=1.0)
    ray = points - origins
    # Untouched ends stay bit-identical (o + 1 * (p - o) need not round to p).
    clipped_origins = torch.where((u_in == 0)[:, None], origins, origins + u_in[:, None] * ray)
    clipped_points = torch.where((u_out == 1)[:, None], points, origins + u_out[:, None] * ray)
    return clipped_origins, clipped_points, pos_mask & (u_out_raw >= 1.0) & (u_in < 1.0)


def future_rays(sample: Dict, device) -> Dict[str, torch.Tensor]:
    """The future rays (sweep >= 1) of a window: origins [R, 3], unit directions [R, 3], depths [R] (m),
    times [R] (s) and sweep [R] (1 = first future sweep), on ``device``."""
    keep = sample["rays_sweep"] >= 1
    origins = sample["rays_origin"][keep].to(device)
    vec = sample["rays_point"][keep].to(device) - origins
    depth = vec.norm(dim=1)
    ok = depth > 0  # a return at its own origin has no direction
    return {"origins": origins[ok], "directions": vec[ok] / depth[ok, None], "depth": depth[ok],
            "times": sample["rays_time"][keep].to(device)[ok], "sweep": sample["rays_sweep"][keep].to(device)[ok]}


def select_horizons(rays: Dict[str, torch.Tensor], horizons: Sequence[float], period_s: float,
                    where: str) -> Dict[str, int]:
    """{horizon label ('0.6s'): future sweep id} of one window: per horizon (s), the sweep whose earliest
    emission time is nearest it. Raises ValueError naming the horizon and ``where`` when none is within
    ``period_s / 2`` (the data cannot give that horizon)."""
    ids = torch.unique(rays["sweep"]).tolist()
    if not ids:
        raise ValueError(f"{where}: the window has no future sweep")
    starts = [float(rays["times"][rays["sweep"] == i].min()) for i in ids]
    out = {}
    for h in horizons:
        k = min(range(len(ids)), key=lambda j: abs(starts[j] - h))
        if abs(starts[k] - h) > period_s / 2:
            raise ValueError(f"{where}: no future sweep within half a sweep period ({period_s / 2:.3f} s) of "
                             f"horizon {h} s; the window's future sweeps start at "
                             f"{', '.join(f'{t:.3f}' for t in starts)} s")
        out[f"{h:.1f}s"] = ids[k]
    return out


def horizon_rays(sample: Dict, device, horizons: Optional[Sequence[float]], period_s: Optional[float],
                 where: str) -> Dict[str, torch.Tensor]:
    """``future_rays`` of the window, only those of the sweeps nearest ``horizons`` (all when None)."""
    rays = future_rays(sample, device)
    if horizons is None:
        return rays
    keep = torch.zeros_like(rays["sweep"], dtype=torch.bool)
    for sweep in select_horizons(rays, horizons, period_s, where).values():
        keep |= rays["sweep"] == sweep
    return {k: v[keep] for k, v in rays.items()}


def pick_per_sweep(sweep: torch.Tensor, per_sweep: int, gen: np.random.Generator) -> torch.Tensor:
    """int64 indices: ``per_sweep`` rays drawn uniformly from each sweep id (all of a smaller sweep)."""
    sweep_np = sweep.cpu().numpy()
    picks = []
    for s in np.unique(sweep_np):
        members = np.flatnonzero(sweep_np == s)
        picks.append(gen.choice(members, size=min(per_sweep, members.size), replace=False))
    return torch.from_numpy(np.concatenate(picks)).to(sweep.device)


def sweep_period_s(dataset) -> float:
    """The sweep period (s) of a ``WindowDataset``: the median over its logs."""
    return statistics.median(log.sweep_period_ns for log in dataset.logs) / 1e9
