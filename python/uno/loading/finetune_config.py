"""Configuration of BEV semantic occupancy training (``uno finetune``, paper §3.3): the sections of a
training config (``model``, ``data``, ``optim``, ``run``) and ``bev`` (:class:`BevSection`), read from
``uno/configs/bev/<name>.yaml`` or a YAML path, with ``section.key=value`` overrides.
"""

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence

import yaml

from uno.data.bev_labels import DEFAULT_CLASSES
from uno.loading.config import DataSection, ModelSection, OptimSection, RunSection, apply_override, from_dict
from uno.loading.registries import BEV_HEADS

TRAINABLE = ("all", "decoder", "head")  # bev.trainable: what of UnO + psi trains


@dataclass
class BevSection:
    """What the BEV stage trains and on which labels (module docstring)."""

    head: str = "bev"  # bev: UnO + psi (from a checkpoint) | implicito | mp3 (from scratch)
    trainable: str = "all"  # all | decoder (the paper's "UnO frozen": encoder frozen) | head (psi only)
    classes: list = field(default_factory=lambda: list(DEFAULT_CLASSES))  # group names (bev_labels)
    class_groups: dict = field(default_factory=dict)  # extra groups {name: [categories]} for `classes`
    labels: int = 0  # label budget: labelled training windows; 0 = all of them
    subset_seed: int = 0
    region: float = 40.0  # half side of the square BEV region around the ego, metres (paper: 80 m x 80 m)
    horizon: float = 3.0  # future seconds the queries cover
    queries: int = 100_000  # training queries per window and step
    psi_init: float = 1.0  # metres: the learned z of head bev starts at road-user height
    val_logs: int = 2  # synthetic validation logs
    val_root: str = ""  # real data: the labelled validation split
    val_windows: int = 16  # validation windows (spread over the split)
    val_queries: int = 32_768  # fixed validation queries per window
    patience: int = 5  # validation checks without improvement before stopping
    min_delta: float = 0.0  # an improvement must lower the validation loss by more than this
    mp3_time_step: float = 0.5  # s between MP3's decoded occupancy steps
    mp3_upsample: int = 2  # MP3's output grid: Z upsampled this many times
    eval_grid: str = "main"  # the evaluation grid `uno eval-bev` uses by default (uno.jobs.eval_bev)
    eval_logs: int = 4  # synthetic held-out logs `uno eval-bev` scores


@dataclass
class FinetuneConfig:
    """A BEV run: the sections of a training config (without ``loss``) and ``bev``."""

    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    run: RunSection = field(default_factory=RunSection)
    bev: BevSection = field(default_factory=BevSection)

    def __post_init__(self):
        b = self.bev
        checks = {"head": (b.head, tuple(BEV_HEADS)), "trainable": (b.trainable, TRAINABLE)}
        for key, (value, allowed) in checks.items():
            if value not in allowed:
                raise ValueError(f"config key 'bev.{key}' must be one of {allowed}, got {value!r}")
        for key in ("queries", "val_windows", "val_queries", "patience", "val_logs", "eval_logs", "mp3_upsample"):
            if getattr(b, key) < 1:
                raise ValueError(f"config key 'bev.{key}' must be >= 1, got {getattr(b, key)!r}")
        if b.labels < 0:
            raise ValueError(f"config key 'bev.labels' must be >= 0 (0: all labelled frames), got {b.labels}")
        for key in ("region", "horizon", "mp3_time_step"):
            if not getattr(b, key) > 0:
                raise ValueError(f"config key 'bev.{key}' must be > 0, got {getattr(b, key)!r}")
        if b.head != "bev" and b.trainable != "all":
            raise ValueError(f"config key 'bev.trainable' is {b.trainable!r}, but head {b.head!r} trains from "
                             f"scratch: only 'all' makes sense")

    def to_dict(self) -> dict:
        """The config as nested plain dicts (as the YAML reads)."""
        return dataclasses.asdict(self)


def finetune_config_names() -> list:
    """Names of the fine-tuning configs shipped in ``uno/configs/bev/``."""
    return sorted(p.name[:-5] for p in (resources.files("uno.configs") / "bev").iterdir()
                  if p.name.endswith(".yaml"))


def load_finetune_config(name_or_path: str, overrides: Sequence[str] = ()) -> FinetuneConfig:
    """A shipped fine-tuning config by name (``small``, ``paper``) or a YAML path, with overrides."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"config file '{path}' does not exist")
        text = path.read_text()
    else:
        shipped = resources.files("uno.configs") / "bev" / f"{name_or_path}.yaml"
        if not shipped.is_file():
            raise ValueError(f"unknown fine-tuning config '{name_or_path}': give a YAML path or one of "
                             f"{finetune_config_names()}")
        text = shipped.read_text()
    tree = yaml.safe_load(text) or {}
    for item in overrides:
        apply_override(tree, item)
    return from_dict(FinetuneConfig, tree, "")


def config_from_checkpoint(state: dict, where: str) -> FinetuneConfig:
    """The fine-tuning config of a checkpoint already read; ValueError naming ``where`` when it is not one."""
    if "bev" not in state["config"]:
        raise ValueError(f"checkpoint '{where}' is not a BEV fine-tuning checkpoint (no 'bev' config section): "
                         f"give the checkpoint.pt that `uno finetune` wrote")
    return from_dict(FinetuneConfig, state["config"], "")
