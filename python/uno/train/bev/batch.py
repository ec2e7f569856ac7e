"""The BEV stage's batches: per-window seeded queries uniform in the square region and the horizon, labelled
by box membership, and the fixed validation queries of early stopping."""

from typing import Dict, List

import torch

from uno.data.bev_labels import bev_labels
from uno.data.labelled import LabelledWindows
from uno.data.windows import spread_indices
from uno.loading.finetune_config import BevSection


def draw_queries(n: int, region: float, horizon: float, gen: torch.Generator) -> torch.Tensor:
    """[n, 3] (x, y, t): uniform in the square [-region, region]^2 and in [0, horizon] s."""
    u = torch.rand(n, 3, generator=gen, dtype=torch.float32)
    return torch.stack([(2 * u[:, 0] - 1) * region, (2 * u[:, 1] - 1) * region, u[:, 2] * horizon], 1)


class BevQueryBatch:
    """``make_batch`` of the BEV stage: history points and per-window seeded queries with their labels."""

    def __init__(self, bev: BevSection, classes: int):
        self.bev, self.classes = bev, classes

    def __call__(self, samples: list, seeds: list, device: torch.device):
        queries, labels = [], []
        for sample, seed in zip(samples, seeds):
            q = draw_queries(self.bev.queries, self.bev.region, self.bev.horizon,
                             torch.Generator().manual_seed(seed)).to(device)
            queries.append(q)
            labels.append(bev_labels(sample["bev_tracks"], q, self.classes))
        return bev_inputs(samples, device, torch.stack(queries)), torch.stack(labels)


def bev_inputs(samples: list, device, queries: torch.Tensor) -> dict:
    """The model inputs of BEV samples: their history points packed with batch indices, and ``queries``."""
    points = torch.cat([s["points"] for s in samples]).to(device, non_blocking=True)
    batch = torch.cat([torch.full((len(s["points"]),), b, dtype=torch.int64) for b, s in enumerate(samples)])
    return {"points": points, "points_batch": batch.to(device), "batch_size": len(samples), "queries": queries}


def validation_samples(dataset: LabelledWindows, windows: int, queries: int, bev: BevSection, classes: int,
                       seed: int) -> List[Dict]:
    """Fixed validation windows: history points, ``queries`` seeded queries and their labels each."""
    out = []
    for j in spread_indices(len(dataset), windows):
        s = dataset[j]
        q = draw_queries(queries, bev.region, bev.horizon, torch.Generator().manual_seed(seed + j))
        out.append({"points": s["points"], "queries": q, "labels": bev_labels(s["bev_tracks"], q, classes)})
    return out
