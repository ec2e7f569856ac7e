"""KITTI Odometry adapter on a small sequence written in KITTI's own files (velodyne .bin,
calib.txt, times.txt, poses/<seq>.txt) and read back."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from uno.data.kitti import KittiDataset, azimuth_offsets, load_kitti_sequence

N_SCANS = 60
# Velodyne (x fwd, y left, z up) -> camera 0 (x right, y down, z fwd), with KITTI-like offsets.
TR = np.array([[0, -1, 0, -0.004], [0, 0, -1, -0.076], [1, 0, 0, -0.27], [0, 0, 0, 1]], np.float64)


def write_sequence(root, rng, seq="07"):
    """Writes the files; returns (times s, world_SE3_velo [N, 4, 4], raw scans [N] of [n, 4])."""
    d = root / "sequences" / seq
    (d / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    times = 10.3 + 0.1 * np.arange(N_SCANS) + rng.normal(scale=1e-4, size=N_SCANS)
    yaw = np.cumsum(rng.normal(0.01, 0.005, N_SCANS)); yaw -= yaw[0]
    velo = np.tile(np.eye(4), (N_SCANS, 1, 1))
    velo[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    step = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(N_SCANS)], 1) * 1.2
    velo[:, :3, 3] = np.cumsum(step, 0) - step[0]
    cam = TR @ velo @ np.linalg.inv(TR)
    np.savetxt(root / "poses" / f"{seq}.txt", cam[:, :3, :].reshape(N_SCANS, 12), fmt="%.12e")
    np.savetxt(d / "times.txt", times, fmt="%.6e")
    lines = [f"P{i}: " + " ".join(["7.188560e+02"] + ["0.0"] * 11) for i in range(4)]
    lines.append("Tr: " + " ".join(f"{v:.9e}" for v in TR[:3].ravel()))
    (d / "calib.txt").write_text("\n".join(lines) + "\n")
    scans = []
    for i in range(N_SCANS):
        n = int(rng.integers(300, 500))
        az, el, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.4, 0.05, n), rng.uniform(3, 60, n)
        xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
        scan = np.hstack([xyz, rng.random((n, 1))]).astype(np.float32)
        scan.tofile(d / "velodyne" / f"{i:06d}.bin")
        scans.append(scan)
    return times, velo, scans


def test_sequence_round_trip_and_deskew(tmp_path, gen):
    rng = np.random.default_rng(gen.initial_seed())
    times, velo, scans = write_sequence(tmp_path, rng)
    log = load_kitti_sequence(tmp_path, "07")
    assert len(log) == N_SCANS and log.sensor_names == ("velodyne",)
    written = np.loadtxt(tmp_path / "sequences" / "07" / "times.txt")  # KITTI's %e: 10 us steps
    np.testing.assert_allclose(written, times, atol=1e-5)
    np.testing.assert_array_equal(log.sweep_timestamps_ns, np.round(written * 1e9).astype(np.int64))
    # Poses: world_SE3_velo = Tr^-1 P Tr, the first one the identity.
    np.testing.assert_allclose(log.poses.matrix(log.sweep_timestamps_ns), velo, atol=1e-9)
    rot = Rotation.from_matrix(velo[:, :3, :3])
    for i in (1, 20, N_SCANS - 2):
        sw = log.sweep(i)
        raw = scans[i][:, :3].astype(np.float64)
        offset = -np.arctan2(raw[:, 1], raw[:, 0]) / (2 * np.pi) * 0.1
        np.testing.assert_allclose(sw.offset_s, offset, atol=1e-7)
        assert np.abs(sw.offset_s).max() <= 0.05
        # Independent de-skew: each raw point to the world at its own emission time, by scipy.
        emit = log.sweep_timestamps_ns[i] + np.round(offset * 1e9).astype(np.int64)
        k = np.where(emit >= log.sweep_timestamps_ns[i], i, i - 1)
        w = (emit - log.sweep_timestamps_ns[k]) / (log.sweep_timestamps_ns[k + 1] - log.sweep_timestamps_ns[k])
        world = np.empty_like(raw)
        for j in range(len(raw)):
            R = Slerp([0, 1], rot[[k[j], k[j] + 1]])([w[j]]).as_matrix()[0]
            t = velo[k[j], :3, 3] + w[j] * (velo[k[j] + 1, :3, 3] - velo[k[j], :3, 3])
            world[j] = R @ raw[j] + t
        T = velo[i]
        np.testing.assert_allclose(sw.points @ T[:3, :3].T + T[:3, 3], world, atol=2e-4)
        assert np.abs(sw.points - raw).max() > 0.01  # the ego moved during the scan
    log.sweep(0), log.sweep(N_SCANS - 1)  # the half-scans beyond the poses extrapolate


def test_dataset_windows_use_the_paper_defaults(tmp_path, gen):
    write_sequence(tmp_path, np.random.default_rng(gen.initial_seed()))
    ds = KittiDataset(tmp_path)
    assert len(ds) == N_SCANS - 54  # 24 sweeps of history and 30 of future
    s = ds[0]
    np.testing.assert_allclose(np.unique(s["points"][:, 3].numpy()), [-2.4, -1.8, -1.2, -0.6, 0.0], atol=1e-3)
    assert int(s["rays_sweep"].max()) == 30 and "boxes" not in s


def test_bad_files_are_named(tmp_path, gen):
    write_sequence(tmp_path, np.random.default_rng(gen.initial_seed()))
    scan = tmp_path / "sequences" / "07" / "velodyne" / "000003.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    log = load_kitti_sequence(tmp_path, "07")
    with pytest.raises(ValueError, match=rf"{scan}: truncated scan"):
        log.sweep(3)
    times = tmp_path / "sequences" / "07" / "times.txt"
    times.write_text("\n".join(times.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(ValueError, match="59 times and 60 poses differ"):
        load_kitti_sequence(tmp_path, "07")
    calib = tmp_path / "sequences" / "07" / "calib.txt"
    calib.write_text("P0: 1 2 3\n")
    times.write_text("\n".join(f"{0.1 * i}" for i in range(N_SCANS)) + "\n")
    with pytest.raises(ValueError, match=rf"{calib}: no Tr line"):
        load_kitti_sequence(tmp_path, "07")


def test_nan_points_are_dropped_and_counted(tmp_path, gen):
    _, _, scans = write_sequence(tmp_path, np.random.default_rng(gen.initial_seed()))
    bad = scans[5].copy()
    bad[[1, 2], 0] = np.nan
    f = tmp_path / "sequences" / "07" / "velodyne" / "000005.bin"
    bad.tofile(f)
    with pytest.warns(UserWarning, match=rf"{f}: dropped 2 of {len(bad)} points"):
        sw = load_kitti_sequence(tmp_path, "07").sweep(5)
    assert sw.dropped == 2 and len(sw) == len(bad) - 2


def test_azimuth_offsets_follow_a_clockwise_spin():
    xyz = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0], [-1.0, 1e-9, 0]])
    np.testing.assert_allclose(azimuth_offsets(xyz), [0.0, 0.025, -0.025, -0.05], atol=1e-9)
