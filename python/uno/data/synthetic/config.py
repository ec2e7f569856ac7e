"""Configuration of the synthetic driving world, its LiDAR and the logs drawn from it."""

from dataclasses import dataclass, field, replace
from typing import Optional, Tuple

from uno.data.windows import WindowConfig
from uno.registry import named_preset


@dataclass
class LidarConfig:
    """A spinning multi-beam LiDAR rig: one or two sensors sharing one spin axis (as AV2's up and
    down VLP-32C), firing all beams of a column at once.

    mounts: (x, y, z) of each sensor in the ego frame, metres (all sensors share x and y);
    elevation_deg: (lowest, highest) beam elevation per sensor, beams denser near the horizon;
    beams: beams per sensor; columns: firings per turn; rate_hz: turns per second;
    range_noise_m: std of the Gaussian range noise; dropout: probability a return is lost.
    """

    names: Tuple[str, ...] = ("up_lidar", "down_lidar")
    mounts: Tuple[Tuple[float, float, float], ...] = ((1.35, 0.0, 1.64), (1.35, 0.0, 1.53))
    elevation_deg: Tuple[Tuple[float, float], ...] = ((-25.0, 15.0), (-30.0, 10.0))
    beams: int = 32
    columns: int = 1800
    rate_hz: float = 10.0
    min_range_m: float = 1.0
    max_range_m: float = 200.0
    range_noise_m: float = 0.02
    dropout: float = 0.03

    def __post_init__(self):
        n = len(self.names)
        if not (1 <= n == len(self.mounts) == len(self.elevation_deg)):
            raise ValueError(f"LidarConfig: names, mounts and elevation_deg must have the same "
                             f"length >= 1, got {n}, {len(self.mounts)}, {len(self.elevation_deg)}")
        if any(m[:2] != self.mounts[0][:2] for m in self.mounts):
            raise ValueError(f"LidarConfig: all mounts must share x and y (one spin axis), got "
                             f"{self.mounts}")
        if self.beams < 1 or self.columns < 8 or self.rate_hz <= 0:
            raise ValueError(f"LidarConfig: need beams >= 1, columns >= 8, rate_hz > 0, got "
                             f"{self.beams}, {self.columns}, {self.rate_hz}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"LidarConfig: dropout must be in [0, 1), got {self.dropout}")


@dataclass
class WorldConfig:
    """Procedural town: a curved main road crossed by side streets, with sidewalks, buildings,
    poles, trees, parked cars and moving agents; lengths in metres, speeds in m/s."""

    road_length_m: float = 600.0
    curve_amplitude_m: float = 30.0
    curve_wavelength_m: float = 450.0
    cross_streets: int = 4
    cross_length_m: float = 300.0
    lanes_main: int = 2
    lanes_cross: int = 1
    lane_width_m: float = 3.5
    bike_lane_m: float = 1.5
    parking_m: float = 2.3
    sidewalk_m: float = 3.5
    curb_m: float = 0.15
    parked_probability: float = 0.35
    vehicle_gap_m: Tuple[float, float] = (6.0, 30.0)
    pedestrian_gap_m: Tuple[float, float] = (3.0, 18.0)
    cyclist_gap_m: Tuple[float, float] = (25.0, 90.0)
    crossings_per_street: int = 3
    ego_speed: Tuple[float, float] = (6.0, 12.0)
    duration_s: float = 20.0
    trajectory_dt_s: float = 0.05


@dataclass
class SyntheticConfig:
    """Several logs of the synthetic world (log i uses seed ``seed + i``) and their windows.

    cache_sweeps: keep every rendered sweep in memory (each window re-reads about ten sweeps, and
    rendering is most of a window's cost; the small preset's logs take ~30 MB each).
    cache_dir: a folder (``~`` expanded) where every rendered sweep is written once and read back by
    later runs and DataLoader workers (``uno.data.synthetic.cache``; the paper rig's logs take
    ~0.8 GB each); None renders on demand.
    """

    world: WorldConfig = field(default_factory=WorldConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    window: WindowConfig = field(default_factory=lambda: WindowConfig.preset("synthetic"))
    logs: int = 4
    seed: int = 0
    cache_sweeps: bool = False
    cache_dir: Optional[str] = None

    @classmethod
    def preset(cls, name: str) -> "SyntheticConfig":
        """``paper``: AV2-like rig (2 x 32 beams, 1800 columns, ~100k points per sweep);
        ``small``: a light rig and short logs for CPU runs and tests; ``cpu``: the small rig with a 14 m
        range and a slow ego (the CPU study's)."""
        return named_preset(PRESETS, name, "SyntheticConfig.preset")


PRESETS = {"paper": SyntheticConfig(),
           "small": SyntheticConfig(world=replace(WorldConfig(), duration_s=8.0),
                                    lidar=replace(LidarConfig(), beams=16, columns=500),
                                    window=WindowConfig(history=3, interval_s=0.3, horizon_s=1.0), logs=2,
                                    cache_sweeps=True),
           # The CPU study's rig: the small rig seeing 14 m from an ego driving 2-4 m/s, so that every
           # return of a 3 s window lies inside the `cpu` model's ROI (uno.model.config).
           "cpu": SyntheticConfig(world=replace(WorldConfig(), duration_s=8.0, ego_speed=(2.0, 4.0)),
                                  lidar=replace(LidarConfig(), beams=16, columns=500, max_range_m=14.0),
                                  window=WindowConfig(history=3, interval_s=0.3, horizon_s=3.0, future_stride=5),
                                  logs=2, cache_sweeps=True)}
