"""From a :class:`TrainConfig` to a ready :class:`Trainer`: the model and dataset (``uno.loading.build``) and
the batches and objective of the run's loss mode (``LOSS_MODES``)."""

import dataclasses
from typing import Optional

import torch

from uno.data.pseudo_labels import RAY_KEYS, pseudo_labels
from uno.data.rays import clip_rays_to_roi, sweep_period_s
from uno.data.windows import EVAL_HORIZONS_S, spread_indices
from uno.loading.build import build_dataset, build_model
from uno.loading.config import LossSection, TrainConfig
from uno.model.occ4d import Occ4D
from uno.model.renderer import RendererConfig
from uno.registry import Registry
from uno.train.distributed import DistInfo
from uno.train.held_out import VALIDATION_SEED_OFFSET, HeldOutObjective
from uno.train.occ4d_batch import RenderRayBatch
from uno.train.ray_batch import RayObjective, RayObjectiveBatch
from uno.train.trainer import Trainer, seed_everything


class PseudoLabelBatch:
    """``make_batch`` for UnO: collates the windows' history points and draws each window's
    pseudo-labels (``loss.n_pos`` + ``loss.n_neg`` queries from its rays, clipped to the model's
    ``roi``) with its own seed, on the training device.
    """

    def __init__(self, loss: LossSection, roi):
        self.loss = loss
        self.roi = roi

    def __call__(self, samples: list, seeds: list, device: torch.device):
        # Straight from the (pinned) window tensors to the device, then packed there; the rays of
        # all windows are clipped at once (the clip is per ray) and drawn from window by window.
        points = [s["points"].to(device, non_blocking=True) for s in samples]
        points_batch = [torch.full((len(p),), b, dtype=torch.int64, device=device) for b, p in enumerate(points)]
        rays = {k: torch.cat([s[k].to(device, non_blocking=True) for s in samples]) for k in RAY_KEYS}
        rays["rays_origin"], rays["rays_point"], rays["rays_pos_mask"] = clip_rays_to_roi(
            rays["rays_origin"], rays["rays_point"], rays["rays_pos_mask"], self.roi)
        sizes = [len(s["rays_origin"]) for s in samples]
        per_window = zip(*(rays[k].split(sizes) for k in RAY_KEYS))
        drawn = [pseudo_labels(dict(zip(RAY_KEYS, window_rays)), self.loss.n_pos, self.loss.n_neg,
                               delta=self.loss.delta, seed=seed, mode=self.loss.mode)
                 for window_rays, seed in zip(per_window, seeds)]                  # [1, N, 4], [1, N] each
        inputs = {"points": torch.cat(points), "points_batch": torch.cat(points_batch),
                  "batch_size": len(samples), "queries": torch.cat([q for q, _ in drawn])}
        return inputs, torch.cat([y for _, y in drawn])


def pseudo_label_objective(cfg: TrainConfig, model, dataset):
    """UnO's BCE on pseudo-labels drawn along the rays (``loss.mode`` balanced or unbalanced): (make_batch,
    None: the trainer's BCE)."""
    return PseudoLabelBatch(cfg.loss, (model.cfg.x_range, model.cfg.y_range)), None


def ray_objective(cfg: TrainConfig, model, dataset):
    """A ray-objective baseline (``loss.mode`` depth_rendering or free_space_rendering): (make_batch, objective)."""
    renderer = RendererConfig.preset(cfg.model.preset)
    make_batch = RayObjectiveBatch(renderer, (model.cfg.x_range, model.cfg.y_range),
                                   EVAL_HORIZONS_S[cfg.data.dataset], sweep_period_s(dataset))
    return make_batch, RayObjective(cfg.loss.mode, renderer)


LOSS_MODES = Registry("loss mode", {"balanced": pseudo_label_objective, "unbalanced": pseudo_label_objective,
                                    "depth_rendering": ray_objective, "free_space_rendering": ray_objective})
"""``loss.mode`` -> ``(cfg, model, dataset) -> (make_batch, objective or None)``."""


def build_trainer(cfg: TrainConfig, dist_info: Optional[DistInfo] = None, resume: bool = False) -> Trainer:
    """The trainer of ``cfg`` (``resume``: from the run folder's checkpoint), its model seeded first."""
    check_validation(cfg)  # before any data is built
    seed_everything(cfg.run.seed)  # before the model: its initialisation is part of the run
    model = build_model(cfg.model)
    dataset = build_dataset(cfg.data, cfg.run.seed)
    if isinstance(model, Occ4D):  # the 4D-Occ-style model learns by rendering its rays, whatever loss.mode says
        make_batch, objective = RenderRayBatch(model.cfg), None
    else:
        make_batch, objective = LOSS_MODES.get(cfg.loss.mode, "config key 'loss.mode'")(cfg, model, dataset)
    return Trainer(cfg, model, dataset, make_batch, dist_info=dist_info, resume=resume, objective=objective,
                   validator=held_out_objective(cfg))


def check_validation(cfg: TrainConfig) -> None:
    """ValueError naming the config key when the held-out objective's settings cannot work."""
    if cfg.run.validation_windows < 0:
        raise ValueError(f"config key 'run.validation_windows' must be >= 0 (0: off), got {cfg.run.validation_windows}")
    if cfg.run.validation_windows and cfg.data.dataset != "synthetic" and not cfg.run.validation_root:
        raise ValueError(f"config key 'run.validation_root' must name a {cfg.data.dataset} validation split "
                         f"when run.validation_windows is set")


def held_out_objective(cfg: TrainConfig) -> Optional[HeldOutObjective]:
    """The run's held-out objective (``run.validation_windows`` windows of the validation logs or folder), or
    None when ``run.validation_windows`` is 0; ``check_validation`` has passed (``build_trainer`` runs it first)."""
    run = cfg.run
    if run.validation_windows == 0:
        return None
    if cfg.data.dataset == "synthetic":
        section = dataclasses.replace(cfg.data, options={**cfg.data.options, "logs": run.validation_logs})
        data = build_dataset(section, run.seed + VALIDATION_SEED_OFFSET)
    else:
        data = build_dataset(dataclasses.replace(cfg.data, root=run.validation_root), run.seed)
    if len(data) == 0:
        raise ValueError("the validation data of run.validation_windows has no complete window")
    picks = spread_indices(len(data), min(run.validation_windows, len(data)))
    return HeldOutObjective([data[i] for i in picks], seed=run.seed + VALIDATION_SEED_OFFSET)
