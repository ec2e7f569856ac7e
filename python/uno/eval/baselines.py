"""Depth predictors for point cloud forecasting, all called the same way: ``method(sample, rays) -> [R]``
(or {row name: [R]} for ``UnOReadouts``, which reads several rows from one decode).

``sample`` is a window dict, ``rays`` the dict of ``uno.data.rays.future_rays`` (origins, unit directions,
times); the result is the predicted depth (m) of each ray. The paper's methods:

- ``LearnedRendering``: a world model + the learned rendering head (UnO, Unbalanced UnO,
  Free-Space-Rendering all use it).
- ``ThresholdRendering``: depth of the first sample with occupancy > tau (``render_depth(mode="threshold")``).
- ``UnOReadouts``: UnO's learned renderer and its thresholds from one decode of the ray samples.
- ``ExpectedDepthRendering``: E[l] of ``render_depth(mode="expected")`` (Depth-Rendering's own output).
- ``RayTracing``: the history sweeps aggregated into a voxel grid, depth of the first occupied voxel along
  the ray (``grid_raycast(mode="first_hit")``), the 4D-Occ paper's RayTracing baseline.
- ``OracleOccupancy``: the synthetic world's exact future occupancy read out like a threshold (first
  occupied sample at the renderer's spacing and range): the floor each metric can reach.

Rays that never hit anything get the renderer's last sample depth (``RendererConfig.max_depth``).
World models are read under ``torch.inference_mode`` and, on CUDA, bf16 autocast, ``chunk_rays`` rays
(``chunk_rays * N_r`` queries, only in-ROI ones decoded) per decoder call.
"""

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

import uno_ext
from uno.eval.ray_training import encode_window
from uno.model.renderer import (
    RendererConfig,
    RenderHead,
    inference_autocast,
    logits_along_rays,
    occupancy_along_rays,
    ray_queries,
)

Readout = Callable[[torch.Tensor, torch.Tensor], Dict[str, torch.Tensor]]
"""(logits [r, N_r], inside [r, N_r]) of a chunk of rays -> {row name: depth [r]}."""


def read_along_rays(model, sample: Dict, rays: Dict[str, torch.Tensor], cfg: RendererConfig,
                    readout: Readout) -> Dict[str, torch.Tensor]:
    """Encodes the window once, decodes its rays' samples ``cfg.chunk_rays`` rays at a time and applies
    ``readout`` to each chunk; returns {row name: depth [R] (float32)}."""
    device = rays["origins"].device
    n = rays["origins"].shape[0]
    out: Dict[str, torch.Tensor] = {}
    with torch.inference_mode(), inference_autocast(device):
        z = encode_window(model, sample, device)
        for r0 in range(0, n, cfg.chunk_rays):
            sl = slice(r0, r0 + cfg.chunk_rays)
            logits, inside = logits_along_rays(model, z, rays["origins"][sl], rays["directions"][sl],
                                               rays["times"][sl], cfg)
            for name, depth in readout(logits, inside).items():
                out.setdefault(name, torch.empty(n, device=device))[sl] = depth.float()
    return out


def _thresholds(logits, inside, cfg: RendererConfig, taus: Dict[str, float]) -> Dict[str, torch.Tensor]:
    occ = occupancy_along_rays(logits, inside)
    return {name: uno_ext.render_depth(occ, cfg.step, mode="threshold", tau=tau) for name, tau in taus.items()}


class LearnedRendering:
    """World model + learned rendering head."""

    def __init__(self, model, head: RenderHead):
        self.model, self.head = model, head

    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        return read_along_rays(self.model, sample, rays, self.head.cfg,
                               lambda logits, inside: {"depth": self.head.read_depth(logits, inside)})["depth"]


class UnOReadouts:
    """UnO's rows from one decode: "UnO" (learned renderer ``head``) and "UnO, threshold tau" per tau."""

    def __init__(self, model, head: RenderHead, taus: Sequence[float]):
        self.model, self.head = model, head
        self.taus = {f"UnO, threshold {tau}": float(tau) for tau in taus}

    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        def readout(logits, inside):
            return {"UnO": self.head.read_depth(logits, inside),
                    **_thresholds(logits, inside, self.head.cfg, self.taus)}

        return read_along_rays(self.model, sample, rays, self.head.cfg, readout)


class ThresholdRendering:
    """A world model with thresholded rendering at ``tau`` (paper: 0.5, 0.8, 0.9, 0.95)."""

    def __init__(self, model, cfg: RendererConfig, tau: float):
        self.model, self.cfg, self.tau = model, cfg, float(tau)

    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        return read_along_rays(self.model, sample, rays, self.cfg,
                               lambda lg, ins: _thresholds(lg, ins, self.cfg, {"depth": self.tau}))["depth"]


class ExpectedDepthRendering:
    """The Depth-Rendering baseline: the expected depth of its world model's occupancy."""

    def __init__(self, model, cfg: RendererConfig):
        self.model, self.cfg = model, cfg

    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        def readout(logits, inside):
            return {"depth": uno_ext.render_depth(occupancy_along_rays(logits, inside), self.cfg.step,
                                                  mode="expected")}

        return read_along_rays(self.model, sample, rays, self.cfg, readout)["depth"]


