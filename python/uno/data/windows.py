"""Sample windows of a log: H past sweeps and the future rays, all in the ego frame at t'.

A window dict (torch tensors; metres, seconds relative to the reference time t'):

- ``points`` float32 [P, 4] (x, y, z, t): the H history sweeps, t = sweep time (0, -interval, ...).
- ``rays_origin`` / ``rays_point`` float32 [R, 3]: emitting sensor at each return's emission time
  and the return, for the current sweep (``rays_sweep`` 0) and the future sweeps (1, 2, ...).
- ``rays_time`` float32 [R] emission time; ``rays_pos_mask`` bool [R] (future rays, positives);
  ``rays_neg_mask`` bool [R] (current and future rays, negatives); ``rays_sweep`` int64 [R].
- ``boxes`` float32 [M, 9] (x, y, z, length, width, height, yaw, t, class_id), one row per box per
  sweep time of the window (only when the log has boxes); yaw in (-pi, pi] is the heading of the
  box's rotation composed with the full relative ego rotation (roll and pitch included).
- ``meta`` dict: dataset, log_id, timestamp_ns (t'), index.
"""

import warnings
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from uno.data.log import Log, PoseTrajectory, Sweep
from uno.data.transforms import se3_inverse, transform_points, wrap_angle, yaw_matrix, yaw_of

EVAL_HORIZONS_S = {
    "av2": (0.6, 1.2, 1.8, 2.4, 3.0),
    "kitti": (0.6, 1.2, 1.8, 2.4, 3.0),
    "nuscenes": (0.5, 1.0, 1.5, 2.0, 2.5, 3.0),
    "synthetic": (0.5, 1.0, 1.5, 2.0, 2.5, 3.0),
}
"""Point cloud forecasting horizons of each dataset (s after t'): the paper's (AV2 and KITTI as 4D-Occ,
nuScenes at its 2 Hz keyframes); the synthetic world as nuScenes. An evaluator scores, per horizon, the
future sweep nearest it."""


@dataclass
class WindowConfig:
    """history: H past sweeps (the newest is t'); interval_s: spacing of the history sweeps;
    horizon_s: T_f, future sweeps in (t', t' + T_f]; future_stride: keep every n-th future sweep;
    window_stride: step in sweeps between consecutive reference sweeps of a dataset."""

    history: int = 5
    interval_s: float = 0.6
    horizon_s: float = 3.0
    future_stride: int = 1
    window_stride: int = 1

    @classmethod
    def preset(cls, dataset: str, **overrides) -> "WindowConfig":
        """Paper windows: AV2 and KITTI 5 sweeps at 0.6 s, nuScenes 6 at 0.5 s, T_f = 3 s."""
        base = {"av2": dict(history=5, interval_s=0.6), "kitti": dict(history=5, interval_s=0.6),
                "nuscenes": dict(history=6, interval_s=0.5),
                "synthetic": dict(history=5, interval_s=0.6)}
        if dataset not in base:
            raise ValueError(f"WindowConfig.preset: unknown dataset {dataset!r}, expected one of "
                             f"{sorted(base)}")
        return cls(**{**base[dataset], **overrides})

    def __post_init__(self):
        if self.history < 1 or self.future_stride < 1 or self.window_stride < 1:
            raise ValueError(f"WindowConfig: history, future_stride and window_stride must be >= 1, "
                             f"got {self.history}, {self.future_stride}, {self.window_stride}")
        if not (self.interval_s > 0 and self.horizon_s >= 0):
            raise ValueError(f"WindowConfig: interval_s must be > 0 and horizon_s >= 0, got "
                             f"{self.interval_s}, {self.horizon_s}")


def spread_indices(n: int, k: int) -> List[int]:
    """k indices spread evenly over range(n) (all of them when k >= n), ascending."""
    return sorted({round(i * (n - 1) / max(k - 1, 1)) for i in range(min(k, n))})


def window_sweeps(timestamps_ns: np.ndarray, ref: int, cfg: WindowConfig
                  ) -> Optional[Tuple[List[int], List[int]]]:
    """Sweep indices (history newest first, future oldest first) of the window at sweep ``ref``,
    or None when the log lacks a history sweep or does not reach the horizon. A sweep matches a
    target time when it is within half a sweep period of it."""
    ts = np.asarray(timestamps_ns, np.int64)
    period = int(np.median(np.diff(ts))) if len(ts) > 1 else 1
    tol = period // 2
    t_ref = ts[ref]
    history = []
    for j in range(cfg.history):
        target = t_ref - round(j * cfg.interval_s * 1e9)
        i = int(np.argmin(np.abs(ts - target)))
        if abs(ts[i] - target) > tol or (history and i == history[-1]):
            return None
        history.append(i)
    horizon_ns = round(cfg.horizon_s * 1e9)
    future = np.flatnonzero((ts > t_ref) & (ts <= t_ref + horizon_ns + tol))
    if horizon_ns > 0 and (len(future) == 0 or ts[future[-1]] < t_ref + horizon_ns - tol):
        return None
    return history, [int(i) for i in future[cfg.future_stride - 1::cfg.future_stride]]


