"""The name-to-builder tables of the things a config names: model architectures, BEV heads and datasets.

Configs (``uno.loading.config``) check names against these tables, builders (``uno.loading.build``) call
them, and the CLI offers their names. Adding an architecture, a head or a dataset adapter is one entry here.
"""

from typing import Optional

import torch

from uno.data import av2, kitti, nuscenes
from uno.data.synthetic import SyntheticConfig, SyntheticDataset
from uno.data.windows import WindowConfig
from uno.model import ModelConfig, UnO
from uno.model.bev_head import BevUnO, ImplicitO
from uno.model.mp3 import MP3
from uno.model.occ4d import Occ4D, Occ4DConfig
from uno.registry import Registry, replace_nested


def build_uno(preset: str, overrides: dict) -> torch.nn.Module:
    """UnO of ``ModelConfig`` preset ``preset`` with fields ``overrides``."""
    return UnO(replace_nested(ModelConfig.preset(preset), overrides))


def build_occ4d(preset: str, overrides: dict) -> torch.nn.Module:
    """The 4D-Occ-style baseline of ``Occ4DConfig`` preset ``preset`` with fields ``overrides``."""
    return Occ4D(replace_nested(Occ4DConfig.preset(preset), overrides))


ARCHITECTURES = Registry("architecture", {"uno": build_uno, "4docc": build_occ4d})
"""``model.architecture`` -> ``(preset, overrides) -> model``."""


def synthetic_dataset(root: str, options: dict, seed: int, workers: int):
    """Synthetic logs generated from ``seed``: ``options`` holds a ``preset`` and fields of ``SyntheticConfig``
    (nested: ``{"window": {"horizon_s": 3.0}}``); a cached world is rendered once, up front."""
    options = dict(options)
    base = SyntheticConfig.preset(options.pop("preset", "paper"))
    dataset = SyntheticDataset(replace_nested(base, {**options, "seed": seed}))
    if dataset.config.cache_dir:
        dataset.fill_cache(workers=max(1, workers))
    return dataset


def _adapter(name: str, cls):
    def build(root: str, options: dict, seed: int, workers: int):
        if not root:
            raise ValueError(f"config key 'data.root' must name the {name} folder")
        options = dict(options)
        window = WindowConfig.preset(name, **options.pop("window", {}))
        return cls(root, cfg=window, **options)
    build.__doc__ = f"The {name} windows under ``root``: ``options`` holds ``window`` (WindowConfig fields) and " \
                    f"``{cls.__name__}``'s other arguments."
    return build


DATASETS = Registry("dataset", {"synthetic": synthetic_dataset,
                                "av2": _adapter("av2", av2.Av2Dataset),
                                "kitti": _adapter("kitti", kitti.KittiDataset),
                                "nuscenes": _adapter("nuscenes", nuscenes.NuScenesDataset)})
"""``data.dataset`` -> ``(root, options, seed, workers) -> window dataset``."""


def bev_on_uno(mcfg: ModelConfig, bev, classes: int, uno: Optional[UnO]) -> torch.nn.Module:
    """UnO + psi (paper §3.3): from the pre-trained ``uno`` when given, else freshly initialised."""
    if uno is not None:
        return BevUnO.from_uno(uno, classes, bev.trainable, bev.psi_init)
    return BevUnO(mcfg, classes, bev.trainable, bev.psi_init)


def implicito(mcfg: ModelConfig, bev, classes: int, uno: Optional[UnO]) -> torch.nn.Module:
    """The ImplicitO baseline, trained from scratch."""
    return ImplicitO(mcfg, classes)


def mp3(mcfg: ModelConfig, bev, classes: int, uno: Optional[UnO]) -> torch.nn.Module:
    """The MP3 baseline, trained from scratch."""
    return MP3(mcfg, classes, bev.horizon, bev.mp3_time_step, bev.mp3_upsample)


BEV_HEADS = Registry("BEV head", {"bev": bev_on_uno, "implicito": implicito, "mp3": mp3})
"""``bev.head`` -> ``(ModelConfig, BevSection, classes, pre-trained UnO or None) -> BEV model``."""
