"""What the jobs share: the held-out split's seeds, the world models of the benchmark and the loss mode each
trains with, and the training config of a model file as an evaluation reads it."""

import dataclasses
from pathlib import Path
from typing import Optional, Sequence, Union

from uno.loading.config import DataSection, TrainConfig, apply_override, from_dict
from uno.loading.models import load_world_config

HELD_OUT_SEED_OFFSET = 10_000  # held-out synthetic logs: seeds training seed + 10 000 + i, which no training log uses
RAYTRACING_VOXEL = 0.2  # metres: the RayTracing baseline's voxel
BASELINES = ("Unbalanced UnO", "Free-Space-Rendering", "Depth-Rendering")
LOSS_MODE = {"UnO": "balanced", "Unbalanced UnO": "unbalanced", "Free-Space-Rendering": "free_space_rendering",
             "Depth-Rendering": "depth_rendering"}  # each world model's `uno train` loss.mode
BASELINE_FOLDER = {"Unbalanced UnO": "unbalanced_uno", "Free-Space-Rendering": "free_space_rendering",
                   "Depth-Rendering": "depth_rendering"}


def eval_config(checkpoint: Union[str, Path], overrides: Sequence[str] = ()) -> TrainConfig:
    """The training config of a world model file (checkpoint or weights, ``load_world_config``) with
    ``overrides`` of its data or run sections (``with_overrides``)."""
    return with_overrides(load_world_config(checkpoint), overrides, checkpoint)


def with_overrides(config: TrainConfig, overrides: Sequence[str], checkpoint) -> TrainConfig:
    """``config`` (of the world model file ``checkpoint``) with ``overrides`` of its data or run sections; an
    override of ``model.*`` is refused (the model is the file's)."""
    tree = config.to_dict()
    for item in overrides:
        if item.startswith("model."):
            raise ValueError(f"override '{item}': the model is the checkpoint's ({checkpoint}); overrides may "
                             f"not change it")
        apply_override(tree, item)
    return from_dict(TrainConfig, tree, "")


def held_out_data(cfg: TrainConfig, data: Optional[DataSection] = None) -> DataSection:
    """``data`` (default ``cfg.data``) as the synthetic held-out split reads it: ``cfg.run.held_out_logs`` logs when
    that is set, else as many as the training data's."""
    data = data or cfg.data
    if data.dataset != "synthetic" or cfg.run.held_out_logs <= 0:
        return data
    return dataclasses.replace(data, options={**data.options, "logs": cfg.run.held_out_logs})


def held_out_seed(cfg: TrainConfig, seed: Optional[int] = None) -> int:
    """The seed of the first synthetic held-out log: ``seed`` when given (``--held-out-seed``: logs nobody
    tuned on), else the training seed + ``HELD_OUT_SEED_OFFSET``; ValueError for real data, whose held-out
    split is a folder (``eval_root``)."""
    if cfg.data.dataset != "synthetic":
        if seed is not None:
            raise ValueError(f"argument 'held_out_seed' picks synthetic logs; for {cfg.data.dataset} give eval_root")
        return cfg.run.seed
    return cfg.run.seed + HELD_OUT_SEED_OFFSET if seed is None else seed
