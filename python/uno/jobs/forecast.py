"""``uno forecast``: a trained model's forecasts on a user's logs (or held-out synthetic logs), per window.

For each of ``windows`` windows spread over the data (the model's own history: H sweeps ``interval_s``
apart, ending at the window's reference sweep t'), written under ``<out>/window_<k>/``:

- ``bev.npz``: BEV occupancy [T, rows, cols] at t = 0 and each forecast time, with the grid (``x_range``,
  ``y_range``, ``resolution``, ``height`` band, ``times``) and the window (``log_id``, ``timestamp_ns``);
  ``bev.png`` (every time) and ``bev.gif`` (one frame per time), with the oracle beside it on synthetic logs.
- ``points.npz``: per forecast time, the forecast point cloud ``pred_<t>`` [n, 3] and the LiDAR's real one
  ``true_<t>`` [n, 3] (m, ego frame at t'), along the rays of the recorded sweep nearest t.

and ``<out>/pointclouds.json``, every window's forecast rays in the Argoverse 2 challenge's format
(``uno.eval.av2_challenge``: ``rays[log_id][timestamp_ns]`` = per time ``[ox, oy, oz, dx, dy, dz, d]``), in the
ego frame at t' (m). Every ``ray_stride``-th ray of a sweep is forecast (the challenge scores a 10-20 % subset).
"""

import dataclasses
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch
from tqdm import tqdm

from uno.data import Av2Dataset, KittiDataset, NuScenesDataset, SyntheticConfig, SyntheticDataset, WindowConfig
from uno.eval.av2_challenge import SubmissionWriter
from uno.forecaster import Forecaster, band_maximum, bev_grid
from uno.jobs.common import HELD_OUT_SEED_OFFSET
from uno.loading.device import pick_device
from uno.model.weights import preset_of
from uno.viz.forecast import animate_forecast, plot_forecast

HORIZONS = {"av2": (0.6, 1.2, 1.8, 2.4, 3.0), "kitti": (0.6, 1.2, 1.8, 2.4, 3.0),
            "nuscenes": (0.5, 1.0, 1.5, 2.0, 2.5, 3.0), "synthetic": (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)}
"""Default forecast times (s) per dataset: the paper's horizons."""


class ForecastError(ValueError):
    """The data cannot give what the forecast needs (not a log, windows too short)."""


@dataclasses.dataclass
class ForecastOptions:
    """Settings of ``run_forecast``: windows, times (s after t'), BEV cell and height band (m), read-out."""

    windows: int = 4
    times: Optional[Tuple[float, ...]] = None  # s after t'; None: the dataset's HORIZONS
    resolution: Optional[float] = None  # BEV cell (m); None: two voxels of the model's BEV grid
    height: Tuple[float, float] = (0.25, 2.0)  # BEV height band (m)
    renderer: Optional[str] = None  # learned rendering head's state dict; None: threshold read-out
    tau: float = 0.5
    device: str = "auto"
    seed: int = 0  # held-out synthetic logs: seed HELD_OUT_SEED_OFFSET + seed
    ray_stride: int = 10
    progress: bool = True


def detect_dataset(folder: Path) -> str:
    """``av2``, ``kitti`` or ``nuscenes`` from a folder's layout; ForecastError naming what was looked for."""
    if next(folder.glob("**/city_SE3_egovehicle.feather"), None) is not None:
        return "av2"
    if (folder / "sequences").is_dir() and any((folder / "poses").glob("*.txt")):
        return "kitti"
    if any(folder.glob("v1.0-*/scene.json")):
        return "nuscenes"
    raise ForecastError(f"'{folder}' is not an AV2 log or root (no city_SE3_egovehicle.feather below it), a "
                        f"KITTI Odometry root (sequences/ and poses/*.txt) or a nuScenes root (v1.0-*/scene.json)")


def open_windows(data: Optional[str], forecaster: Forecaster, times: Optional[Tuple[float, ...]], seed: int):
    """(dataset of windows with the model's history and future sweeps to max(times), its name, the times)."""
    kind = "synthetic" if data is None else detect_dataset(Path(data))
    times = tuple(times or HORIZONS[kind])
    if not times or any(not t > 0 for t in times):
        raise ForecastError(f"forecast times must be positive seconds after t', got {times}")
    window = WindowConfig(history=int(forecaster.window["history"]), interval_s=float(forecaster.window["interval_s"]),
                          horizon_s=max(times))
    if kind == "synthetic":
        preset = "small" if preset_of(forecaster.cfg) == "small" else "paper"  # the world's rig and logs
        cfg = dataclasses.replace(SyntheticConfig.preset(preset), window=window, logs=1,
                                  seed=HELD_OUT_SEED_OFFSET + seed)
        dataset, name = SyntheticDataset(cfg), f"held-out synthetic log (seed {cfg.seed})"
    else:
        if kind == "nuscenes":
            version = sorted(p.parent.name for p in Path(data).glob("v1.0-*/scene.json"))[0]
            dataset = NuScenesDataset(data, version, cfg=window)
        else:
            dataset = {"av2": Av2Dataset, "kitti": KittiDataset}[kind](data, cfg=window)
        name = f"{kind} at {data}"
    if len(dataset) == 0:
        raise ForecastError(f"{name}: no window of {window.history} sweeps {window.interval_s:g} s apart followed "
                            f"by {window.horizon_s:g} s of sweeps (the logs are too short for this model and "
                            f"--times)")
    return dataset, name, times


