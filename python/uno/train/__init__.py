"""uno.train: the paper's optimizer and schedule, the BCE objective, the loss modes' batches, DDP and the
training loop (``trainer``), and BEV fine-tuning (``bev``). Configs, checkpoints and builders live below, in
``uno.loading``."""

from uno.train.build import LOSS_MODES, build_trainer
from uno.train.distributed import DistInfo, init_distributed, shutdown_distributed
from uno.train.losses import class_hits, occupancy_bce
from uno.train.schedule import lr_at, make_optimizer, make_scheduler
from uno.train.trainer import Trainer, seed_everything

__all__ = [
    "DistInfo", "LOSS_MODES", "Trainer", "build_trainer", "class_hits", "init_distributed", "lr_at",
    "make_optimizer", "make_scheduler", "occupancy_bce", "seed_everything", "shutdown_distributed",
]
