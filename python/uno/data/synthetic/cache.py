"""Storage of rendered synthetic sweeps: each sweep of a world is rendered once, then read back by
every later run and DataLoader worker (rendering is most of a window's cost at the paper rig).

Layout: ``<root>/<key>/sweep_<k>.npz`` with the sweep's points, offsets, sensors, ray origins and hit
labels, where ``key`` hashes the world's seed, its configuration, the rig and :data:`FORMAT`, so a
changed world never reads stale sweeps. Files are written to a temporary name and renamed, so
concurrent writers and killed runs leave only whole files.
"""

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from uno.data.log import Sweep

FORMAT = 1  # bump when the renderer or the stored arrays change


def world_key(seed: int, world_config, lidar_config) -> str:
    """Hex digest naming one world and rig (seed, both configurations, the file format)."""
    text = json.dumps([FORMAT, int(seed), dataclasses.asdict(world_config), dataclasses.asdict(lidar_config)],
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class SweepCache:
    """Rendered sweeps of one world under ``root``: ``load(k)`` or None, ``store(k, sweep, labels)``."""

    def __init__(self, root, key: str):
        self.folder = Path(os.path.expanduser(str(root))) / key

    def has(self, k: int) -> bool:
        """Whether sweep k has a file here (readable or not)."""
        return self._path(k).exists()

    def _path(self, k: int) -> Path:
        return self.folder / f"sweep_{k:05d}.npz"

    def load(self, k: int) -> Optional[Tuple[Sweep, np.ndarray]]:
        """(Sweep with origins, hit labels [N]) of sweep k, or None when it is not stored (or the file
        is unreadable, in which case it is rendered and written again)."""
        path = self._path(k)
        if not path.exists():
            return None
        try:
            with np.load(path) as f:
                arrays = {name: f[name] for name in ("timestamp_ns", "points", "offset_s", "sensor",
                                                     "origins", "labels", "dropped")}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
            return None
        sweep = Sweep(int(arrays["timestamp_ns"]), arrays["points"], arrays["offset_s"],
                      arrays["sensor"].astype(np.int64), int(arrays["dropped"]), origins=arrays["origins"])
        return sweep, arrays["labels"].astype(np.int64)

    def store(self, k: int, sweep: Sweep, labels: np.ndarray) -> None:
        """Writes sweep k atomically (temporary file in the same folder, then rename)."""
        if sweep.origins is None:
            raise ValueError("SweepCache.store: argument 'sweep' must carry its ray origins")
        self.folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=f".sweep_{k:05d}.", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, timestamp_ns=np.int64(sweep.timestamp_ns), points=sweep.points,
                         offset_s=sweep.offset_s, sensor=sweep.sensor.astype(np.int8),
                         origins=sweep.origins, labels=labels.astype(np.int32),
                         dropped=np.int64(sweep.dropped))
            os.replace(tmp, self._path(k))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
