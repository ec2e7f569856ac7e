"""Training the learned renderer on future LiDAR rays (UnO frozen, L1 on depth), as in the paper's appendix.
Every step draws ``rays_per_sweep`` rays from each horizon's sweep of one window (paper: 90 x 5 horizons =
450); the renderer trains until its L1 on held-out training windows stops improving (early stopping, the
best step's weights kept). The world-model baselines trained on rays (Depth- and Free-Space-Rendering) train
with ``uno train`` (``loss.mode``, ``uno.train.ray_batch``).
"""

import copy
import dataclasses
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from uno.data.rays import horizon_rays, pick_per_sweep
from uno.model.renderer import RendererConfig, RenderHead, logits_along_rays


def holdout_split(dataset, n_val: int) -> Tuple[List[int], List[int]]:
    """(train, validation) window indices for early stopping: the validation windows are ``n_val`` spread
    over the last log of a multi-log ``WindowDataset`` (so they share no sweep with the training windows),
    else every k-th window. Both non-empty (a single window serves as both)."""
    n = len(dataset)
    if n == 0:
        raise ValueError("argument 'dataset' holds no window")
    logs = [li for li, _ in dataset.index] if hasattr(dataset, "logs") else []
    if logs and len(set(logs)) > 1:
        pool = [i for i, li in enumerate(logs) if li == logs[-1]]
        train = [i for i, li in enumerate(logs) if li != logs[-1]]
    else:
        pool = list(range(n))
        train = None
    count = max(1, min(n_val, len(pool) if train is not None else n // 2))
    val = sorted({pool[round(j * (len(pool) - 1) / max(1, count - 1))] for j in range(count)})
    if train is None:
        train = [i for i in range(n) if i not in val] or val
    return train, val


def encode_window(model, sample: Dict, device) -> torch.Tensor:
    """UnO's map Z [1, rows, cols, F] of one window's history points."""
    points = sample["points"].to(device)
    return model.encode(points, torch.zeros(points.shape[0], dtype=torch.int64, device=device), 1)


def _pick_rays(sample: Dict, index: int, cfg: RendererConfig, device, gen: np.random.Generator, horizons,
               period_s) -> Dict[str, torch.Tensor]:
    """``cfg.rays_per_sweep`` random rays of each horizon's sweep of window ``index``."""
    rays = horizon_rays(sample, device, horizons, period_s, f"training window {index}")
    pick = pick_per_sweep(rays["sweep"], cfg.rays_per_sweep, gen)
    return {k: v[pick] for k, v in rays.items()}


def window_stream(dataset, indices: Sequence[int], steps: int, seed: int, workers: int = 0):
    """(index, window) for ``steps`` windows drawn uniformly (with replacement, seeded) from ``indices``,
    loaded by ``workers`` processes (0: here) so that rendering windows overlaps the model's steps."""
    picks = [int(indices[i]) for i in np.random.default_rng(seed).integers(len(indices), size=steps)]
    if workers == 0:
        return ((i, dataset[i]) for i in picks)
    loader = torch.utils.data.DataLoader(dataset, sampler=picks, batch_size=None, num_workers=workers)
    return zip(picks, loader)


def _validation_windows(dataset, indices, cfg: RendererConfig, device, seed: int, horizons, period_s):
    """[(window, fixed ray picks)] of the validation windows (the same for every head)."""
    gen, out = np.random.default_rng(seed + 1), []
    for index in indices:
        sample = dataset[index]
        out.append((sample, _pick_rays(sample, index, cfg, device, gen, horizons, period_s)))
    return out


def _validation_set(model, windows, cfg: RendererConfig, device):
    """The frozen model's logits [V, N_r], inside masks and depths [V] of the validation rays ``windows``."""
    parts = []
    with torch.no_grad():
        for sample, rays in windows:
            z = encode_window(model, sample, device)
            logits, inside = logits_along_rays(model, z, rays["origins"], rays["directions"], rays["times"], cfg)
            parts.append((logits, inside, rays["depth"]))
    return [torch.cat(p) for p in zip(*parts)]


class _RendererFit:
    """One head's training state: Adam, fixed validation rays of its frozen world model, the early stopping."""

    def __init__(self, model, head: RenderHead, val_windows, device):
        self.model, self.head, self.cfg = model, head, head.cfg
        model.eval().requires_grad_(False)
        head.to(device).train()
        self.val = _validation_set(model, val_windows, head.cfg, device)
        self.optimizer = torch.optim.Adam(head.parameters(), lr=head.cfg.lr)
        self.losses, self.history = [], []
        self.best, self.best_step, self.best_state, self.bad, self.stopped = float("inf"), 0, None, 0, None

    def validate(self, step: int) -> None:
        logits, inside, depth = self.val
        self.head.eval()
        with torch.no_grad():
            loss = float((self.head.read_depth(logits, inside) - depth).abs().mean())
        self.head.train()
        self.history.append([step, loss])
        if loss < self.best:
            self.best, self.best_step, self.best_state, self.bad = loss, step, copy.deepcopy(self.head.state_dict()), 0
        else:
            self.bad += 1
        if self.bad >= self.cfg.patience:
            self.stopped = "patience"

    def step(self, sample: Dict, rays: Dict[str, torch.Tensor], device) -> None:
        with torch.no_grad():
            z = encode_window(self.model, sample, device)
            logits, inside = logits_along_rays(self.model, z, rays["origins"], rays["directions"], rays["times"],
                                               self.cfg)
            if not self.losses:  # start the output at the typical depth rather than learn the scale from 0
                self.head.mlp[-1].bias.fill_(float(rays["depth"].mean()))
                self.validate(0)
        loss = (self.head(logits, inside) - rays["depth"]).abs().mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.losses.append(float(loss.detach()))
        if len(self.losses) % self.cfg.eval_every == 0:
            self.validate(len(self.losses))

    def finish(self, train: int, val: int) -> Dict:
        if not self.history or self.history[-1][0] != len(self.losses):
            self.validate(len(self.losses))
        self.head.load_state_dict(self.best_state)
        self.head.eval()
        return {"losses": self.losses, "val": self.history, "chosen_step": self.best_step, "best_val": self.best,
                "steps": len(self.losses), "stopped": self.stopped or "max_steps", "train_windows": train,
                "val_windows": val}


def fit_renderers(pairs: Dict[str, Tuple[torch.nn.Module, RenderHead]], dataset, device,
                  steps: Optional[int] = None, seed: int = 0, horizons: Optional[Sequence[float]] = None,
                  period_s: Optional[float] = None, split: Optional[Tuple[List[int], List[int]]] = None,
                  workers: int = 0, progress: bool = True, deadline: Optional[float] = None) -> Dict[str, Dict]:
    """Trains each {name: (world model, head)} head by L1 on ray depth with its model frozen, with early
    stopping, on the same windows and rays (each window is loaded once for all heads); keeps the best weights.

    Each step draws ``rays_per_sweep`` rays from each horizon's sweep (``horizon_rays``) of a random training
    window; every ``eval_every`` steps a head's L1 on fixed rays of the validation windows is measured, and
    its training stops after ``patience`` measurements without improvement, or at ``steps`` (default
    ``max_steps``). The heads share one ``RendererConfig``. ``split`` = (train, validation) indices (default
    ``holdout_split``); ``workers`` processes load the training windows. Past ``deadline`` (``time.time()``)
    the heads still training stop after their current step ("deadline"), keeping their best weights so far.
    Returns {name: {"losses": per-step training L1, "val": [[step, L1], ...], "chosen_step", "best_val",
    "steps", "stopped": "patience", "max_steps" or "deadline", "train_windows", "val_windows"}}.
    """
    cfgs = {dataclasses.astuple(head.cfg) for _, head in pairs.values()}
    if len(cfgs) != 1:
        raise ValueError("argument 'pairs': the heads must share one RendererConfig")
    cfg = next(iter(pairs.values()))[1].cfg
    steps = cfg.max_steps if steps is None else steps
    train, val = split or holdout_split(dataset, cfg.val_windows)
    val_windows = _validation_windows(dataset, val, cfg, device, seed, horizons, period_s)
    fits = {name: _RendererFit(model, head, val_windows, device) for name, (model, head) in pairs.items()}
    gen = np.random.default_rng(seed)
    stream = window_stream(dataset, train, steps, seed + 2, workers)
    for index, sample in tqdm(stream, total=steps, desc="renderers", unit="step", disable=not progress):
        rays = _pick_rays(sample, index, cfg, device, gen, horizons, period_s)
        running = [f for f in fits.values() if f.stopped is None]
        for fit in running:
            fit.step(sample, rays, device)
        if deadline is not None and time.time() > deadline:
            for fit in fits.values():
                fit.stopped = fit.stopped or "deadline"
        if all(f.stopped for f in fits.values()):
            break
    return {name: fit.finish(len(train), len(val)) for name, fit in fits.items()}


def fit_renderer(model, head: RenderHead, dataset, device, **kwargs) -> Dict:
    """``fit_renderers`` of one (model, head) pair; returns its record."""
    return fit_renderers({"head": (model, head)}, dataset, device, **kwargs)["head"]
