"""Binary point files shared by the adapters."""

from pathlib import Path

import numpy as np


def read_float32_records(path, width: int, what: str) -> np.ndarray:
    """float32 [N, width] records of a headerless binary file (KITTI .bin, nuScenes .pcd.bin);
    errors name the file when it is missing or truncated."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % width:
        raise ValueError(f"{path}: truncated {what} ({path.stat().st_size} bytes is not a multiple "
                         f"of {4 * width})")
    return raw.reshape(-1, width)
