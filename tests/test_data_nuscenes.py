"""nuScenes adapter on a small v1.0 dataset written in nuScenes' own layout (JSON tables and
LIDAR_TOP .pcd.bin files) and read back."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uno.data.nuscenes import NuScenesDataset, NuScenesTables

VERSION = "v1.0-mini"
N_SWEEPS = 120  # 6 s at 20 Hz; key frames every 10th sweep
LIDAR_ROT = Rotation.from_euler("z", -np.pi / 2)
LIDAR_T = np.array([0.943713, 0.0, 1.84023])


def _wxyz(r):
    return r.as_quat()[[3, 0, 1, 2]].tolist()


def write_dataset(root, rng):
    """Writes one scene; returns the raw points and the ego poses (rotations, translations)."""
    tables = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                              "sample_annotation", "instance", "category", "log")}
    tables["sensor"] = [{"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                        {"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"}]
    tables["calibrated_sensor"] = [
        {"token": "cs_lidar", "sensor_token": "s_lidar", "translation": LIDAR_T.tolist(),
         "rotation": _wxyz(LIDAR_ROT), "camera_intrinsic": []},
        {"token": "cs_cam", "sensor_token": "s_cam", "translation": [1.7, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]}]
    tables["category"] = [{"token": "c_car", "name": "vehicle.car", "description": ""},
                          {"token": "c_ped", "name": "human.pedestrian.adult", "description": ""}]
    tables["instance"] = [{"token": "i0", "category_token": "c_car", "nbr_annotations": 12},
                          {"token": "i1", "category_token": "c_ped", "nbr_annotations": 12}]
    tables["log"] = [{"token": "l0", "logfile": "n015-2018-07-24", "vehicle": "n015", "location": "singapore"}]
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    (root / "sweeps" / "LIDAR_TOP").mkdir(parents=True)
    stamps = 1532402927647951 + 50_000 * np.arange(N_SWEEPS) + rng.integers(-500, 500, N_SWEEPS)
    yaw = 0.3 + np.cumsum(rng.normal(0.005, 0.002, N_SWEEPS))
    trans = np.stack([400 + 0.5 * np.arange(N_SWEEPS), 1100 + 0.1 * np.arange(N_SWEEPS), np.zeros(N_SWEEPS)], 1)
    keys = list(range(0, N_SWEEPS, 10))
    samples = [f"sample{k}" for k in keys]
    tables["scene"] = [{"token": "scene0", "name": "scene-0061", "log_token": "l0", "nbr_samples": len(keys),
                        "first_sample_token": samples[0], "last_sample_token": samples[-1], "description": ""}]
    raw = []
    for i in range(N_SWEEPS):
        key = i % 10 == 0
        sample = samples[min(-(-i // 10), len(keys) - 1)]  # sweeps belong to the next key frame
        pts = np.hstack([rng.normal(scale=15, size=(50, 3)), rng.random((50, 1)) * 255,
                         rng.integers(0, 32, (50, 1))]).astype(np.float32)
        folder = "samples" if key else "sweeps"
        name = f"{folder}/LIDAR_TOP/n015__LIDAR_TOP__{stamps[i]}.pcd.bin"
        pts.tofile(root / name)
        raw.append(pts)
        tables["ego_pose"].append({"token": f"ep{i}", "timestamp": int(stamps[i]), "translation": trans[i].tolist(),
                                   "rotation": _wxyz(Rotation.from_euler("z", yaw[i]))})
        tables["sample_data"].append({
            "token": f"sd{i}", "sample_token": sample, "ego_pose_token": f"ep{i}",
            "calibrated_sensor_token": "cs_lidar", "timestamp": int(stamps[i]), "fileformat": "pcd",
            "is_key_frame": key, "height": 0, "width": 0, "filename": name,
            "prev": f"sd{i - 1}" if i else "", "next": f"sd{i + 1}" if i < N_SWEEPS - 1 else ""})
        if key:
            tables["sample"].append({"token": sample, "timestamp": int(stamps[i]), "scene_token": "scene0",
                                     "prev": "", "next": ""})
            tables["sample_data"].append({
                "token": f"cam{i}", "sample_token": sample, "ego_pose_token": f"ep{i}",
                "calibrated_sensor_token": "cs_cam", "timestamp": int(stamps[i]) + 10, "fileformat": "jpg",
                "is_key_frame": True, "height": 900, "width": 1600, "filename": f"samples/CAM_FRONT/{i}.jpg",
                "prev": "", "next": ""})
            for inst, size in (("i0", [1.9, 4.6, 1.6]), ("i1", [0.7, 0.8, 1.8])):
                tables["sample_annotation"].append({
                    "token": f"a{inst}{i}", "sample_token": sample, "instance_token": inst,
                    "visibility_token": "4", "attribute_tokens": [],
                    "translation": (trans[i] + [10.0, 3.0, 0.8] + rng.normal(size=3)).tolist(),
                    "size": size, "rotation": _wxyz(Rotation.from_euler("z", rng.uniform(-3, 3))),
                    "prev": "", "next": "", "num_lidar_pts": 10, "num_radar_pts": 0})
    (root / VERSION).mkdir()
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return raw, yaw, trans, stamps, tables


def test_scene_round_trip(tmp_path, gen):
    raw, yaw, trans, stamps, tables = write_dataset(tmp_path, np.random.default_rng(gen.initial_seed()))
    nt = NuScenesTables(tmp_path, VERSION)
    log = nt.scene_log(nt.tables["scene"][0])
    assert len(log) == N_SWEEPS and log.log_id == "scene-0061"  # the camera sample_data is left out
    np.testing.assert_array_equal(log.sweep_timestamps_ns, stamps * 1000)
    sw = log.sweep(7)
    np.testing.assert_allclose(sw.points, LIDAR_ROT.apply(raw[7][:, :3].astype(np.float64)) + LIDAR_T, atol=1e-5)
    assert (sw.offset_s == 0).all() and (sw.sensor == 0).all()
    np.testing.assert_allclose(log.extrinsics[0, :3, 3], LIDAR_T)
    # Boxes: global -> ego frame at the key frame; size (w, l, h) -> (l, w, h).
    ann = tables["sample_annotation"][2]  # i0 at sweep 10
    idx = log.boxes.at(stamps[10] * 1000)
    assert len(idx) == 2
    i = idx[log.boxes.track_id[idx] == 0][0]
    ego = Rotation.from_euler("z", yaw[10])
    np.testing.assert_allclose(log.boxes.center[i], ego.inv().apply(np.array(ann["translation"]) - trans[10]), atol=1e-9)
    np.testing.assert_allclose(log.boxes.size[i], [4.6, 1.9, 1.6])
    box_yaw = Rotation.from_quat(np.array(ann["rotation"])[[1, 2, 3, 0]]).as_euler("zyx")[0]
    assert np.cos(log.boxes.yaw[i] - (box_yaw - yaw[10])) == pytest.approx(1.0, abs=1e-9)
    assert log.class_names[log.boxes.class_id[i]] == "vehicle.car"


def test_dataset_windows_use_the_paper_defaults(tmp_path, gen):
    write_dataset(tmp_path, np.random.default_rng(gen.initial_seed()))
    ds = NuScenesDataset(tmp_path, VERSION)
    assert len(ds) == N_SWEEPS - 110  # 50 sweeps of history (6 at 0.5 s) and 60 of future (3 s)
    s = ds[0]
    np.testing.assert_allclose(np.unique(s["points"][:, 3].numpy()), [-2.5, -2.0, -1.5, -1.0, -0.5, 0.0], atol=2e-3)
    assert int(s["rays_sweep"].max()) == 60
    assert len(s["boxes"]) > 0 and set(np.unique(s["boxes"][:, 8].numpy())) == {0.0, 1.0}


def test_bad_files_are_named(tmp_path, gen):
    write_dataset(tmp_path, np.random.default_rng(gen.initial_seed()))
    nt = NuScenesTables(tmp_path, VERSION)
    log = nt.scene_log(nt.tables["scene"][0])
    f = tmp_path / nt.tables["sample_data"][0]["filename"]
    f.write_bytes(f.read_bytes()[:-8])
    with pytest.raises(ValueError, match=rf"{f}: truncated point file"):
        log.sweep(0)
    (tmp_path / VERSION / "ego_pose.json").write_text('[{"token": "ep0", ')
    with pytest.raises(ValueError, match=r"ego_pose.json: corrupt JSON"):
        NuScenesTables(tmp_path, VERSION)
    (tmp_path / VERSION / "sample.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"sample.json: file not found"):
        NuScenesTables(tmp_path, VERSION)
