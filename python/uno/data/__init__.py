"""uno.data: the LiDAR log model, dataset adapters, the synthetic world, windows and pseudo-labels.

Nothing is loaded at import time; adapters read files when a dataset or log is made.
"""

from uno.data.av2 import AV2_CATEGORIES, Av2Dataset, load_av2_log
from uno.data.kitti import KittiDataset, load_kitti_sequence
from uno.data.log import Boxes, Log, PoseTrajectory, Sweep, make_sweep
from uno.data.nuscenes import NuScenesDataset, NuScenesTables
from uno.data.pseudo_labels import pseudo_labels
from uno.data.stats import scene_statistics
from uno.data.synthetic import LidarConfig, SyntheticConfig, SyntheticDataset, SyntheticWorld, WorldConfig
from uno.data.windows import WindowConfig, WindowDataset, build_window, collate_windows

__all__ = [
    "AV2_CATEGORIES", "Av2Dataset", "Boxes", "KittiDataset", "LidarConfig", "Log", "NuScenesDataset",
    "NuScenesTables", "PoseTrajectory", "Sweep", "SyntheticConfig", "SyntheticDataset", "SyntheticWorld",
    "WindowConfig", "WindowDataset", "WorldConfig", "build_window", "collate_windows", "load_av2_log",
    "load_kitti_sequence", "make_sweep", "pseudo_labels", "scene_statistics",
]
