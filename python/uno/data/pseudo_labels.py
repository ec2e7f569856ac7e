"""UnO pseudo-labels from the rays of a window (paper §3.1).

Positives lie on R+ = [p, p + delta * unit(p - s)] of future rays, negatives on R- = (s, p) of
current and future rays, drawn by ``uno_ext.sample_ray_queries`` on the device of the rays. Their
picture: ``python -m uno.viz.pseudo_labels``.
"""

from typing import Dict, Tuple

import torch

import uno_ext

RAY_KEYS = ("rays_origin", "rays_point", "rays_time", "rays_pos_mask", "rays_neg_mask")
"""The window's ray tensors that pseudo-labelling reads, in the order of ``uno_ext.sample_ray_queries``."""


def _samples(batch_or_sample: Dict):
    """Yields the rays of each sample of a collated batch (or of one window dict)."""
    if "rays_batch" not in batch_or_sample:
        yield tuple(batch_or_sample[k] for k in RAY_KEYS)
        return
    rb = batch_or_sample["rays_batch"]
    for b in range(int(batch_or_sample["batch_size"])):
        sel = rb == b
        yield tuple(batch_or_sample[k][sel] for k in RAY_KEYS)


def pseudo_labels(batch_or_sample: Dict, n_pos: int, n_neg: int, delta: float = 0.1, seed: int = 0,
                  mode: str = "balanced") -> Tuple[torch.Tensor, torch.Tensor]:
    """Queries [B, N, 4] (x, y, z, t) and labels [B, N] bool (True = occupied), N = n_pos + n_neg;
    sample b uses seed ``seed + b``. One window dict gives B = 1."""
    queries, labels = [], []
    for b, (origin, point, time, pos, neg) in enumerate(_samples(batch_or_sample)):
        q, lab, _ = uno_ext.sample_ray_queries(origin, point, time, pos, neg, n_pos, n_neg, delta,
                                               seed + b, mode)
        queries.append(q)
        labels.append(lab)
    return torch.stack(queries), torch.stack(labels)
