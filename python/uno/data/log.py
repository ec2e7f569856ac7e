"""The LiDAR log model every adapter produces: sweeps, ego poses, extrinsics and optional boxes.

Units: metres, radians, integer nanoseconds for timestamps, seconds for offsets inside a sweep.
Frames: ``world`` (the log's fixed frame), ``ego`` (x forward, y left, z up at a given time) and each
sensor's frame; ``poses`` hold world_SE3_ego, ``extrinsics`` hold ego_SE3_sensor.
"""

import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence, Tuple

import numpy as np

from uno.data.transforms import matrix_to_quat, quat_normalize, quat_to_matrix, se3, slerp


@dataclass
class Sweep:
    """One LiDAR sweep.

    points: float32 [N, 3], ego frame at ``timestamp_ns`` (motion-compensated, as AV2 stores them).
    offset_s: float32 [N], each point's emission time after ``timestamp_ns`` in seconds.
    sensor: int64 [N], index of the emitting sensor into ``Log.sensor_names``.
    dropped: number of points removed when the sweep was made (non-finite or implausible values).
    origins: float32 [N, 3] or None, the emitting sensor's position at each point's emission time in
    the ego frame at ``timestamp_ns`` (set by caches that store it; otherwise the window builder
    derives it from the poses, see ``uno.data.windows.sweep_origins``).
    """

    timestamp_ns: int
    points: np.ndarray
    offset_s: np.ndarray
    sensor: np.ndarray
    dropped: int = 0
    origins: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.points)


