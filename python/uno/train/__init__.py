"""uno.train: configs, the paper's optimizer and schedule, the BCE objective, checkpoints, DDP and
the training loop.
"""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig, load_config, preset_names
from .distributed import DistInfo, init_distributed, shutdown_distributed
from .losses import class_hits, occupancy_bce
from .schedule import lr_at, make_optimizer, make_scheduler
from .trainer import Trainer, seed_everything

__all__ = [
    "CheckpointError", "DistInfo", "TrainConfig", "Trainer", "class_hits", "init_distributed",
    "shutdown_distributed",
    "load_checkpoint", "load_config", "lr_at", "make_optimizer", "make_scheduler", "occupancy_bce",
    "preset_names", "save_checkpoint", "seed_everything",
]
