"""nuScenes v1.0: JSON tables under ``<root>/<version>/`` and ``LIDAR_TOP`` ``.pcd.bin`` files.

Each scene becomes a :class:`Log` of all its LIDAR_TOP sample_data (key frames and 20 Hz sweeps),
with the ego pose of each, the LIDAR_TOP calibrated sensor as extrinsics and the sample
annotations (global frame, size as width, length, height) as boxes in the ego frame at their key
frame. Timestamps in the tables are microseconds; ``.pcd.bin`` holds 5 float32 per point (x, y, z,
intensity, ring) in the sensor frame. The files carry no per-point time, and the devkit treats a
sweep as taken at its stamp, so every point's offset is 0.
"""

import json
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from uno.data.files import read_float32_records
from uno.data.log import Boxes, Log, PoseTrajectory, make_sweep
from uno.data.transforms import quat_to_matrix, se3, se3_inverse, transform_points, yaw_of
from uno.data.windows import WindowConfig, WindowDataset

CHANNEL = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
          "sample_annotation", "instance", "category")


def read_table(path: Path) -> List[Dict]:
    """A nuScenes JSON table (a list of records)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        rows = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt JSON ({e})") from e
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of records, got {type(rows).__name__}")
    return rows


def read_pcd_bin(path: Path) -> np.ndarray:
    """float32 [N, 5] (x, y, z, intensity, ring) of a nuScenes LiDAR .pcd.bin file."""
    return read_float32_records(path, 5, "point file")


def _pose_matrix(rec: Dict) -> np.ndarray:
    return se3(quat_to_matrix(np.array(rec["rotation"], np.float64)), rec["translation"])


class NuScenesTables:
    """The tables of one nuScenes version, indexed by token."""

    def __init__(self, root, version: str = "v1.0-trainval"):
        self.root = Path(root)
        d = self.root / version
        self.tables = {name: read_table(d / f"{name}.json") for name in TABLES}
        self.by_token = {name: {r["token"]: r for r in rows} for name, rows in self.tables.items()}
        self.class_names = tuple(r["name"] for r in self.tables["category"])

    def get(self, table: str, token: str) -> Dict:
        """The record of ``table`` with ``token``; ValueError naming both when there is none."""
        try:
            return self.by_token[table][token]
        except KeyError:
            raise ValueError(f"{self.root}: {table}.json has no record with token {token}") from None

    def scene_log(self, scene: Dict) -> Log:
        """A scene record as a Log of its LIDAR_TOP sweeps (ego frame, timestamps us -> ns), ego poses
        and key-frame boxes."""
        samples = {r["token"] for r in self.tables["sample"] if r["scene_token"] == scene["token"]}
        lidar = {r["token"] for r in self.tables["sensor"] if r["channel"] == CHANNEL}
        data = sorted((r for r in self.tables["sample_data"] if r["sample_token"] in samples
                       and self.get("calibrated_sensor", r["calibrated_sensor_token"])["sensor_token"]
                       in lidar), key=lambda r: r["timestamp"])
        if not data:
            raise ValueError(f"{self.root}: scene {scene['name']} has no {CHANNEL} sample_data")
        stamps = np.array([r["timestamp"] for r in data], np.int64) * 1000
        ego = np.stack([_pose_matrix(self.get("ego_pose", r["ego_pose_token"])) for r in data])
        poses = PoseTrajectory.from_matrices(stamps, ego, source=f"{self.root} scene {scene['name']}")
        extrinsic = _pose_matrix(self.get("calibrated_sensor", data[0]["calibrated_sensor_token"]))
        files = [self.root / r["filename"] for r in data]

        def load(i: int):
            raw = read_pcd_bin(files[i])
            xyz = transform_points(extrinsic, raw[:, :3])
            return make_sweep(stamps[i], xyz, np.zeros(len(raw)), np.zeros(len(raw), np.int64),
                              source=str(files[i]))

        return Log(dataset="nuscenes", log_id=scene["name"], sensor_names=(CHANNEL,),
                   extrinsics=extrinsic[None], poses=poses, sweep_timestamps_ns=stamps,
                   load_sweep=load, boxes=self._boxes(samples, data), class_names=self.class_names)

    def _boxes(self, samples, data) -> Optional[Boxes]:
        """Sample annotations in the ego frame of their key frame's LIDAR_TOP sample_data."""
        key_frame = {r["sample_token"]: r for r in data if r.get("is_key_frame", True)}
        ann = [a for a in self.tables["sample_annotation"] if a["sample_token"] in samples
               and a["sample_token"] in key_frame]
        if not ann:
            return None
        class_of = {r["token"]: i for i, r in enumerate(self.tables["category"])}
        track_of = {r["token"]: i for i, r in enumerate(self.tables["instance"])}
        centers, yaws, stamps = [], [], []
        for a in ann:
            sd = key_frame[a["sample_token"]]
            ego_T_world = se3_inverse(_pose_matrix(self.get("ego_pose", sd["ego_pose_token"])))
            box = ego_T_world @ _pose_matrix(a)
            centers.append(box[:3, 3])
            yaws.append(yaw_of(box[:3, :3]))
            stamps.append(sd["timestamp"] * 1000)
        size = np.array([a["size"] for a in ann], np.float64)[:, [1, 0, 2]]  # (w, l, h) -> (l, w, h)
        return Boxes(stamps, np.array(centers), size, np.array(yaws),
                     [class_of[self.get("instance", a["instance_token"])["category_token"]] for a in ann],
                     [track_of[a["instance_token"]] for a in ann])


class NuScenesDataset(WindowDataset):
    """Windows of every scene of a nuScenes version (default windows: 6 sweeps at 0.5 s)."""

    def __init__(self, root, version: str = "v1.0-trainval", cfg: Optional[WindowConfig] = None):
        tables = NuScenesTables(root, version)
        super().__init__([tables.scene_log(s) for s in tables.tables["scene"]],
                         cfg or WindowConfig.preset("nuscenes"))
        self.class_names = tables.class_names
