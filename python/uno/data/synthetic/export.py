"""Synthetic logs written as Argoverse 2 Sensor-dataset folders, so that everything that reads AV2
(training from disk, the evaluations, a user's own tools) can run on logs of any length.

The files follow ``uno.data.av2``: per sweep ``sensors/lidar/<timestamp_ns>.feather`` (x, y, z in the
ego frame at the sweep time stored as float16 as AV2 stores them, so returns are quantised to
float16's spacing: 6 cm at 100 m; laser_number 0 for the up LiDAR and 32 for the down one, the beam
index being unknown; offset_ns int32), ``city_SE3_egovehicle.feather``,
``calibration/egovehicle_SE3_sensor.feather`` and ``annotations.feather`` (synthetic classes mapped
to AV2 categories by :data:`AV2_CATEGORY`).

``tools/export_synthetic.py`` writes them from the command line.
"""

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from tqdm import tqdm

from uno.data.av2 import AV2_LIDARS, POSE_COLUMNS
from uno.data.synthetic.agents import CLASS_NAMES
from uno.data.synthetic.world import SyntheticWorld
from uno.data.transforms import matrix_to_quat

AV2_CATEGORY = {"car": "REGULAR_VEHICLE", "truck": "BOX_TRUCK", "bus": "BUS", "pedestrian": "PEDESTRIAN",
                "cyclist": "BICYCLIST"}


def _pose_table(quat: np.ndarray, trans: np.ndarray, **columns) -> pa.Table:
    values = dict(columns)
    for name, col in zip(POSE_COLUMNS, np.concatenate([quat, trans], 1).T):
        values[name] = col.astype(np.float64)
    return pa.table(values)


def write_av2_log(world: SyntheticWorld, root, progress: bool = False) -> Path:
    """Writes ``world``'s log under ``root/<log_id>`` in the AV2 layout; returns that folder."""
    log = world.log()
    if tuple(log.sensor_names) != AV2_LIDARS:
        raise ValueError(f"write_av2_log: the rig's sensors must be {AV2_LIDARS} to be written as AV2, "
                         f"got {tuple(log.sensor_names)}")
    out = Path(root) / log.log_id
    (out / "sensors" / "lidar").mkdir(parents=True, exist_ok=True)
    (out / "calibration").mkdir(parents=True, exist_ok=True)
    poses = log.poses
    feather.write_feather(_pose_table(poses.quat, poses.trans, timestamp_ns=poses.timestamps_ns),
                          out / "city_SE3_egovehicle.feather")
    ext = log.extrinsics
    feather.write_feather(_pose_table(matrix_to_quat(ext[:, :3, :3]), ext[:, :3, 3],
                                      sensor_name=list(log.sensor_names)),
                          out / "calibration" / "egovehicle_SE3_sensor.feather")
    b = log.boxes
    yaw_quat = np.stack([np.cos(b.yaw / 2), np.zeros(len(b.yaw)), np.zeros(len(b.yaw)), np.sin(b.yaw / 2)], 1)
    feather.write_feather(_pose_table(
        yaw_quat, b.center, timestamp_ns=b.timestamps_ns, track_uuid=[f"track-{t}" for t in b.track_id],
        category=[AV2_CATEGORY[CLASS_NAMES[c]] for c in b.class_id],
        length_m=b.size[:, 0], width_m=b.size[:, 1], height_m=b.size[:, 2]), out / "annotations.feather")
    for k in tqdm(range(len(log)), desc=f"write {log.log_id}", unit="sweep", disable=not progress):
        sw = log.sweep(k)
        feather.write_feather(pa.table({
            "x": sw.points[:, 0].astype(np.float16), "y": sw.points[:, 1].astype(np.float16),
            "z": sw.points[:, 2].astype(np.float16), "intensity": np.zeros(len(sw), np.uint8),
            "laser_number": (32 * sw.sensor).astype(np.uint8),
            "offset_ns": np.round(sw.offset_s.astype(np.float64) * 1e9).astype(np.int32)}),
            out / "sensors" / "lidar" / f"{sw.timestamp_ns}.feather")
    return out