def _reference_from_ego(log: Log, t_ref_ns: int, t_ns) -> np.ndarray:
    """ref_SE3_ego(t) [..., 4, 4]: the ego frame at times t_ns in the ego frame at t'."""
    ref_inv = se3_inverse(log.poses.matrix(t_ref_ns))
    return ref_inv @ log.poses.matrix(t_ns)


def sweep_origins(sw: Sweep, poses: PoseTrajectory, mounts: np.ndarray) -> np.ndarray:
    """Sensor positions at each return's emission time, in the ego frame at the sweep's own timestamp
    (float [N, 3]), from world_SE3_ego ``poses`` and the sensors' ego-frame ``mounts`` [S, 3].
    ``sw.origins`` when a cache stored them; else the poses are interpolated once per distinct
    (emission time, sensor), since LiDARs fire in few distinct instants."""
    if sw.origins is not None:
        return sw.origins
    n_sensors = len(mounts)
    emit = np.round(sw.offset_s.astype(np.float64) * 1e9).astype(np.int64)  # ns after timestamp_ns
    uniq, inverse = np.unique(emit * n_sensors + sw.sensor, return_inverse=True)
    T = se3_inverse(poses.matrix(sw.timestamp_ns)) @ poses.matrix(sw.timestamp_ns + uniq // n_sensors)
    origins = np.einsum("nij,nj->ni", T[:, :3, :3], mounts[uniq % n_sensors]) + T[:, :3, 3]
    return origins[inverse.reshape(-1)]


def _boxes_in_window(log: Log, t_ref_ns: int, sweep_ts: Sequence[int]) -> np.ndarray:
    """float32 [M, 9] rows (x, y, z, l, w, h, yaw, t, class) of the boxes at the given sweep times."""
    b = log.boxes
    tol = log.sweep_period_ns // 4
    rows = []
    for ts in sweep_ts:
        idx = b.at(ts, tol)
        if len(idx) == 0:
            continue
        T = _reference_from_ego(log, t_ref_ns, b.timestamps_ns[idx[0]])
        center = transform_points(T, b.center[idx])
        # The heading of the composed rotation: adding yaws ignores the ego's roll and pitch.
        yaw = wrap_angle(yaw_of(T[:3, :3] @ yaw_matrix(b.yaw[idx])))
        t = np.full(len(idx), (b.timestamps_ns[idx[0]] - t_ref_ns) / 1e9)
        rows.append(np.column_stack([center, b.size[idx], yaw, t, b.class_id[idx]]))
    return np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, 9), np.float32)


def history_points(log: Log, ref: int, history: Sequence[int], current: Optional[Sweep] = None) -> torch.Tensor:
    """The ``points`` of a window (module docstring): the sweeps ``history`` (indices, newest first) in
    the ego frame at sweep ``ref``, float32 [P, 4]; ``current`` is sweep ``ref`` if already loaded."""
    t_ref = int(log.sweep_timestamps_ns[ref])
    hist_sweeps = [current if i == ref and current is not None else log.sweep(i) for i in history]
    points = np.empty((sum(len(sw) for sw in hist_sweeps), 4), np.float32)
    # Every sweep's pose in the reference frame from one interpolation.
    transforms = _reference_from_ego(log, t_ref, np.array([sw.timestamp_ns for sw in hist_sweeps]))
    start = 0
    for sw, T in zip(hist_sweeps, transforms):
        rows = slice(start, start + len(sw))
        points[rows, :3] = transform_points(T, sw.points)
        points[rows, 3] = (sw.timestamp_ns - t_ref) / 1e9
        start += len(sw)
    return torch.from_numpy(points)