def nearest_sweeps(rays_sweep: torch.Tensor, rays_time: torch.Tensor, times, where: str):
    """For each time, the id of the future sweep whose first ray is nearest it (within half a sweep's spacing)."""
    ids = [int(s) for s in torch.unique(rays_sweep) if s >= 1]
    starts = torch.tensor([float(rays_time[rays_sweep == s].min()) for s in ids])
    spacing = float(starts.diff().median()) if len(ids) > 1 else float("inf")
    chosen = []
    for t in times:
        k = int((starts - t).abs().argmin())
        if abs(float(starts[k]) - t) > spacing / 2 + 1e-6:
            raise ForecastError(f"{where}: no recorded sweep near t = {t:g} s (nearest at {float(starts[k]):.2f} s)")
        chosen.append(ids[k])
    return chosen


def run_forecast(checkpoint, data: Optional[str], out_dir, options: ForecastOptions = ForecastOptions()):
    """Writes the forecasts (module docstring) into ``out_dir``; returns the list of window folders."""
    out = Path(out_dir)
    forecaster = Forecaster.from_checkpoint(checkpoint, pick_device(options.device))
    renderer = forecaster.load_renderer(options.renderer) if options.renderer else None
    dataset, name, times = open_windows(data, forecaster, options.times, options.seed)
    count = min(options.windows, len(dataset))
    indices = sorted({round(i * (len(dataset) - 1) / max(1, count - 1)) for i in range(count)})
    readout = "learned renderer" if renderer is not None else f"first sample above tau = {options.tau:g}"
    print(f"forecasting {len(indices)} of {len(dataset)} windows of {name} at t = "
          f"{', '.join(format(t, 'g') for t in times)} s (point clouds: {readout}, every {options.ray_stride}th "
          f"ray); outputs in {out}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    folders = []
    # Rays with their depths ([ox, oy, oz, dx, dy, dz, d]): the file holds the forecast points on its own.
    with SubmissionWriter(out / "pointclouds.json", horizon=f"{max(times):g}s", with_rays=True) as writer:
        for k, index in enumerate(tqdm(indices, desc="forecast", unit="window", disable=not options.progress)):
            sample = dataset[index]
            meta = sample["meta"]
            folder = out / f"window_{k}"
            scene = forecaster.encode(sample["points"])
            bev = forecaster.bev(scene, resolution=options.resolution, times=(0.0, *times), height=options.height)
            truth = _oracle_bev(dataset, index, bev)
            title = f"{meta['log_id']} at {meta['timestamp_ns']}"
            bev.save_npz(folder / "bev.npz", log_id=np.array(meta["log_id"]),
                         timestamp_ns=np.array(meta["timestamp_ns"]),
                         **({} if truth is None else {"oracle": truth.numpy()}))
            plot_forecast(folder / "bev.png", sample["points"], bev.occupancy, truth, bev.extent, bev.times, title)
            animate_forecast(folder / "bev.gif", sample["points"], bev.occupancy, truth, bev.extent, bev.times, title)
            steps, clouds = [], {}
            sweeps = nearest_sweeps(sample["rays_sweep"], sample["rays_time"], times, f"{name}, window {index}")
            for t, sweep in zip(times, sweeps):
                sel = torch.nonzero(sample["rays_sweep"] == sweep).flatten()[::options.ray_stride]
                origins, ends = sample["rays_origin"][sel].double(), sample["rays_point"][sel].double()
                length = (ends - origins).norm(dim=1)
                keep = length > 0
                origins, ends, length, sel = origins[keep], ends[keep], length[keep], sel[keep]
                directions = (ends - origins) / length[:, None]
                depth = forecaster.ray_depths(scene, origins, directions, sample["rays_time"][sel], renderer,
                                              options.tau).double()
                steps.append(torch.cat([origins, directions, depth[:, None]], 1).numpy())
                clouds[f"pred_{t:g}"] = (origins + directions * depth[:, None]).float().numpy()
                clouds[f"true_{t:g}"] = ends.float().numpy()
            np.savez_compressed(folder / "points.npz", times=np.array(times), **clouds)
            writer.write(str(meta["log_id"]), str(meta["timestamp_ns"]), steps)
            folders.append(folder)
    print(f"wrote {len(folders)} windows (bev.npz/png/gif, points.npz) and {out / 'pointclouds.json'}")
    return folders


def _oracle_bev(dataset, index: int, bev) -> Optional[torch.Tensor]:
    """The synthetic world's exact occupancy on the forecast's grid (max over its heights), else None."""
    if not hasattr(dataset, "occupancy"):
        return None
    q = bev_grid(bev.extent, bev.resolution, bev.heights, bev.times)
    occupied = torch.as_tensor(dataset.occupancy(index, q.reshape(-1, 4)), dtype=torch.float32)
    return band_maximum(occupied.reshape(q.shape[:-1]))
