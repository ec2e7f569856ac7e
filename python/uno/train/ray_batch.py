"""``make_batch`` and objective of the world models trained on rays, the paper's Table 3 baselines
(``uno train`` with ``loss.mode`` ``depth_rendering`` or ``free_space_rendering``; ``ray_objective`` has the
losses). Each window gives ``rays_per_sweep`` of the future rays of each horizon's sweep (paper: 90 x 5
horizons = 450), drawn with the window's seed, sampled at the renderer's ``n_points`` depths every ``step``
metres (``ray_queries``); the model's logits there, zero outside its BEV region, render the depth that the
loss compares with the return's. The renderer is the one of the model's preset, the horizons the dataset's
(``EVAL_HORIZONS_S``). Accuracies are not defined for these objectives: the trainer logs them as 0.
"""

from typing import Sequence, Tuple

import numpy as np
import torch

from uno.data import collate_windows
from uno.data.rays import horizon_rays, pick_per_sweep
from uno.model.renderer import RAY_OBJECTIVES, RendererConfig, in_roi, ray_objective, ray_queries


class RayObjectiveBatch:
    """``make_batch``: inputs with queries [B, R * n_points, 4] along each window's picked rays, labels
    ``{"inside": bool [B, R, n_points], "depth": [B, R] (m)}``. A window with fewer rays than another of the
    batch (a sweep with fewer than ``rays_per_sweep`` returns) repeats its own rays up to their count."""

    def __init__(self, renderer: RendererConfig, roi: Tuple[Tuple[float, float], Tuple[float, float]],
                 horizons: Sequence[float], period_s: float):
        self.renderer, self.roi, self.horizons, self.period_s = renderer, roi, tuple(horizons), period_s

    def __call__(self, samples: list, seeds: list, device: torch.device):
        # The rays' geometry is worked out on ``device``: a window has ~4e5 rays, and CPU tensor ops on them in
        # the main process of several side-by-side trainings (each with intra-op threads) starve the GPU.
        picked = []
        for sample, seed in zip(samples, seeds):
            where = f"training window {sample['meta'].get('index', '?')}"
            rays = horizon_rays(sample, device, self.horizons, self.period_s, where)
            pick = pick_per_sweep(rays["sweep"], self.renderer.rays_per_sweep, np.random.default_rng(int(seed)))
            picked.append({k: rays[k][pick] for k in ("origins", "directions", "times", "depth")})
        count = max(len(p["depth"]) for p in picked)
        queries, depths = [], []
        for p in picked:
            cycle = torch.arange(count, device=device) % len(p["depth"])
            queries.append(ray_queries(p["origins"][cycle], p["directions"][cycle], p["times"][cycle],
                                       self.renderer))
            depths.append(p["depth"][cycle])
        queries = torch.stack(queries)                                              # [B, R, N, 4]
        batch = collate_windows(samples)
        inputs = {"points": batch["points"].to(device), "points_batch": batch["points_batch"].to(device),
                  "batch_size": batch["batch_size"], "queries": queries.flatten(1, 2)}
        labels = {"inside": in_roi(queries, *self.roi), "depth": torch.stack(depths)}
        return inputs, labels


class RayObjective:
    """The trainer's objective for ``kind`` (one of ``RAY_OBJECTIVES``): (mean over the windows of
    ``ray_objective`` on each window's rays, hits [2, 2] of zeros)."""

    def __init__(self, kind: str, renderer: RendererConfig):
        if kind not in RAY_OBJECTIVES:
            raise ValueError(f"RayObjective: argument 'kind' must be one of {RAY_OBJECTIVES}, got {kind!r}")
        self.kind, self.renderer = kind, renderer

    def __call__(self, logits: torch.Tensor, labels: dict):
        inside, depth = labels["inside"], labels["depth"]
        rays = logits.view(inside.shape)
        loss = torch.stack([ray_objective(self.kind, rays[b], inside[b], depth[b], self.renderer)
                            for b in range(inside.shape[0])]).mean()
        return loss, torch.zeros(2, 2, device=logits.device)
