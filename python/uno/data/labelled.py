"""Labelled windows for BEV semantic occupancy (paper §3.3): a window dataset's windows with the box tracks
that label BEV queries, the classes they are grouped into, and nested label budgets."""

import math
from typing import Dict, List, Sequence

import numpy as np
import torch

from uno.data.bev_labels import annotation_tracks, resolve_classes, synthetic_tracks
from uno.data.windows import history_points, window_sweeps

REACH_MARGIN_M = 60.0  # an agent inside the square at some time is that close at a trajectory knot


def class_list(classes: Sequence[str], class_groups: Dict[str, list], dataset, dataset_name: str) -> tuple:
    """(class names, category -> class [n categories]) on ``dataset`` (of kind ``dataset_name``) of the
    ``classes`` (config key ``bev.classes``): built-in group names, or all of them defined in ``class_groups``
    ({name: [categories]}, ``bev.class_groups``)."""
    groups = {name: class_groups[name] for name in classes if name in class_groups}
    if groups and len(groups) != len(classes):
        raise ValueError(f"config key 'bev.classes' {list(classes)} mixes groups of 'bev.class_groups' with "
                         f"built-in ones: define all of them in 'bev.class_groups'")
    return resolve_classes(groups or list(classes), dataset.class_names, dataset_name)


class LabelledWindows(torch.utils.data.Dataset):
    """Windows ``indices`` of a window dataset as BEV samples for queries within ``half`` metres of the ego
    (x and y) and ``horizon`` seconds: ``points`` [P, 4] (the history sweeps only), ``bev_tracks``
    (:class:`BoxTracks`, classes by ``group``) and ``meta``."""

    def __init__(self, dataset, indices: Sequence[int], group: np.ndarray, horizon: float, half: float):
        self.dataset, self.indices, self.group, self.horizon = dataset, list(indices), group, horizon
        # Synthetic agents that cannot reach the square of half side ``half`` within the horizon are left out.
        self.reach = half * math.sqrt(2) + REACH_MARGIN_M
        for log in dataset.logs:
            if log.boxes is None:
                raise ValueError(f"log {log.log_id} has no box annotations: BEV labels need annotated logs "
                                 f"(AV2: the Sensor dataset, whose logs have annotations.feather)")

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, j: int) -> Dict:
        i = self.indices[j]
        li, ref = self.dataset.index[i]
        log = self.dataset.logs[li]
        history, _ = window_sweeps(log.sweep_timestamps_ns, ref, self.dataset.cfg)
        worlds = getattr(self.dataset, "worlds", None)
        tracks = (synthetic_tracks(worlds[li], log, ref, self.horizon, self.group, self.reach) if worlds is not None
                  else annotation_tracks(log, ref, self.horizon, self.group))
        return {"points": history_points(log, ref, history), "bev_tracks": tracks,
                "meta": {"dataset": log.dataset, "log_id": log.log_id, "index": i,
                         "timestamp_ns": int(log.sweep_timestamps_ns[ref])}}


def budget_indices(available: int, budget: int, seed: int) -> List[int]:
    """The first ``budget`` windows (0: all) of a permutation of ``available`` fixed by ``seed``: nested."""
    if budget > available:
        raise ValueError(f"label budget {budget} is larger than the {available} labelled training frames "
                         f"available (use --labels all, or more data)")
    order = np.random.default_rng(seed).permutation(available)
    return [int(i) for i in order[:budget or available]]
