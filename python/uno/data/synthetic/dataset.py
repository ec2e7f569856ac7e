"""The default dataset: windows over several synthetic logs, with exact ground truth per window."""

import dataclasses
import multiprocessing
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from uno.data.synthetic.agents import CLASS_NAMES
from uno.data.synthetic.cache import SweepCache, world_key
from uno.data.synthetic.config import SyntheticConfig
from uno.data.synthetic.world import SyntheticWorld
from uno.data.windows import WindowDataset


class SyntheticDataset(WindowDataset):
    """Windows of ``config.logs`` synthetic logs (seeds ``config.seed + i``).

    ``occupancy(index, queries)`` and ``moving_mask(index, queries)`` answer for queries [N, 4]
    (x, y, z, t) in window ``index``'s ego frame at t' (t relative to t').
    """

    class_names = CLASS_NAMES

    def __init__(self, config: Optional[SyntheticConfig] = None):
        self.config = config or SyntheticConfig()
        self.worlds = [SyntheticWorld(self.config.seed + i, self.config) for i in range(self.config.logs)]
        super().__init__([w.log() for w in self.worlds], self.config.window)

    def fill_cache(self, workers: int = 1, progress: bool = True) -> None:
        """Renders every sweep that ``config.cache_dir`` lacks, with ``workers`` processes, so that
        training reads windows instead of rendering them (:func:`fill_cache`)."""
        fill_cache(self.config, workers, progress)

    def _to_world(self, index: int, queries):
        q = queries.detach().cpu().double().numpy() if torch.is_tensor(queries) else np.asarray(queries, np.float64)
        if q.ndim != 2 or q.shape[1] != 4:
            raise ValueError(f"SyntheticDataset: argument 'queries' must be [N, 4], got shape {q.shape}")
        li, ref = self.index[index]
        T = self.reference_pose(index)
        t_ref = self.logs[li].sweep_timestamps_ns[ref] / 1e9
        return self.worlds[li], q[:, :3] @ T[:3, :3].T + T[:3, 3], q[:, 3] + t_ref

    @staticmethod
    def _like(mask: np.ndarray, queries):
        return torch.from_numpy(mask).to(queries.device) if torch.is_tensor(queries) else mask

    def occupancy(self, index: int, queries):
        """bool [N]: is each query occupied (exact oracle)."""
        world, xyz, t = self._to_world(index, queries)
        return self._like(world.occupancy(xyz, t), queries)

    def moving_mask(self, index: int, queries):
        """bool [N]: is each query inside the box of a moving agent at its time."""
        world, xyz, t = self._to_world(index, queries)
        return self._like(world.moving(xyz, t), queries)


def _render_chunk(task) -> int:
    """Renders (or finds) sweeps [start, stop) of world ``seed`` into the cache; returns the count."""
    seed, config, start, stop = task
    world = SyntheticWorld(seed, dataclasses.replace(config, cache_sweeps=False))
    for k in range(start, min(stop, world.n_sweeps)):
        world.sweep(k)
    return min(stop, world.n_sweeps) - start


def fill_cache(config: SyntheticConfig, workers: int = 1, progress: bool = True) -> None:
    """Renders every sweep of ``config``'s logs that ``config.cache_dir`` lacks, with ``workers``
    processes (each world's missing sweeps are cut into chunks; a chunk builds its world once)."""
    if not config.cache_dir:
        raise ValueError("synthetic cache fill: field 'cache_dir' of the SyntheticConfig is not set")
    n_sweeps = SyntheticWorld(config.seed, dataclasses.replace(config, cache_sweeps=False)).n_sweeps
    tasks = []
    for seed in range(config.seed, config.seed + config.logs):
        cache = SweepCache(config.cache_dir, world_key(seed, config.world, config.lidar))
        missing = [k for k in range(n_sweeps) if not cache.has(k)]
        chunk = max(1, -(-len(missing) * config.logs // (4 * max(1, workers))))
        tasks += [(seed, config, missing[j], missing[min(j + chunk, len(missing)) - 1] + 1)
                  for j in range(0, len(missing), chunk)]
    if not tasks:
        return
    bar = tqdm(total=sum(stop - start for _, _, start, stop in tasks), desc="render synthetic sweeps",
               unit="sweep", disable=not progress)
    if workers <= 1:
        for task in tasks:
            bar.update(_render_chunk(task))
    else:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for n in pool.imap_unordered(_render_chunk, tasks):
                bar.update(n)
    bar.close()