def make_sweep(timestamp_ns: int, points, offset_s, sensor, source: str,
               max_range_m: float = np.inf, min_z_m: float = -np.inf) -> Sweep:
    """Validated :class:`Sweep`: raises on a sweep that is empty or has inconsistent array lengths,
    and drops, with one warning naming ``source`` and the counts, the points with non-finite values
    and the implausible ones: farther than ``max_range_m`` from the frame's origin or lower than
    ``min_z_m`` (metres; an adapter sets them from its sensor, see ``uno.data.av2``). Such values
    are corrupt bytes in the file, not returns."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    offset_s = np.asarray(offset_s, dtype=np.float32).reshape(-1)
    sensor = np.asarray(sensor, dtype=np.int64).reshape(-1)
    if not len(points) == len(offset_s) == len(sensor):
        raise ValueError(f"{source}: points ({len(points)}), offsets ({len(offset_s)}) and sensors "
                         f"({len(sensor)}) differ in length")
    finite = np.isfinite(points).all(1) & np.isfinite(offset_s)
    with np.errstate(invalid="ignore", over="ignore"):
        plausible = (np.linalg.norm(points.astype(np.float64), axis=1) <= max_range_m) & \
            (points[:, 2] >= min_z_m)
    keep = finite & plausible
    dropped = int(len(points) - keep.sum())
    if dropped:
        reasons = []
        if (~finite).any():
            reasons.append(f"{int((~finite).sum())} with non-finite values")
        if (finite & ~plausible).any():
            reasons.append(f"{int((finite & ~plausible).sum())} farther than {max_range_m:g} m or "
                           f"lower than z = {min_z_m:g} m (corrupt values)")
        warnings.warn(f"{source}: dropped {dropped} of {len(points)} points: {', '.join(reasons)}",
                      stacklevel=2)
        points, offset_s, sensor = points[keep], offset_s[keep], sensor[keep]
    if len(points) == 0:
        raise ValueError(f"{source}: empty sweep (no valid points) at timestamp {timestamp_ns} ns")
    return Sweep(int(timestamp_ns), points, offset_s, sensor, dropped)


@dataclass
class PoseTrajectory:
    """Timestamped poses world_SE3_ego, interpolated to any time inside their range.

    timestamps_ns: int64 [K] strictly increasing; quat: float64 [K, 4] (w, x, y, z); trans: float64
    [K, 3] metres. Rotation is interpolated by slerp, translation linearly. ``extrapolate_ns`` allows
    constant-velocity extrapolation that far beyond either end (KITTI's half-sweeps at the ends).
    ``max_gap_ns`` (None: no limit) bounds the gap between consecutive poses that a time strictly
    inside it may be interpolated across; a time in a longer gap raises, naming the time and the gap
    (the ego may turn or brake inside a gap, and a blend of its ends would be silently wrong).
    """

    timestamps_ns: np.ndarray
    quat: np.ndarray
    trans: np.ndarray
    source: str = "poses"
    extrapolate_ns: int = 0
    max_gap_ns: Optional[int] = None

    def __post_init__(self):
        self.timestamps_ns = np.asarray(self.timestamps_ns, dtype=np.int64)
        self.trans = np.asarray(self.trans, dtype=np.float64).reshape(-1, 3)
        self.quat = quat_normalize(np.asarray(self.quat, dtype=np.float64).reshape(-1, 4))
        n = len(self.timestamps_ns)
        if n == 0 or len(self.quat) != n or len(self.trans) != n:
            raise ValueError(f"{self.source}: need matching non-empty timestamps, rotations and "
                             f"translations, got {n}, {len(self.quat)}, {len(self.trans)}")
        if n > 1 and np.any(np.diff(self.timestamps_ns) <= 0):
            raise ValueError(f"{self.source}: pose timestamps are not strictly increasing")
        if not np.isfinite(self.trans).all():
            raise ValueError(f"{self.source}: non-finite pose translation")

    @classmethod
    def from_matrices(cls, timestamps_ns, T: np.ndarray, **kw) -> "PoseTrajectory":
        """From 4x4 world_SE3_ego matrices [K, 4, 4]."""
        return cls(timestamps_ns, matrix_to_quat(T[:, :3, :3]), T[:, :3, 3], **kw)

    @property
    def range_ns(self) -> Tuple[int, int]:
        """(first, last) pose timestamps, integer nanoseconds."""
        return int(self.timestamps_ns[0]), int(self.timestamps_ns[-1])

    def interpolate(self, t_ns) -> Tuple[np.ndarray, np.ndarray]:
        """Rotations [..., 3, 3] and translations [..., 3] at integer times ``t_ns`` [...]."""
        t = np.asarray(t_ns, dtype=np.int64)
        lo, hi = self.range_ns
        bad = (t < lo - self.extrapolate_ns) | (t > hi + self.extrapolate_ns)
        if np.any(bad):
            raise ValueError(f"{self.source}: timestamp {int(t[bad].flat[0])} ns is outside the pose "
                             f"range [{lo}, {hi}] ns")
        if len(self.timestamps_ns) == 1:
            shape = t.shape
            return (np.broadcast_to(quat_to_matrix(self.quat[0]), shape + (3, 3)).copy(),
                    np.broadcast_to(self.trans[0], shape + (3,)).copy())
        i = np.clip(np.searchsorted(self.timestamps_ns, t, side="right") - 1, 0,
                    len(self.timestamps_ns) - 2)
        t0, t1 = self.timestamps_ns[i], self.timestamps_ns[i + 1]
        if self.max_gap_ns is not None:
            self._check_gaps(t, t0, t1)
        # Differences of int64 first: float64 of absolute ns timestamps would lose microseconds.
        w = (t - t0).astype(np.float64) / (t1 - t0).astype(np.float64)
        q = slerp(self.quat[i], self.quat[i + 1], w)
        tr = self.trans[i] + w[..., None] * (self.trans[i + 1] - self.trans[i])
        return quat_to_matrix(q), tr

    def _check_gaps(self, t: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> None:
        """Raises when a time lies strictly inside a gap longer than ``max_gap_ns``."""
        inside = (t > t0) & (t < t1)
        bad = inside & (t1 - t0 > self.max_gap_ns)
        if np.any(bad):
            k = np.flatnonzero(bad.reshape(-1))[0]
            tk, a, b = (int(x.reshape(-1)[k]) for x in (t, t0, t1))
            raise ValueError(f"{self.source}: timestamp {tk} ns lies in a {(b - a) / 1e6:.1f} ms gap "
                             f"between the poses at {a} and {b} ns; poses are interpolated across gaps "
                             f"of at most {self.max_gap_ns / 1e6:.1f} ms")

    def matrix(self, t_ns) -> np.ndarray:
        """world_SE3_ego [..., 4, 4] at times ``t_ns``."""
        return se3(*self.interpolate(t_ns))


@dataclass
class Boxes:
    """3D boxes (cuboids with yaw) of one log, each in the ego frame at its own timestamp.

    timestamps_ns: int64 [M]; center: float64 [M, 3] metres (box centre); size: float64 [M, 3]
    (length along heading, width, height); yaw: float64 [M] radians about z; class_id: int64 [M]
    into ``Log.class_names``; track_id: int64 [M] (the same object keeps its id over time).
    """

    timestamps_ns: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    class_id: np.ndarray
    track_id: np.ndarray

    def __post_init__(self):
        self.timestamps_ns = np.asarray(self.timestamps_ns, np.int64).reshape(-1)
        m = len(self.timestamps_ns)
        self.center = np.asarray(self.center, np.float64).reshape(m, 3)
        self.size = np.asarray(self.size, np.float64).reshape(m, 3)
        self.yaw = np.asarray(self.yaw, np.float64).reshape(m)
        self.class_id = np.asarray(self.class_id, np.int64).reshape(m)
        self.track_id = np.asarray(self.track_id, np.int64).reshape(m)

    def at(self, timestamp_ns: int, tolerance_ns: int = 0) -> np.ndarray:
        """Indices of the boxes annotated at ``timestamp_ns`` (within ``tolerance_ns``)."""
        return np.flatnonzero(np.abs(self.timestamps_ns - int(timestamp_ns)) <= tolerance_ns)


@dataclass
class Log:
    """One driving log: sweeps loaded on demand by index, poses, extrinsics and optional boxes.

    sensor_names: the LiDARs, indexed by ``Sweep.sensor``; extrinsics: float64 [S, 4, 4]
    ego_SE3_sensor; sweep_timestamps_ns: int64 [K] increasing; load_sweep(i) -> Sweep.
    """

    dataset: str
    log_id: str
    sensor_names: Tuple[str, ...]
    extrinsics: np.ndarray
    poses: PoseTrajectory
    sweep_timestamps_ns: np.ndarray
    load_sweep: Callable[[int], Sweep]
    boxes: Optional[Boxes] = None
    class_names: Sequence[str] = field(default_factory=tuple)

    def __post_init__(self):
        self.sweep_timestamps_ns = np.asarray(self.sweep_timestamps_ns, np.int64)
        self.extrinsics = np.asarray(self.extrinsics, np.float64).reshape(-1, 4, 4)
        if len(self.extrinsics) != len(self.sensor_names):
            raise ValueError(f"log {self.log_id}: {len(self.sensor_names)} sensors but "
                             f"{len(self.extrinsics)} extrinsics")
        if len(self.sweep_timestamps_ns) == 0:
            raise ValueError(f"log {self.log_id}: no sweeps")
        if np.any(np.diff(self.sweep_timestamps_ns) <= 0):
            raise ValueError(f"log {self.log_id}: sweep timestamps are not strictly increasing")

    def __len__(self) -> int:
        return len(self.sweep_timestamps_ns)

    def sweep(self, i: int) -> Sweep:
        """Sweep ``i``, loaded now by ``load_sweep``."""
        return self.load_sweep(int(i))

    @property
    def sweep_period_ns(self) -> int:
        """Median spacing of the sweeps (0 for a single sweep)."""
        if len(self) < 2:
            return 0
        return int(np.median(np.diff(self.sweep_timestamps_ns)))

    def sensor_origins(self) -> np.ndarray:
        """Sensor mount positions in the ego frame, float64 [S, 3]."""
        return self.extrinsics[:, :3, 3]
