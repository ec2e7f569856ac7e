"""AdamW and the paper's learning-rate schedule: linear warm-up, then cosine decay to zero."""

import math

import torch

from uno.loading.config import OptimSection


def lr_at(step: int, cfg: OptimSection) -> float:
    """Learning rate used for the update of (0-based) ``step``.

    Rises linearly from ``warmup_start_lr`` at step 0 to ``lr`` at ``warmup_steps``, then follows a
    half cosine from ``lr`` to 0 at ``total_steps`` (paper: 8e-5 -> 8e-4 over 1000 steps, 0 at 50 000).
    """
    if step < cfg.warmup_steps:
        return cfg.warmup_start_lr + (cfg.lr - cfg.warmup_start_lr) * step / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.total_steps - cfg.warmup_steps))
    return 0.5 * cfg.lr * (1.0 + math.cos(math.pi * progress))


def make_optimizer(model: torch.nn.Module, cfg: OptimSection) -> torch.optim.AdamW:
    """AdamW over ``model``'s parameters; the fused implementation (one kernel over every tensor instead of a
    loop over them) when they are all on CUDA or all on the CPU."""
    devices = {p.device.type for p in model.parameters()}
    fused = len(devices) == 1 and devices <= {"cuda", "cpu"}
    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas),
                             weight_decay=cfg.weight_decay, fused=fused or None)


def make_scheduler(optimizer: torch.optim.Optimizer,
                   cfg: OptimSection) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` whose learning rate at step s is ``lr_at(s, cfg)``; call ``step()`` after each update."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_at(step, cfg) / cfg.lr)
