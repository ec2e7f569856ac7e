"""Argoverse 2 Sensor and LiDAR datasets: one directory per log of feather files.

``<log>/sensors/lidar/<timestamp_ns>.feather`` (x, y, z in the ego frame at timestamp_ns, float16;
laser_number 0-31 up_lidar, 32-63 down_lidar; offset_ns after timestamp_ns),
``<log>/city_SE3_egovehicle.feather`` (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m),
``<log>/calibration/egovehicle_SE3_sensor.feather`` and, in the Sensor dataset,
``<log>/annotations.feather`` (cuboids in the ego frame at their timestamp).

Checks beyond the file format (each a documented bound, not a guess at the devkit's):

- Poses come every 5-10 ms; a time is interpolated across a pose gap of at most
  ``max_pose_gap_s`` (default :data:`AV2_MAX_POSE_GAP_S`, 50 ms: five of the longest pose periods,
  half a sweep); a sweep or return time inside a longer gap is an error naming the log's pose file,
  the time and the gap (the devkit itself refuses a sweep without a pose at its timestamp).
- Returns farther than :data:`AV2_MAX_RANGE_M` (twice the VLP-32C's 200 m range) from the ego
  origin, or lower than :data:`AV2_MIN_Z_M` in the ego frame (deeper than a 20 % grade falls over
  the sensor's range), are corrupt values: dropped, counted and warned about like non-finite ones.
"""

from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from uno.data.log import Boxes, Log, PoseTrajectory, make_sweep
from uno.data.transforms import quat_to_matrix, se3, yaw_of
from uno.data.windows import WindowConfig, WindowDataset

AV2_CATEGORIES = (
    "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
    "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN",
    "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR",
    "WHEELED_DEVICE", "WHEELED_RIDER",
)
AV2_LIDARS = ("up_lidar", "down_lidar")
POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
AV2_MAX_POSE_GAP_S = 0.05
AV2_LIDAR_RANGE_M = 200.0
AV2_MAX_RANGE_M = 2 * AV2_LIDAR_RANGE_M
AV2_MIN_Z_M = -0.2 * AV2_LIDAR_RANGE_M