class OracleOccupancy:
    """The exact future occupancy of a synthetic world, read out as the first occupied sample of each ray.

    ``occupancy(index, queries [N, 4]) -> bool [N]`` is the dataset's oracle (``SyntheticDataset.occupancy``),
    ``sample["meta"]["index"]`` the window. Samples are marched ``block`` at a time, and only rays not yet
    hit are queried further (the answer is the same as querying all ``cfg.n_points``); ``workers`` threads
    march parts of the rays (the oracle is numpy, which releases the GIL).

    With ``cache_dir``, a window's depths are saved there (``window_<index>_<key>.npy``, float32) and read
    back whenever the same rays come again, so the floor is marched once per split, on any machine (``uno
    eval --only oracle``); ``reused`` counts the windows read back. The key hashes ``data_key`` (what names
    the data: its config and split), the window, its rays' times and sweeps (plain arithmetic, the same bits
    on any machine) and the renderer's spacing and range, but not the rays' geometry: that goes through
    sin, cos and sqrt, whose last bit may differ between numpy builds and devices, so a floor marched on
    the CPU is found again on a GPU machine.
    """

    def __init__(self, occupancy: Callable, cfg: RendererConfig, block: int = 64, workers: int = 0,
                 cache_dir: Optional[os.PathLike] = None, data_key: str = ""):
        self.occupancy, self.cfg, self.block = occupancy, cfg, block
        self.workers = workers or min(16, os.cpu_count() or 1)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.data_key, self.reused = data_key, 0

    def _march(self, index: int, o: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        depth = torch.full((o.shape[0],), self.cfg.max_depth, dtype=torch.float64)
        open_rays = torch.arange(o.shape[0])
        for i0 in range(0, self.cfg.n_points, self.block):
            if open_rays.numel() == 0:
                break
            steps = torch.arange(i0, min(i0 + self.block, self.cfg.n_points), dtype=torch.float64)
            q = ray_queries(o[open_rays], u[open_rays], t[open_rays], self.cfg, steps)   # [r, b, 4]
            occupied = torch.as_tensor(self.occupancy(index, q.reshape(-1, 4))).reshape(q.shape[:2]).cpu()
            hit = occupied.any(dim=1)
            first = occupied.to(torch.int8).argmax(dim=1)
            depth[open_rays[hit]] = steps[first[hit]] * self.cfg.step
            open_rays = open_rays[~hit]
        return depth

    def _cached(self, path: Path, rays: int) -> Optional[torch.Tensor]:
        """The depths saved at ``path``, or None when missing, unreadable or of another ray count."""
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            return None
        return torch.from_numpy(depth) if depth.shape == (rays,) and depth.dtype == np.float32 else None

    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        index = sample["meta"]["index"]
        o, u, t = (rays[k].detach().cpu().double().contiguous() for k in ("origins", "directions", "times"))
        path = None
        if self.cache_dir is not None:
            key = hashlib.sha256(repr((self.cfg.n_points, self.cfg.step, self.cfg.max_depth, self.data_key,
                                       index, o.shape[0])).encode())
            for part in (rays[k] for k in ("times", "sweep") if k in rays):
                key.update(part.detach().cpu().contiguous().numpy().tobytes())
            path = self.cache_dir / f"window_{index}_{key.hexdigest()[:24]}.npy"
            depth = self._cached(path, o.shape[0])
            if depth is not None:
                self.reused += 1
                return depth.to(rays["origins"].device)
        parts = torch.arange(o.shape[0]).tensor_split(self.workers)
        with ThreadPoolExecutor(self.workers) as pool:
            depth = torch.cat(list(pool.map(lambda p: self._march(index, o[p], u[p], t[p]), parts))).float()
        if path is not None:  # written whole, then renamed: an interrupted run leaves no partial file
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_suffix(".partial.npy")
            np.save(partial, depth.numpy())
            os.replace(partial, path)
        return depth.to(rays["origins"].device)


class RayTracing:
    """History points voxelised (a voxel is occupied iff a point falls in it), rays cast to the first hit.

    The grid covers ``roi`` = ((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi)) metres with cubes of ``voxel``.
    """

    def __init__(self, roi: Tuple[Tuple[float, float], ...], voxel: float, max_depth: float):
        self.lower = [float(lo) for lo, _ in roi]
        self.voxel = [float(voxel)] * 3
        self.shape = [max(1, round((hi - lo) / voxel)) for lo, hi in roi]
        self.max_depth = float(max_depth)

    def occupancy_grid(self, points: torch.Tensor) -> torch.Tensor:
        """bool [nz, ny, nx] of the points [P, >= 3] (m)."""
        xyz = points[:, :3].float()
        ones = torch.ones(xyz.shape[0], 1, dtype=xyz.dtype, device=xyz.device)
        batch = torch.zeros(xyz.shape[0], dtype=torch.int64, device=xyz.device)
        grid, _, _ = uno_ext.voxelize_scatter(xyz, ones, batch, self.lower, self.voxel, self.shape, 1)
        return grid[0, ..., 0] > 0

    @torch.no_grad()
    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        device = rays["origins"].device
        occupancy = self.occupancy_grid(sample["points"].to(device))
        origins = rays["origins"].float()
        ends = origins + rays["directions"].float() * self.max_depth
        depth = uno_ext.grid_raycast(origins, ends, self.lower, self.voxel, mode="first_hit", occupancy=occupancy)
        return torch.where(torch.isfinite(depth), depth, torch.full_like(depth, self.max_depth))
