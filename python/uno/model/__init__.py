"""The UnO model: LiDAR encoder to a BEV map Z and the implicit 4D occupancy decoder (paper appendix)."""

from uno.model.config import ModelConfig
from uno.model.uno import UnO, parameter_counts

__all__ = ["ModelConfig", "UnO", "parameter_counts"]
