"""Depth predictors for point cloud forecasting, all called the same way: ``method(sample, rays) -> [R]``.

``sample`` is a window dict, ``rays`` the dict of ``ray_training.future_rays`` (origins, unit directions,
times); the result is the predicted depth (m) of each ray. The paper's methods:

- ``LearnedRendering``: a world model + the learned rendering head (UnO, Unbalanced UnO,
  Free-Space-Rendering all use it).
- ``ThresholdRendering``: depth of the first sample with occupancy > tau (``render_depth(mode="threshold")``).
- ``ExpectedDepthRendering``: E[l] of ``render_depth(mode="expected")`` (Depth-Rendering's own output).
- ``RayTracing``: the history sweeps aggregated into a voxel grid, depth of the first occupied voxel along
  the ray (``grid_raycast(mode="first_hit")``), the 4D-Occ paper's RayTracing baseline.

Rays that never hit anything get the renderer's last sample depth (``RendererConfig.max_depth``).
"""

from typing import Dict, Tuple

import torch
from tqdm import tqdm

import uno_ext
from uno.model.renderer import RendererConfig, RenderHead, logits_along_rays, render_rays

from .ray_training import encode_window, occupancy_along_rays


class LearnedRendering:
    """World model + learned rendering head."""

    def __init__(self, model, head: RenderHead, progress: bool = False):
        self.model, self.head, self.progress = model, head, progress

    @torch.no_grad()
    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        z = encode_window(self.model, sample, rays["origins"].device)
        return render_rays(self.model, self.head, z, rays["origins"], rays["directions"], rays["times"],
                           self.progress)


class _RenderDepthMethod:
    """A world model whose occupancy along each ray is reduced by ``uno_ext.render_depth``."""

    def __init__(self, model, cfg: RendererConfig, mode: str, tau: float = 0.5, progress: bool = False):
        self.model, self.cfg, self.mode, self.tau, self.progress = model, cfg, mode, tau, progress

    @torch.no_grad()
    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        z = encode_window(self.model, sample, rays["origins"].device)
        out = rays["origins"].new_empty(rays["origins"].shape[0])
        chunk = self.cfg.chunk_rays
        for r0 in tqdm(range(0, out.shape[0], chunk), desc=self.mode, unit="chunk", disable=not self.progress):
            sl = slice(r0, r0 + chunk)
            logits, inside = logits_along_rays(self.model, z, rays["origins"][sl], rays["directions"][sl],
                                               rays["times"][sl], self.cfg)
            occ = occupancy_along_rays(logits, inside)
            out[sl] = uno_ext.render_depth(occ, self.cfg.step, mode=self.mode, tau=self.tau).to(out.dtype)
        return out


class ThresholdRendering(_RenderDepthMethod):
    """UnO with thresholded rendering at ``tau`` (paper: 0.5, 0.8, 0.9, 0.95)."""

    def __init__(self, model, cfg: RendererConfig, tau: float, progress: bool = False):
        super().__init__(model, cfg, "threshold", tau, progress)


class ExpectedDepthRendering(_RenderDepthMethod):
    """The Depth-Rendering baseline: the expected depth of its world model's occupancy."""

    def __init__(self, model, cfg: RendererConfig, progress: bool = False):
        super().__init__(model, cfg, "expected", progress=progress)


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
        xyz = points[:, :3].float().contiguous()
        ones = torch.ones(xyz.shape[0], 1, dtype=xyz.dtype, device=xyz.device)
        batch = torch.zeros(xyz.shape[0], dtype=torch.int64, device=xyz.device)
        grid, _, _ = uno_ext.voxelize_scatter(xyz, ones, batch, self.lower, self.voxel, self.shape, 1)
        return grid[0, ..., 0] > 0

    @torch.no_grad()
    def __call__(self, sample: Dict, rays: Dict[str, torch.Tensor]) -> torch.Tensor:
        device = rays["origins"].device
        occupancy = self.occupancy_grid(sample["points"].to(device))
        origins = rays["origins"].float().contiguous()
        ends = (origins + rays["directions"].float() * self.max_depth).contiguous()
        depth = uno_ext.grid_raycast(origins, ends, self.lower, self.voxel, mode="first_hit", occupancy=occupancy)
        return torch.where(torch.isfinite(depth), depth, torch.full_like(depth, self.max_depth))
