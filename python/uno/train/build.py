"""From a :class:`TrainConfig` to the real parts: the UnO model, the dataset of windows, the
pseudo-labelled batches, and a ready :class:`Trainer`; and back from a checkpoint to a model.
"""

import dataclasses
from pathlib import Path
from typing import Optional, Union

import torch

from uno.data.pseudo_labels import RAY_KEYS, pseudo_labels
from uno.data.rays import clip_rays_to_roi
from uno.model.renderer import RAY_OBJECTIVES, RendererConfig

from .checkpoint import load_checkpoint
from .config import DataSection, LossSection, ModelSection, TrainConfig, from_dict
from .distributed import DistInfo
from .trainer import Trainer, seed_everything


def build_model(section: ModelSection) -> torch.nn.Module:
    if section.architecture == "4docc":
        from uno.model.occ4d import Occ4D, Occ4DConfig

        return Occ4D(replace_nested(Occ4DConfig.preset(section.preset), section.overrides))
    from uno.model import ModelConfig, UnO

    return UnO(replace_nested(ModelConfig.preset(section.preset), section.overrides))


def build_dataset(section: DataSection, seed: int) -> torch.utils.data.Dataset:
    """The dataset of windows named by ``section``; synthetic logs are generated from ``seed``.

    ``section.options`` holds fields of the dataset's config: for the synthetic world a ``preset``
    and fields of ``SyntheticConfig`` (nested: ``{"window": {"horizon_s": 3.0}}``); for real data a
    ``window`` mapping of ``WindowConfig`` fields and the adapter's other arguments.
    """
    from uno.data import av2, kitti, nuscenes
    from uno.data.synthetic import SyntheticConfig, SyntheticDataset
    from uno.data.windows import WindowConfig

    options = dict(section.options)
    if section.dataset == "synthetic":
        base = SyntheticConfig.preset(options.pop("preset", "paper"))
        dataset = SyntheticDataset(replace_nested(base, {**options, "seed": seed}))
        if dataset.config.cache_dir:  # render once, up front, with the loader's worker count
            dataset.fill_cache(workers=max(1, section.num_workers))
        return dataset
    if not section.root:
        raise ValueError(f"config key 'data.root' must name the {section.dataset} folder")
    adapters = {"av2": av2.Av2Dataset, "kitti": kitti.KittiDataset, "nuscenes": nuscenes.NuScenesDataset}
    window = WindowConfig.preset(section.dataset, **options.pop("window", {}))
    return adapters[section.dataset](section.root, cfg=window, **options)


def replace_nested(config, overrides: dict):
    """``dataclasses.replace`` that descends into dataclass fields given as mappings."""
    values = {}
    for name, value in overrides.items():
        if not hasattr(config, name):
            raise ValueError(f"{type(config).__name__} has no field '{name}'")
        current = getattr(config, name)
        values[name] = (replace_nested(current, value)
                        if dataclasses.is_dataclass(current) and isinstance(value, dict) else value)
    return dataclasses.replace(config, **values)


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


def build_trainer(cfg: TrainConfig, dist_info: Optional[DistInfo] = None, resume: bool = False) -> Trainer:
    seed_everything(cfg.run.seed)  # before the model: its initialisation is part of the run
    model = build_model(cfg.model)
    dataset = build_dataset(cfg.data, cfg.run.seed)
    objective = None
    if cfg.model.architecture == "4docc":
        from .occ4d_batch import RenderRayBatch

        make_batch = RenderRayBatch(model.cfg)
    elif cfg.loss.mode in RAY_OBJECTIVES:
        from uno.data.rays import sweep_period_s
        from uno.data.windows import EVAL_HORIZONS_S

        from .ray_batch import RayObjective, RayObjectiveBatch

        renderer = RendererConfig.preset(cfg.model.preset)
        make_batch = RayObjectiveBatch(renderer, (model.cfg.x_range, model.cfg.y_range),
                                       EVAL_HORIZONS_S[cfg.data.dataset], sweep_period_s(dataset))
        objective = RayObjective(cfg.loss.mode, renderer)
    else:
        make_batch = PseudoLabelBatch(cfg.loss, (model.cfg.x_range, model.cfg.y_range))
    return Trainer(cfg, model, dataset, make_batch, dist_info=dist_info, resume=resume, objective=objective)


def load_model(checkpoint: Union[str, Path], device: Union[str, torch.device] = "cpu") -> torch.nn.Module:
    """The trained UnO of a training checkpoint, in eval mode on ``device``.

    Query it with ``torch.sigmoid(model(points, points_batch, batch_size, queries))``: occupancy
    probabilities at queries [B, Q, 4] (x, y, z metres in the ego frame, t seconds after the newest
    history sweep) given the history points [P, 4].
    """
    return model_of(load_checkpoint(checkpoint), device)


def model_of(state: dict, device: Union[str, torch.device] = "cpu") -> torch.nn.Module:
    """The model of a checkpoint already read (``load_checkpoint``), in eval mode on ``device``."""
    model = build_model(from_dict(TrainConfig, state["config"], "").model)
    model.load_state_dict(state["model"])
    return model.to(device).eval()
