"""The synthetic driving world, the default dataset (see :mod:`.world`)."""

from .agents import CLASS_NAMES
from .config import LidarConfig, SyntheticConfig, WorldConfig
from .dataset import SyntheticDataset
from .world import SyntheticWorld

__all__ = ["CLASS_NAMES", "LidarConfig", "SyntheticConfig", "SyntheticDataset", "SyntheticWorld",
           "WorldConfig"]
