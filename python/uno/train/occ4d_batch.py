"""``make_batch`` of the 4D-Occ-style model (:class:`uno.model.occ4d.Occ4D`): rays to render."""

import torch

from uno.data import collate_windows
from uno.model.occ4d import Occ4DConfig


class RenderRayBatch:
    """``make_batch`` for :class:`Occ4D`: collates the windows' history points and draws each window's
    ``rays_per_window`` future rays (with its own seed) whose returns lie inside the model's grid and
    within ``max_depth``; labels are the returns' depths [B, R] (metres)."""

    def __init__(self, cfg: Occ4DConfig):
        self.cfg = cfg

    def __call__(self, samples: list, seeds: list, device: torch.device):
        cfg = self.cfg
        batch = collate_windows(samples)
        lower = torch.tensor([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]])
        upper = torch.tensor([cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]])
        times = torch.tensor(cfg.times)
        rays, depths = [], []
        for sample, seed in zip(samples, seeds):
            o, p = sample["rays_origin"], sample["rays_point"]
            length = (p - o).norm(dim=1)
            keep = sample["rays_pos_mask"] & ((p >= lower) & (p < upper)).all(1) & \
                (length > 0) & (length <= cfg.max_depth)
            index = torch.nonzero(keep).flatten()
            if len(index) == 0:
                raise ValueError(f"RenderRayBatch: window {sample['meta'].get('index')} has no future "
                                 f"return inside the model's grid")
            g = torch.Generator().manual_seed(int(seed))
            pick = index[torch.randint(len(index), (cfg.rays_per_window,), generator=g)]
            k = (sample["rays_time"][pick, None] - times).abs().argmin(1)
            direction = (p[pick] - o[pick]) / length[pick, None]
            rays.append(torch.cat([o[pick], direction, k[:, None].float()], 1))
            depths.append(length[pick])
        inputs = {"points": batch["points"].to(device), "points_batch": batch["points_batch"].to(device),
                  "batch_size": batch["batch_size"], "queries": torch.stack(rays).to(device)}
        return inputs, torch.stack(depths).to(device)