def read_feather(path: Path, columns: Sequence[str]) -> dict:
    """Columns of a feather file as numpy arrays; a clear error names a missing, corrupt or
    incomplete file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        table = feather.read_table(path)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as e:
        raise ValueError(f"{path}: corrupt or truncated feather file ({e})") from e
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing columns {missing} (has {table.column_names})")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def _poses(log_dir: Path, max_gap_s: float) -> PoseTrajectory:
    path = log_dir / "city_SE3_egovehicle.feather"
    c = read_feather(path, ("timestamp_ns",) + POSE_COLUMNS)
    order = np.argsort(c["timestamp_ns"])
    q = np.stack([c[k] for k in POSE_COLUMNS[:4]], 1)[order]
    t = np.stack([c[k] for k in POSE_COLUMNS[4:]], 1)[order]
    return PoseTrajectory(c["timestamp_ns"][order], q, t, source=str(path),
                          max_gap_ns=round(max_gap_s * 1e9))


def _extrinsics(log_dir: Path) -> np.ndarray:
    path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    c = read_feather(path, ("sensor_name",) + POSE_COLUMNS)
    names = list(c["sensor_name"])
    out = []
    for lidar in AV2_LIDARS:
        if lidar not in names:
            raise ValueError(f"{path}: no extrinsics for {lidar}")
        i = names.index(lidar)
        q = np.array([c[k][i] for k in POSE_COLUMNS[:4]])
        out.append(se3(quat_to_matrix(q), [c[k][i] for k in POSE_COLUMNS[4:]]))
    return np.stack(out)


def _boxes(path: Path) -> Boxes:
    cols = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m") + POSE_COLUMNS
    c = read_feather(path, cols)
    unknown = sorted(set(c["category"]) - set(AV2_CATEGORIES))
    if unknown:
        raise ValueError(f"{path}: unknown categories {unknown}")
    class_of = {name: i for i, name in enumerate(AV2_CATEGORIES)}
    _, track = np.unique(c["track_uuid"], return_inverse=True)
    q = np.stack([c[k] for k in POSE_COLUMNS[:4]], 1)
    return Boxes(
        timestamps_ns=c["timestamp_ns"],
        center=np.stack([c["tx_m"], c["ty_m"], c["tz_m"]], 1),
        size=np.stack([c["length_m"], c["width_m"], c["height_m"]], 1),
        yaw=yaw_of(quat_to_matrix(q)),
        class_id=np.array([class_of[k] for k in c["category"]]),
        track_id=track.reshape(-1),
    )


def load_sweep_file(path: Path, timestamp_ns: int):
    """One AV2 LiDAR feather file as a :class:`Sweep` (corrupt returns dropped: module docstring)."""
    c = read_feather(path, ("x", "y", "z", "laser_number", "offset_ns"))
    laser = c["laser_number"].astype(np.int64)
    if len(laser) and (laser.min() < 0 or laser.max() > 63):
        raise ValueError(f"{path}: laser_number outside 0-63 (range {laser.min()}-{laser.max()})")
    xyz = np.stack([c["x"], c["y"], c["z"]], 1).astype(np.float32)
    return make_sweep(timestamp_ns, xyz, c["offset_ns"].astype(np.float64) * 1e-9,
                      (laser >= 32).astype(np.int64), source=str(path),
                      max_range_m=AV2_MAX_RANGE_M, min_z_m=AV2_MIN_Z_M)


def load_av2_log(log_dir, max_pose_gap_s: float = AV2_MAX_POSE_GAP_S) -> Log:
    """An AV2 log directory (Sensor or LiDAR dataset) as a :class:`Log`; sweeps load lazily.
    ``max_pose_gap_s``: the longest pose gap interpolated across (module docstring)."""
    if isinstance(max_pose_gap_s, bool) or not (isinstance(max_pose_gap_s, (int, float))
                                                and max_pose_gap_s > 0):
        raise ValueError(f"argument 'max_pose_gap_s' must be a positive number of seconds, got "
                         f"{max_pose_gap_s!r}")
    log_dir = Path(log_dir)
    files = sorted((log_dir / "sensors" / "lidar").glob("*.feather"))
    if not files:
        raise FileNotFoundError(f"{log_dir}: no sensors/lidar/*.feather sweeps")
    try:
        stamps = np.array([int(f.stem) for f in files], np.int64)
    except ValueError as e:
        raise ValueError(f"{log_dir}: LiDAR file names must be integer timestamps ({e})") from e
    order = np.argsort(stamps)
    files, stamps = [files[i] for i in order], stamps[order]
    ann = log_dir / "annotations.feather"
    return Log(
        dataset="av2", log_id=log_dir.name, sensor_names=AV2_LIDARS,
        extrinsics=_extrinsics(log_dir), poses=_poses(log_dir, max_pose_gap_s), sweep_timestamps_ns=stamps,
        load_sweep=lambda i: load_sweep_file(files[i], int(stamps[i])),
        boxes=_boxes(ann) if ann.exists() else None, class_names=AV2_CATEGORIES,
    )


def find_av2_logs(root) -> List[Path]:
    """Log directories under ``root`` (itself, a split folder, or a dataset root with splits)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a directory")
    logs = sorted(p.parent for p in root.glob("**/city_SE3_egovehicle.feather"))
    if not logs:
        raise FileNotFoundError(f"{root}: no AV2 logs (no city_SE3_egovehicle.feather below it)")
    return logs


class Av2Dataset(WindowDataset):
    """Windows of every AV2 log under ``root`` (default windows: 5 sweeps at 0.6 s, T_f = 3 s);
    ``max_pose_gap_s`` as in :func:`load_av2_log` (``data.options`` of a training config)."""

    def __init__(self, root, cfg: Optional[WindowConfig] = None,
                 max_pose_gap_s: float = AV2_MAX_POSE_GAP_S):
        super().__init__([load_av2_log(d, max_pose_gap_s) for d in find_av2_logs(root)],
                         cfg or WindowConfig.preset("av2"))
        self.class_names = AV2_CATEGORIES
