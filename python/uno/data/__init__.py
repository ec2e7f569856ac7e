"""uno.data: the LiDAR log model, dataset adapters, the synthetic world, windows and pseudo-labels.

Nothing is loaded at import time; adapters read files when a dataset or log is made.
"""

from .av2 import AV2_CATEGORIES, Av2Dataset, load_av2_log
from .kitti import KittiDataset, load_kitti_sequence
from .log import Boxes, Log, PoseTrajectory, Sweep, make_sweep
from .nuscenes import NuScenesDataset, NuScenesTables
from .pseudo_labels import pseudo_labels
from .stats import scene_statistics
from .synthetic import LidarConfig, SyntheticConfig, SyntheticDataset, SyntheticWorld, WorldConfig
from .windows import WindowConfig, WindowDataset, build_window, collate_windows

__all__ = [
    "AV2_CATEGORIES", "Av2Dataset", "Boxes", "KittiDataset", "LidarConfig", "Log", "NuScenesDataset",
    "NuScenesTables", "PoseTrajectory", "Sweep", "SyntheticConfig", "SyntheticDataset", "SyntheticWorld",
    "WindowConfig", "WindowDataset", "WorldConfig", "build_window", "collate_windows", "load_av2_log",
    "load_kitti_sequence", "make_sweep", "pseudo_labels", "scene_statistics",
]
