"""KITTI Odometry: ``sequences/<seq>/{velodyne/NNNNNN.bin, calib.txt, times.txt}`` and
``poses/<seq>.txt``.

The ego frame is the Velodyne frame (x forward, y left, z up). ``poses/<seq>.txt`` holds, per scan,
the 3x4 pose of camera 0 in the camera-0 frame of the first scan; ``calib.txt``'s ``Tr`` maps
Velodyne to camera 0, so world_SE3_velo = Tr^-1 @ P @ Tr (world = the first scan's Velodyne frame).
KITTI has no per-point stamps: the HDL-64E spins clockwise seen from above at 10 Hz and faces
forward at the scan's time stamp, so a point at azimuth a = atan2(y, x) was emitted a / (2 pi) of
a turn before it (offset -a / (2 pi) * 0.1 s). Scans are not motion-compensated; each point is moved
into the ego frame at the scan's time stamp with the poses interpolated to its emission time.
"""

from pathlib import Path
from typing import Optional

import numpy as np

from uno.data.files import read_float32_records
from uno.data.log import Log, PoseTrajectory, make_sweep
from uno.data.transforms import se3_inverse
from uno.data.windows import WindowConfig, WindowDataset

SCAN_PERIOD_S = 0.1


def read_velodyne_bin(path: Path) -> np.ndarray:
    """float32 [N, 4] (x, y, z, reflectance) of a KITTI .bin scan."""
    return read_float32_records(path, 4, "scan")


def _read_rows(path: Path, width: int) -> np.ndarray:
    """Whitespace-separated floats, ``width`` per line."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if any(len(r) != width for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) != width)
        raise ValueError(f"{path}: line {bad + 1} has {len(rows[bad])} values, expected {width}")
    try:
        return np.array(rows, dtype=np.float64).reshape(-1, width)
    except ValueError as e:
        raise ValueError(f"{path}: not numeric ({e})") from e


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 Velodyne-to-camera-0 transform ``Tr`` of a calib.txt."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            v = values.split()
            if len(v) != 12:
                raise ValueError(f"{path}: Tr has {len(v)} values, expected 12")
            T = np.eye(4)
            T[:3, :] = np.array(v, np.float64).reshape(3, 4)
            return T
    raise ValueError(f"{path}: no Tr line")


def azimuth_offsets(xyz: np.ndarray) -> np.ndarray:
    """Emission time of each point relative to the scan's stamp, seconds in [-0.05, 0.05]."""
    return -np.arctan2(xyz[:, 1], xyz[:, 0]) / (2 * np.pi) * SCAN_PERIOD_S


def load_kitti_sequence(root, sequence: str) -> Log:
    """KITTI Odometry sequence ``sequence`` (e.g. "00") under ``root`` as a :class:`Log`."""
    root = Path(root)
    seq_dir = root / "sequences" / sequence
    scans = sorted((seq_dir / "velodyne").glob("*.bin"))
    if not scans:
        raise FileNotFoundError(f"{seq_dir / 'velodyne'}: no .bin scans")
    times = _read_rows(seq_dir / "times.txt", 1)[:, 0]
    P = _read_rows(root / "poses" / f"{sequence}.txt", 12)
    if not len(scans) == len(times) == len(P):
        raise ValueError(f"{seq_dir}: {len(scans)} scans, {len(times)} times and {len(P)} poses "
                         "differ in number")
    Tr = read_calib_tr(seq_dir / "calib.txt")
    cam = np.tile(np.eye(4), (len(P), 1, 1))
    cam[:, :3, :] = P.reshape(-1, 3, 4)
    velo = se3_inverse(Tr) @ cam @ Tr
    stamps = np.round(times * 1e9).astype(np.int64)
    poses = PoseTrajectory.from_matrices(stamps, velo, source=str(root / "poses" / f"{sequence}.txt"),
                                         extrapolate_ns=round(SCAN_PERIOD_S / 2 * 1e9))

    def load(i: int):
        raw = read_velodyne_bin(scans[i])
        xyz = raw[:, :3].astype(np.float64)
        offset = azimuth_offsets(xyz)
        finite = np.isfinite(xyz).all(1)
        # De-skew: each point from the sensor frame at its emission time to the one at the stamp.
        emit = stamps[i] + np.round(np.where(finite, offset, 0) * 1e9).astype(np.int64)
        T = se3_inverse(poses.matrix(stamps[i])) @ poses.matrix(emit)
        xyz = np.einsum("nij,nj->ni", T[:, :3, :3], np.where(finite[:, None], xyz, 0)) + T[:, :3, 3]
        xyz[~finite] = np.nan
        return make_sweep(stamps[i], xyz, offset, np.zeros(len(xyz), np.int64), source=str(scans[i]))

    return Log(dataset="kitti", log_id=sequence, sensor_names=("velodyne",), extrinsics=np.eye(4)[None],
               poses=poses, sweep_timestamps_ns=stamps, load_sweep=load)


class KittiDataset(WindowDataset):
    """Windows of KITTI Odometry sequences (default: every sequence with poses; 5 at 0.6 s)."""

    def __init__(self, root, sequences=None, cfg: Optional[WindowConfig] = None):
        root = Path(root)
        if sequences is None:
            sequences = sorted(p.stem for p in (root / "poses").glob("*.txt"))
            if not sequences:
                raise FileNotFoundError(f"{root / 'poses'}: no <sequence>.txt pose files")
        super().__init__([load_kitti_sequence(root, s) for s in sequences],
                         cfg or WindowConfig.preset("kitti"))
