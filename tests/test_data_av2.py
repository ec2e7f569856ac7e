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


# --- pose gaps, box rotations, short logs, corrupt returns ---------------------------

def _write_poses(dst, keep):
    path = dst / "city_SE3_egovehicle.feather"
    feather.write_feather(feather.read_table(path).filter(pa.array(keep)), path)


def _pose_times(dst):
    return np.array(feather.read_table(dst / "city_SE3_egovehicle.feather").column("timestamp_ns"))


def _sweep_times(dst):
    return np.array(sorted(int(p.stem) for p in (dst / "sensors" / "lidar").glob("*.feather")))


def test_pose_gap_near_the_sweeps_is_named(tmp_path):
    dst = _copy_log(tmp_path)
    t, sweeps = _pose_times(dst), _sweep_times(dst)
    near = (np.abs(t[:, None] - sweeps[None, :]) < 500_000_000).any(1)
    _write_poses(dst, ~near)
    with pytest.raises(ValueError, match=rf"{dst / 'city_SE3_egovehicle.feather'}: timestamp "
                                         rf"{sweeps[0]} ns lies in a 1\d\d\d\.\d ms gap between the poses "
                                         r"at \d+ and \d+ ns; .* at most 50\.0 ms"):
        Av2Dataset(tmp_path, SHORT)[0]


def test_poses_thinned_to_1_hz_are_refused_unless_the_bound_allows_them(tmp_path):
    dst = _copy_log(tmp_path)
    t = _pose_times(dst)
    second = t // 1_000_000_000
    assert (np.diff(t) > 0).all()  # the pose file is sorted
    _write_poses(dst, np.r_[True, second[1:] != second[:-1]])  # the first pose of each second
    with pytest.raises(ValueError, match=r"lies in a \d+\.\d ms gap between the poses"):
        Av2Dataset(tmp_path, SHORT)[0]
    # A caller who accepts the error of interpolating over a second says so.
    assert Av2Dataset(tmp_path, SHORT, max_pose_gap_s=1.5)[0]["points"].shape[0] > 0
    with pytest.raises(ValueError, match="'max_pose_gap_s' must be a positive"):
        load_av2_log(dst, max_pose_gap_s=0)


def test_short_pose_gaps_are_interpolated(tmp_path):
    # Without the poses stamped at the sweeps, the neighbours 2-10 ms away bound the gap: fine.
    dst = _copy_log(tmp_path)
    t, sweeps = _pose_times(dst), _sweep_times(dst)
    _write_poses(dst, ~np.isin(t, sweeps))
    full, thinned = Av2Dataset(ROOT, SHORT)[0], Av2Dataset(tmp_path, SHORT)[0]
    gap = np.linalg.norm(full["rays_point"].numpy() - thinned["rays_point"].numpy(), axis=1)
    assert 0 < gap.max() < 0.05


def test_box_yaw_composes_the_full_relative_rotation():
    from scipy.spatial.transform import Rotation

    from uno.data.windows import _boxes_in_window

    log = load_av2_log(LOG)
    raw, poses = ({k: np.array(v) for k, v in feather.read_table(LOG / name).to_pydict().items()}
                  for name in ("annotations.feather", "city_SE3_egovehicle.feather"))
    stamps = np.unique(raw["timestamp_ns"])

    def ego(ts):  # world_R_ego from the pose stamped exactly at ts (scipy: scalar-last quaternions)
        (i,) = np.flatnonzero(poses["timestamp_ns"] == ts)
        return Rotation.from_quat([poses[k][i] for k in ("qx", "qy", "qz", "qw")])

    got, want = [], []
    for t_ref, t_box in [(stamps[0], stamps[-1]), (stamps[-1], stamps[0]), (stamps[40], stamps[120])]:
        rows = _boxes_in_window(log, int(t_ref), [int(t_box)])
        sel = raw["timestamp_ns"] == t_box
        boxes = Rotation.from_quat(np.stack([raw[k][sel] for k in ("qx", "qy", "qz", "qw")], 1))
        ref_R_box = ego(t_ref).inv() * ego(t_box) * boxes
        # Rows of one timestamp come in the annotation file's order (Boxes.at keeps it).
        got.append(rows[:, 6].astype(np.float64))
        want.append(ref_R_box.as_euler("ZYX")[:, 0])
    got, want = np.concatenate(got), np.concatenate(want)
    assert len(got) > 100
    diff = np.angle(np.exp(1j * (got - want)))
    assert np.abs(diff).max() < 2e-6  # float32 rows
    assert (got > -np.float32(np.pi)).all() and (got <= np.float32(np.pi)).all()


def test_log_too_short_for_the_window_says_so(tmp_path):
    with pytest.warns(UserWarning, match=rf"log {LOG.name} \(av2\) is too short for the window \(history "
                                         r"5 at 0.6 s, horizon 3.0 s\): its 2 sweeps span 0.10 s, the "
                                         r"window needs 5.40 s; it gives no windows"):
        ds = Av2Dataset(ROOT)
    assert len(ds) == 0
    with pytest.raises(IndexError, match="the dataset has no windows: log .* is too short"):
        ds[0]


def test_pseudo_label_command_on_a_single_sweep_log_says_it_is_too_short(tmp_path, capsys):
    from test_data_commands import tool

    dst = _copy_log(tmp_path)
    sorted((dst / "sensors" / "lidar").glob("*.feather"))[1].unlink()
    with pytest.warns(UserWarning, match="too short"), pytest.raises(SystemExit):
        tool("plot_pseudo_labels").main(["--root", str(tmp_path), "--out", str(tmp_path / "y.png"), "--n", "10"])
    err = capsys.readouterr().err
    assert f"log {LOG.name} (av2) is too short for the window (history 1 at 0.1 s, horizon 0.1 s)" in err
    assert "its 1 sweep span 0.00 s, the window needs 0.10 s" in err


def test_corrupt_returns_are_dropped_counted_and_warned_about(tmp_path):
    dst = _copy_log(tmp_path)
    f = sorted((dst / "sensors" / "lidar").glob("*.feather"))[0]
    clean = load_av2_log(ROOT / "val" / LOG.name).sweep(0)
    assert clean.dropped == 0  # real returns reach 213 m and 4.3 m below the ego: all kept
    t = feather.read_table(f)
    cols = {k: np.array(t.column(k)) for k in ("x", "z")}
    assert cols["z"].dtype == np.float16
    cols["z"][5] = -7712.0          # flipped bytes, as found in a corrupted copy
    cols["x"][7] = 30000.0          # 150 times the sensor's range
    cols["z"][9] = -45.0            # near the ego but far below the ground
    cols["x"][11] = np.nan          # non-finite, counted apart
    for k, v in cols.items():
        t = t.set_column(t.column_names.index(k), k, pa.array(v))
    feather.write_feather(t, f)
    with pytest.warns(UserWarning, match=rf"{f}: dropped 4 of 99229 points: 1 with non-finite values, "
                                         r"3 farther than 400 m or lower than z = -40 m \(corrupt values\)"):
        sw = load_av2_log(dst).sweep(0)
    keep = np.setdiff1d(np.arange(99229), [5, 7, 9, 11])
    assert sw.dropped == 4 and len(sw) == 99225
    np.testing.assert_array_equal(sw.points, clean.points[keep])
