"""uno.loading: what training and evaluation share below them: configs (``config``, ``finetune_config``),
the checkpoint format (``checkpoint``), the name-to-builder tables (``registries``), building models and
datasets from configs (``build``), reading a trained model from any file it is saved in (``models``) and
the device choice (``device``).
"""

from uno.loading.build import build_dataset, build_model
from uno.loading.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from uno.loading.config import TrainConfig, load_config, preset_names
from uno.loading.device import pick_device
from uno.loading.models import WorldModel, load_bev_model, load_model, load_world_config, load_world_model

__all__ = [
    "CheckpointError", "TrainConfig", "WorldModel", "build_dataset", "build_model", "load_bev_model",
    "load_checkpoint", "load_config", "load_model", "load_world_config", "load_world_model", "pick_device",
    "preset_names",
    "save_checkpoint",
]
