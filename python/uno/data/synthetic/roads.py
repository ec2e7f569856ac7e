"""Road network of the synthetic town: polylines with lanes, a bike lane, parking and sidewalks.

A road's cross-section from its centreline outwards (each side): ``lanes`` driving lanes, a bike
lane, a parking strip, then the raised sidewalk. Traffic drives on the right: lane i of the
direction of increasing s has lateral offset -(i + 0.5) * lane_width (left of the centreline is +).
"""

from dataclasses import dataclass
from typing import List

import numpy as np

from uno.data.synthetic.config import WorldConfig

SAMPLE_M = 2.0  # spacing of centreline samples


@dataclass
class Road:
    """points: float64 [n, 2] centreline every ~2 m; s: [n] arclength; heading: [n] radians."""

    points: np.ndarray
    lanes: int
    cfg: WorldConfig

    def __post_init__(self):
        d = np.diff(self.points, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        h = np.arctan2(d[:, 1], d[:, 0])
        self.heading = np.unwrap(np.concatenate([h, h[-1:]]))

    @property
    def length(self) -> float:
        """Centreline arclength, metres."""
        return float(self.s[-1])

    @property
    def lane_edge(self) -> float:
        """Lateral distance from the centreline to the outer edge of the driving lanes."""
        return self.lanes * self.cfg.lane_width_m

    @property
    def curb(self) -> float:
        """Lateral distance from the centreline to the curb (start of the sidewalk)."""
        return self.lane_edge + self.cfg.bike_lane_m + self.cfg.parking_m

    def frame(self, s):
        """Positions [..., 2] and headings [...] at arclengths s (clamped to the road)."""
        s = np.clip(s, 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.points[:, 0]),
                       np.interp(s, self.s, self.points[:, 1])], -1)
        return xy, np.interp(s, self.s, self.heading)

    def at(self, s, lateral):
        """World positions [..., 2] at arclength s and lateral offset (left positive)."""
        xy, h = self.frame(s)
        lateral = np.asarray(lateral, np.float64)
        return xy + lateral[..., None] * np.stack([-np.sin(h), np.cos(h)], -1)

    def lane_offset(self, lane: int) -> float:
        """Lateral offset of lane ``lane`` (0 = inner) for travel along increasing s."""
        return -(lane + 0.5) * self.cfg.lane_width_m


def make_roads(cfg: WorldConfig, rng: np.random.Generator) -> List[Road]:
    """The curved main road (roads[0], along x from 0) and cross streets through it."""
    x = np.arange(0.0, cfg.road_length_m + SAMPLE_M, SAMPLE_M)
    phase = rng.uniform(0, 2 * np.pi)
    y = cfg.curve_amplitude_m * (np.sin(2 * np.pi * x / cfg.curve_wavelength_m + phase) - np.sin(phase))
    main = Road(np.stack([x, y], 1), cfg.lanes_main, cfg)
    roads = [main]
    if cfg.cross_streets:
        spacing = main.length / (cfg.cross_streets + 1)
        for k in range(cfg.cross_streets):
            s_int = spacing * (k + 1) + rng.uniform(-0.2, 0.2) * spacing
            c, h = main.frame(s_int)
            angle = h + np.pi / 2 + rng.uniform(-0.25, 0.25)  # not always perpendicular
            u = np.arange(-cfg.cross_length_m / 2, cfg.cross_length_m / 2 + SAMPLE_M, SAMPLE_M)
            pts = c + u[:, None] * np.array([np.cos(angle), np.sin(angle)])
            roads.append(Road(pts, cfg.lanes_cross, cfg))
    return roads


def distance_to_roads(roads: List[Road], xy: np.ndarray) -> np.ndarray:
    """Distance [N, R] from points [N, 2] to each road's centreline (to its nearest sample)."""
    from scipy.spatial import cKDTree

    out = np.empty((len(xy), len(roads)))
    for j, r in enumerate(roads):
        out[:, j] = cKDTree(r.points).query(xy)[0]
    return out


def clear_of_other_roads(roads: List[Road], own: int, xy: np.ndarray, margin: float) -> np.ndarray:
    """bool [N]: points at least ``margin`` beyond the sidewalk of every road but ``own``
    (own = -1 checks all roads)."""
    d = distance_to_roads(roads, xy)
    reach = np.array([r.curb + r.cfg.sidewalk_m + margin for r in roads])
    ok = d >= reach
    if own >= 0:
        ok[:, own] = True
    return ok.all(1)
