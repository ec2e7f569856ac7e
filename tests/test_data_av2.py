"""Argoverse 2 adapter on the real sample log (read from the shared data folder, never copied into
the repository), and its errors on corrupt or incomplete files."""

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from uno.data.av2 import AV2_CATEGORIES, Av2Dataset, load_av2_log
from uno.data.windows import WindowConfig

from conftest import AV2_SAMPLE as ROOT, needs_av2_sample

pytestmark = needs_av2_sample
LOG = ROOT / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
SHORT = WindowConfig(history=1, interval_s=0.1, horizon_s=0.1)


def test_sweep_matches_the_feather_columns():
    log = load_av2_log(LOG)
    assert len(log) == 2 and log.sensor_names == ("up_lidar", "down_lidar")
    raw = feather.read_table(LOG / "sensors" / "lidar" / f"{log.sweep_timestamps_ns[0]}.feather").to_pydict()
    sw = log.sweep(0)
    assert len(sw) == len(raw["x"]) == 99229
    np.testing.assert_array_equal(sw.points[:, 0], np.array(raw["x"], np.float32))
    np.testing.assert_array_equal(sw.sensor, (np.array(raw["laser_number"]) >= 32).astype(np.int64))
    np.testing.assert_allclose(sw.offset_s, np.array(raw["offset_ns"]) * 1e-9, rtol=1e-6)
    assert 0 < sw.offset_s.min() and sw.offset_s.max() < 0.11
    # Extrinsics: the up lidar is above the down lidar, both near x = 1.35 m.
    np.testing.assert_allclose(log.extrinsics[0, :3, 3], [1.35018, 0.0, 1.64042], atol=1e-4)
    assert log.extrinsics[1, 2, 3] < log.extrinsics[0, 2, 3]


def test_boxes_are_the_annotations_at_each_sweep():
    log = load_av2_log(LOG)
    raw = {k: np.array(v) for k, v in feather.read_table(LOG / "annotations.feather").to_pydict().items()}
    ts = log.sweep_timestamps_ns[1]
    mine = log.boxes.at(ts)
    theirs = np.flatnonzero(raw["timestamp_ns"] == ts)
    assert len(mine) == len(theirs) > 0
    names = [AV2_CATEGORIES[c] for c in log.boxes.class_id[mine]]
    assert sorted(names) == sorted(raw["category"][theirs])
    # Yaw from the (qw, qx, qy, qz) quaternion: heading = 2 atan2(qz, qw) for these flat boxes.
    i, j = mine[0], theirs[0]
    assert log.boxes.center[i, 0] == pytest.approx(raw["tx_m"][j])
    assert np.cos(log.boxes.yaw[i] - 2 * np.arctan2(raw["qz"][j], raw["qw"][j])) == pytest.approx(1.0, abs=1e-9)


def test_window_rays_start_at_the_lidar_mounts_moving_with_the_ego():
    ds = Av2Dataset(ROOT, SHORT)
    assert len(ds) == 1
    s = ds[0]
    log = ds.logs[0]
    sweep = s["rays_sweep"].numpy()
    assert set(np.unique(sweep)) == {0, 1}
    origin, point = s["rays_origin"].numpy(), s["rays_point"].numpy()
    time = s["rays_time"].numpy()
    # Current sweep: origins within the ego's motion over the sweep of the mounts.
    mounts = log.sensor_origins()
    raw = log.sweep(0)
    cur = sweep == 0
    dist = np.linalg.norm(origin[cur] - mounts[raw.sensor], axis=1)
    assert dist.max() < 0.2
    # The ego moves forward: future origins are ahead of the current ones, later ones further.
    assert origin[sweep == 1, 0].mean() > origin[cur, 0].mean()
    assert np.corrcoef(time[cur], origin[cur, 0])[0, 1] > 0.9
    assert ((time[cur] > 0) & (time[cur] < 0.11)).all() and (time[~cur] > 0.1).all()
    # Rays are not degenerate: returns lie metres away from their origins.
    assert np.median(np.linalg.norm(point - origin, axis=1)) > 3
    assert s["points"][:, 3].eq(0).all()  # history = the current sweep at t' = 0
    assert s["boxes"].shape[1] == 9
    np.testing.assert_allclose(np.unique(s["boxes"][:, 7].numpy().round(2)), [0.0, 0.1], atol=1e-6)


def _copy_log(tmp_path) -> Path:
    dst = tmp_path / "val" / LOG.name
    shutil.copytree(LOG, dst)
    return dst


def test_corrupt_and_incomplete_files_are_named(tmp_path):
    dst = _copy_log(tmp_path)
    sweep_file = sorted((dst / "sensors" / "lidar").glob("*.feather"))[0]
    data = sweep_file.read_bytes()
    sweep_file.write_bytes(data[: len(data) // 2])
    log = load_av2_log(dst)
    with pytest.raises(ValueError, match=rf"{sweep_file}: corrupt or truncated feather file"):
        log.sweep(0)
    table = feather.read_table(dst / "city_SE3_egovehicle.feather").drop(["qw"])
    feather.write_feather(table, dst / "city_SE3_egovehicle.feather")
    with pytest.raises(ValueError, match=r"city_SE3_egovehicle.feather: missing columns \['qw'\]"):
        load_av2_log(dst)
    (dst / "calibration" / "egovehicle_SE3_sensor.feather").unlink()
    with pytest.raises(FileNotFoundError, match="egovehicle_SE3_sensor.feather: file not found"):
        load_av2_log(dst)


def test_sweep_outside_the_pose_range_is_named(tmp_path):
    dst = _copy_log(tmp_path)
    poses = feather.read_table(dst / "city_SE3_egovehicle.feather")
    first_sweep = min(int(p.stem) for p in (dst / "sensors" / "lidar").glob("*.feather"))
    keep = np.array(poses.column("timestamp_ns")) > first_sweep + 150_000_000
    feather.write_feather(poses.filter(pa.array(keep)), dst / "city_SE3_egovehicle.feather")
    with pytest.raises(ValueError, match=r"city_SE3_egovehicle.feather: timestamp \d+ ns is outside"):
        Av2Dataset(dst, SHORT)[0]


def test_nan_points_are_dropped_with_a_warning(tmp_path):
    dst = _copy_log(tmp_path)
    f = sorted((dst / "sensors" / "lidar").glob("*.feather"))[0]
    t = feather.read_table(f)
    x = np.array(t.column("x"))
    x[[0, 10, 20]] = np.nan
    feather.write_feather(t.set_column(t.column_names.index("x"), "x", pa.array(x)), f)
    with pytest.warns(UserWarning, match=rf"{f}: dropped 3 of 99229 points"):
        assert len(load_av2_log(dst).sweep(0)) == 99226


def test_no_logs_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no AV2 logs"):
        Av2Dataset(tmp_path)
