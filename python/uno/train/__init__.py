"""uno.train: configs, the paper's optimizer and schedule, the BCE objective, checkpoints, DDP and
the training loop.
"""

from .build import build_model, build_trainer, load_model
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig, load_config, preset_names
from .distributed import DistInfo, init_distributed, shutdown_distributed
from .losses import class_hits, occupancy_bce
from .schedule import lr_at, make_optimizer, make_scheduler
from .trainer import Trainer, seed_everything

__all__ = [
    "CheckpointError", "DistInfo", "TrainConfig", "Trainer", "build_model", "build_trainer",
    "class_hits", "init_distributed", "load_checkpoint", "load_config", "load_model", "lr_at",
    "make_optimizer", "make_scheduler", "occupancy_bce", "preset_names", "save_checkpoint",
    "seed_everything", "shutdown_distributed",
]