def build_window(log: Log, ref: int, cfg: WindowConfig, index: int = -1) -> Dict:
    """The window dict (module docstring) of ``log`` with reference sweep ``ref``."""
    sel = window_sweeps(log.sweep_timestamps_ns, ref, cfg)
    if sel is None:
        raise ValueError(f"log {log.log_id}: sweep {ref} has no complete window "
                         f"(history {cfg.history} at {cfg.interval_s} s, horizon {cfg.horizon_s} s)")
    history, future = sel
    t_ref = int(log.sweep_timestamps_ns[ref])

    current = log.sweep(ref)  # history[0] and the current rays share it
    points = history_points(log, ref, history, current)

    # Each sweep's rays move into the reference frame by one transform (its origins are stored in its
    # own frame), written straight into the window's arrays.
    ray_sweeps = [current] + [log.sweep(i) for i in future]
    sizes = [len(sw) for sw in ray_sweeps]
    origin, point = np.empty((sum(sizes), 3), np.float32), np.empty((sum(sizes), 3), np.float32)
    time = np.empty(sum(sizes), np.float32)
    transforms = _reference_from_ego(log, t_ref, np.array([sw.timestamp_ns for sw in ray_sweeps]))
    mounts = log.sensor_origins()
    start = 0
    for sw, T in zip(ray_sweeps, transforms):
        rows = slice(start, start + len(sw))
        point[rows] = transform_points(T, sw.points)
        origin[rows] = transform_points(T, sweep_origins(sw, log.poses, mounts))
        emit = sw.timestamp_ns - t_ref + np.round(sw.offset_s.astype(np.float64) * 1e9).astype(np.int64)
        time[rows] = emit / 1e9
        start += len(sw)
    sweep_id = np.repeat(np.arange(len(ray_sweeps), dtype=np.int64), sizes)

    sample = {
        "points": points,
        "rays_origin": torch.from_numpy(origin),
        "rays_point": torch.from_numpy(point),
        "rays_time": torch.from_numpy(time),
        "rays_pos_mask": torch.from_numpy(sweep_id > 0),
        "rays_neg_mask": torch.ones(len(sweep_id), dtype=torch.bool),
        "rays_sweep": torch.from_numpy(sweep_id),
        "meta": {"dataset": log.dataset, "log_id": log.log_id, "timestamp_ns": t_ref, "index": index},
    }
    if log.boxes is not None:
        all_ts = sorted(set(int(log.sweep_timestamps_ns[i]) for i in history + [ref] + future))
        sample["boxes"] = torch.from_numpy(_boxes_in_window(log, t_ref, all_ts))
    return sample


def why_no_window(log: Log, cfg: WindowConfig) -> str:
    """Why ``log`` gives no window under ``cfg``: too short (by how much, for which window) or, when
    long enough, missing sweeps at the window's times."""
    ts = log.sweep_timestamps_ns
    span_s = (int(ts[-1]) - int(ts[0])) / 1e9
    need_s = (cfg.history - 1) * cfg.interval_s + cfg.horizon_s
    window = f"the window (history {cfg.history} at {cfg.interval_s} s, horizon {cfg.horizon_s} s)"
    sweeps = f"{len(ts)} sweep{'s' if len(ts) != 1 else ''}"
    if span_s < need_s:
        return (f"log {log.log_id} ({log.dataset}) is too short for {window}: its {sweeps} span "
                f"{span_s:.2f} s, the window needs {need_s:.2f} s")
    return (f"log {log.log_id} ({log.dataset}) has no complete window for {window}: its {sweeps} "
            f"span {span_s:.2f} s but miss the window's times (gaps in the sweeps)")


class WindowDataset(torch.utils.data.Dataset):
    """Every complete window of several logs, as window dicts (see the module docstring). A log
    without a window is warned about (:func:`why_no_window`); indexing an empty dataset says why."""

    def __init__(self, logs: Sequence[Log], cfg: WindowConfig):
        self.logs = list(logs)
        self.cfg = cfg
        self.index: List[Tuple[int, int]] = []
        self.no_window: List[str] = []  # why_no_window of each log that gives none
        for li, log in enumerate(self.logs):
            count = len(self.index)
            for ref in range(0, len(log), cfg.window_stride):
                if window_sweeps(log.sweep_timestamps_ns, ref, cfg) is not None:
                    self.index.append((li, ref))
            if len(self.index) == count:
                self.no_window.append(why_no_window(log, cfg))
                warnings.warn(f"{self.no_window[-1]}; it gives no windows", stacklevel=2)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> Dict:
        if not self.index:
            raise IndexError(f"window index {i}: the dataset has no windows: "
                             f"{'; '.join(self.no_window) or 'it has no logs'}")
        if not -len(self) <= i < len(self):
            raise IndexError(f"window index {i} out of range for {len(self)} windows")
        li, ref = self.index[i]
        return build_window(self.logs[li], ref, self.cfg, index=i % len(self))

    def reference_pose(self, i: int) -> np.ndarray:
        """world_SE3_ego [4, 4] at window i's reference time t'."""
        li, ref = self.index[i]
        log = self.logs[li]
        return log.poses.matrix(log.sweep_timestamps_ns[ref])


def collate_windows(samples: Sequence[Dict]) -> Dict:
    """Packs window dicts into one batch: ragged arrays concatenated with ``*_batch`` int64 ids."""
    if len(samples) == 0:
        raise ValueError("collate_windows: argument 'samples' is empty")
    batch: Dict = {"batch_size": len(samples), "meta": [s["meta"] for s in samples]}

    def pack(key: str, batch_key: str):
        parts = [s[key] for s in samples]
        batch[key] = torch.cat(parts)
        batch[batch_key] = torch.cat([torch.full((len(p),), b, dtype=torch.int64)
                                      for b, p in enumerate(parts)])

    pack("points", "points_batch")
    for key in ("rays_origin", "rays_point", "rays_time", "rays_pos_mask", "rays_neg_mask",
                "rays_sweep"):
        pack(key, "rays_batch")
    if all("boxes" in s for s in samples):
        pack("boxes", "boxes_batch")
    return batch
