"""A tiny stand-in world model, dataset and batch builder for the trainer-mechanics tests.

The trainer's contract is ``model(points, points_batch, batch_size, queries) -> logits [B, Q]`` and
``make_batch(samples, seeds, device) -> (inputs, labels)``; these stand-ins honour it in a few hundred
parameters so that resume, DDP and checkpoint tests run in seconds without the full UnO model.
Run as a script, it trains one stand-in run (used by the kill-and-resume test).
"""

import argparse
import time

import torch

from uno.loading.config import TrainConfig, apply_override, from_dict
from uno.train.trainer import Trainer, seed_everything


class TinyWindows(torch.utils.data.Dataset):
    """Windows of ragged random points around a per-window centre; ``sleep`` slows each read."""

    def __init__(self, n: int = 12, sleep: float = 0.0):
        self.n, self.sleep = n, sleep

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        time.sleep(self.sleep)
        g = torch.Generator().manual_seed(1000 + i)
        centre = torch.rand(3, generator=g) - 0.5
        p = 20 + i % 7
        points = torch.cat([centre + 0.3 * torch.randn(p, 3, generator=g),
                            -torch.rand(p, 1, generator=g)], 1)
        return {"points": points, "centre": centre}


def make_batch(samples, seeds, device, n_queries: int = 64):
    """Queries uniform in [-1, 1]^3 x [0, 3] s from each window's seed; label: within 0.5 m of its centre."""
    queries, labels = [], []
    for sample, seed in zip(samples, seeds):
        g = torch.Generator().manual_seed(seed)
        q = torch.cat([2 * torch.rand(n_queries, 3, generator=g) - 1,
                       3 * torch.rand(n_queries, 1, generator=g)], 1)
        queries.append(q)
        labels.append((q[:, :3] - sample["centre"]).norm(dim=1) < 0.5)
    points = torch.cat([s["points"] for s in samples])
    points_batch = torch.cat([torch.full((len(s["points"]),), b, dtype=torch.int64)
                              for b, s in enumerate(samples)])
    inputs = {"points": points.to(device), "points_batch": points_batch.to(device),
              "batch_size": len(samples), "queries": torch.stack(queries).to(device)}
    return inputs, torch.stack(labels).to(device)


class TinyModel(torch.nn.Module):
    """Mean-pooled point features + query -> MLP (with dropout, to exercise the RNG in resumes)."""

    def __init__(self, dropout: float = 0.1, width: int = 16):
        super().__init__()
        self.point_mlp = torch.nn.Sequential(torch.nn.Linear(4, width), torch.nn.ReLU())
        self.head = torch.nn.Sequential(torch.nn.Linear(width + 4, width), torch.nn.ReLU(),
                                        torch.nn.Dropout(dropout), torch.nn.Linear(width, 1))

    def forward(self, points, points_batch, batch_size, queries):
        feats = self.point_mlp(points)
        pooled = torch.zeros(batch_size, feats.shape[1]).index_add_(0, points_batch, feats)
        pooled = pooled / torch.bincount(points_batch, minlength=batch_size).clamp(min=1)[:, None]
        z = pooled[:, None, :].expand(-1, queries.shape[1], -1)
        return self.head(torch.cat([z, queries], -1)).squeeze(-1)


def tiny_config(out_dir, total_steps: int = 12, *overrides) -> TrainConfig:
    tree = {}
    for item in (f"run.out_dir={out_dir}", f"optim.total_steps={total_steps}", "optim.warmup_steps=3",
                 "optim.lr=0.01", "optim.warmup_start_lr=0.001", "run.checkpoint_every=4",
                 "run.log_every=1", "run.progress=false", "run.device=cpu", "data.batch_size=2",
                 *overrides):
        apply_override(tree, item)
    return from_dict(TrainConfig, tree, "")


def make_trainer(cfg, resume=False, dist_info=None, dropout=0.1, sleep=0.0):
    seed_everything(cfg.run.seed)
    return Trainer(cfg, TinyModel(dropout), TinyWindows(sleep=sleep), make_batch,
                   dist_info=dist_info, resume=resume)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("out_dir")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--sleep", type=float, default=0.0)
    args = ap.parse_args()
    make_trainer(tiny_config(args.out_dir, args.steps), resume=args.resume, sleep=args.sleep).fit()
