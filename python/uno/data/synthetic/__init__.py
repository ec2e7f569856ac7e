"""The synthetic driving world, the default dataset (see :mod:`.world`)."""

from uno.data.synthetic.agents import CLASS_NAMES
from uno.data.synthetic.config import LidarConfig, SyntheticConfig, WorldConfig
from uno.data.synthetic.dataset import SyntheticDataset
from uno.data.synthetic.world import SyntheticWorld

__all__ = ["CLASS_NAMES", "LidarConfig", "SyntheticConfig", "SyntheticDataset", "SyntheticWorld",
           "WorldConfig"]
