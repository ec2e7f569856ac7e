"""From config sections to the real parts: world models, BEV models and datasets of windows, each through its
registry (``uno.loading.registries``)."""

import dataclasses
import json
from typing import Optional

import torch

from uno.loading.config import DataSection, ModelSection
from uno.loading.finetune_config import FinetuneConfig
from uno.loading.registries import ARCHITECTURES, BEV_HEADS, DATASETS
from uno.model import ModelConfig
from uno.registry import replace_nested


def build_model(section: ModelSection) -> torch.nn.Module:
    """The world model of ``section``: its architecture's preset with the section's overrides."""
    return ARCHITECTURES.get(section.architecture, "config key 'model.architecture'")(section.preset,
                                                                                      section.overrides)


def model_config(section: ModelSection) -> ModelConfig:
    """The UnO ``ModelConfig`` of ``section`` (its preset with the overrides)."""
    return replace_nested(ModelConfig.preset(section.preset), section.overrides)


def build_dataset(section: DataSection, seed: int) -> torch.utils.data.Dataset:
    """The dataset of windows named by ``section``; synthetic logs are generated from ``seed``.

    ``section.options`` holds fields of the dataset's config: for the synthetic world a ``preset``
    and fields of ``SyntheticConfig`` (nested: ``{"window": {"horizon_s": 3.0}}``); for real data a
    ``window`` mapping of ``WindowConfig`` fields and the adapter's other arguments.
    """
    build = DATASETS.get(section.dataset, "config key 'data.dataset'")
    return build(section.root, section.options, seed, section.num_workers)


def cached_dataset(cache: Optional[dict], section: DataSection, seed: int):
    """``build_dataset(section, seed)``, kept in ``cache`` (a dict, or None for no cache)."""
    if cache is None:
        return build_dataset(section, seed)
    key = json.dumps([dataclasses.asdict(section), seed], sort_keys=True)
    if key not in cache:
        cache[key] = build_dataset(section, seed)
    return cache[key]


def build_bev_model(cfg: FinetuneConfig, classes: int, uno=None) -> torch.nn.Module:
    """The BEV model of ``cfg.bev.head``; head ``bev`` starts from the pre-trained ``uno`` when given."""
    return BEV_HEADS.get(cfg.bev.head, "config key 'bev.head'")(model_config(cfg.model), cfg.bev, classes, uno)


def check_region(cfg: FinetuneConfig, half: float, what: str) -> None:
    """A square of half side ``half`` around the ego must lie in the model's ROI."""
    m = model_config(cfg.model)
    if not (m.x_range[0] <= -half and half <= m.x_range[1] and m.y_range[0] <= -half and half <= m.y_range[1]):
        raise ValueError(f"{what} ({2 * half:g} m x {2 * half:g} m around the ego) is not inside the model's "
                         f"region x {m.x_range}, y {m.y_range} (model preset {cfg.model.preset!r})")
