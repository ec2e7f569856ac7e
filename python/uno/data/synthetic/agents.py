"""Agents of the synthetic town: classes, shapes, paths, speed profiles and trajectories.

Vehicles follow lanes keeping speed, braking to a stop and starting again, accelerating, changing
lane or turning into a cross street; followers never close on the vehicle ahead in their lane.
Pedestrians walk along sidewalks or cross the road; cyclists ride the bike lanes; parked cars stand
in the parking strips. Trajectories are sampled every ``trajectory_dt_s`` and interpolated
linearly (position and unwrapped yaw): that interpolation *is* the motion, for the LiDAR and the
occupancy oracle alike.
"""

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from uno.data.synthetic.config import WorldConfig
from uno.data.synthetic.primitives import BOX, CYLINDER, SPHEROID, Primitives
from uno.data.synthetic.roads import Road, clear_of_other_roads

CLASS_NAMES = ("car", "truck", "bus", "pedestrian", "cyclist")
CAR, TRUCK, BUS, PEDESTRIAN, CYCLIST = range(len(CLASS_NAMES))
MOVING_SPEED = 0.5  # m/s: an agent faster than this is "moving"
EGO_SIZE = (4.8, 1.9, 1.6)  # length, width, height of the ego car, metres
EGO_CLEARANCE_M = 0.5  # no agent comes closer than this to the ego's footprint


def sample_size(cls: int, rng: np.random.Generator) -> Tuple[float, float, float]:
    """(length, width, height) in metres of a random agent of class ``cls``."""
    lo, hi = {CAR: ((4.0, 1.75, 1.4), (5.0, 2.0, 1.75)), TRUCK: ((6.0, 2.3, 2.8), (9.5, 2.55, 3.8)),
              BUS: ((10.5, 2.5, 3.0), (13.0, 2.6, 3.4)), PEDESTRIAN: ((0.5, 0.5, 1.5), (0.8, 0.7, 1.95)),
              CYCLIST: ((1.6, 0.55, 1.6), (1.9, 0.7, 1.9))}[cls]
    return tuple(rng.uniform(lo, hi))


def agent_parts(cls: int, size, owner: int) -> List[tuple]:
    """Solids (Primitives rows) making up an agent, in its frame (x forward, z up from the ground)."""
    l, w, h = size

    def box(x, z0, z1, hl, hw):
        return (BOX, owner, (x, 0.0, (z0 + z1) / 2), 0.0, (hl, hw, (z1 - z0) / 2))

    if cls == CAR:
        return [box(0.0, 0.15, 0.6 * h, l / 2, w / 2), box(-0.06 * l, 0.6 * h, h, 0.27 * l, 0.45 * w)]
    if cls == TRUCK:
        return [box(0.38 * l, 0.35, 0.85 * h, 0.12 * l, w / 2), box(-0.12 * l, 0.45, h, 0.38 * l, w / 2),
                box(0.0, 0.35, 0.9, 0.5 * l, 0.4 * w)]
    if cls == BUS:
        return [box(0.0, 0.3, h, l / 2, w / 2)]
    head = 0.12
    if cls == PEDESTRIAN:
        return [(CYLINDER, owner, (0.0, 0.0, (h - 2 * head) / 2), 0.0, (0.2, 0.2, (h - 2 * head) / 2)),
                (SPHEROID, owner, (0.0, 0.0, h - head), 0.0, (0.1, 0.1, head))]
    if cls == CYCLIST:
        rider = (0.75, h - 2 * head)
        return [box(0.0, 0.05, 1.0, l / 2, 0.08),
                (CYLINDER, owner, (-0.1, 0.0, sum(rider) / 2), 0.0, (0.22, 0.22, (rider[1] - rider[0]) / 2)),
                (SPHEROID, owner, (-0.05, 0.0, h - head), 0.0, (0.1, 0.1, head))]
    raise ValueError(f"unknown agent class {cls}")


@dataclass
class Trajectories:
    """Planar poses of A agents sampled every dt seconds from t = 0: x, y, yaw (unwrapped), [A, T]."""

    dt: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray

    def _lerp(self, arr, a, t):
        f = np.clip(np.asarray(t, np.float64) / self.dt, 0.0, arr.shape[1] - 1)
        i = np.minimum(f.astype(np.int64), arr.shape[1] - 2)
        w = f - i
        return arr[a, i] * (1 - w) + arr[a, i + 1] * w

    def pose(self, a, t):
        """x, y, yaw of agents ``a`` at times ``t`` (seconds, clamped to the sampled span)."""
        return self._lerp(self.x, a, t), self._lerp(self.y, a, t), self._lerp(self.yaw, a, t)

    def speed(self, a, t):
        """Speed (m/s) of agents ``a`` at times ``t``: that of the sample interval holding t."""
        if not hasattr(self, "_speed"):
            self._speed = np.hypot(np.diff(self.x, axis=1), np.diff(self.y, axis=1)) / self.dt
        v = self._speed
        f = np.clip(np.asarray(t, np.float64) / self.dt, 0.0, v.shape[1] - 1e-9)
        return v[a, np.minimum(f.astype(np.int64), v.shape[1] - 1)]


class Path:
    """A polyline in travel order; position and heading at arclength s (clamped at the ends)."""

    def __init__(self, points: np.ndarray):
        d = np.diff(points, axis=0)
        keep = np.concatenate([[True], np.hypot(d[:, 0], d[:, 1]) > 1e-6])
        self.points = points[keep]
        d = np.diff(self.points, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.heading = np.concatenate([h, h[-1:]])

    @property
    def length(self) -> float:
        """Total arclength, metres."""
        return float(self.s[-1])

    def sample(self, s):
        """(x, y, heading) at arclengths ``s`` [...] (metres, clamped to [0, length]); each [...], radians."""
        s = np.clip(s, 0.0, self.length)
        return (np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1]),
                np.interp(s, self.s, self.heading))


def lane_path(road: Road, direction: int, lateral) -> Path:
    """Path along ``road`` in ``direction`` (+1 increasing s) at lateral offset ``lateral`` (left of
    the travel direction positive; scalar or one value per centreline sample)."""
    lat = np.broadcast_to(np.asarray(lateral, np.float64), road.s.shape)
    pts = road.at(road.s, lat * direction)
    return Path(pts if direction > 0 else pts[::-1])


def turn_path(main: Path, s_turn: float, exit: Path, s_exit: float) -> Path:
    """``main`` up to s_turn, a cubic Hermite curve, then ``exit`` from s_exit on."""
    x0, y0, h0 = main.sample(s_turn)
    x1, y1, h1 = exit.sample(s_exit)
    scale = np.hypot(x1 - x0, y1 - y0)
    u = np.linspace(0, 1, 16)[:, None]
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    curve = (h00 * [x0, y0] + h10 * scale * np.array([np.cos(h0), np.sin(h0)])
             + h01 * [x1, y1] + h11 * scale * np.array([np.cos(h1), np.sin(h1)]))
    return Path(np.concatenate([main.points[main.s < s_turn], curve, exit.points[exit.s > s_exit]]))


def speed_profile(behaviour: str, v0: float, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Speed (m/s) at times t for ``keep``, ``brake`` (stop, wait, go again) or ``accelerate``."""
    T = t[-1]
    if behaviour == "keep":
        return v0 * (1 + 0.05 * np.sin(2 * np.pi * t / rng.uniform(5, 15) + rng.uniform(0, 6.3)))
    if behaviour == "brake":
        tb, dec, acc = rng.uniform(0, 0.6 * T), rng.uniform(1.5, 4.0), rng.uniform(1.0, 2.5)
        tr = tb + v0 / dec + rng.uniform(1.0, 6.0)
        return np.where(t < tb, v0, np.where(t < tr, np.maximum(v0 - dec * (t - tb), 0.0),
                                             np.minimum(v0, acc * np.maximum(t - tr, 0.0))))
    if behaviour == "accelerate":
        ta, acc, v_start = rng.uniform(0, 0.5 * T), rng.uniform(1.0, 2.5), rng.uniform(0, 0.5) * v0
        return np.minimum(v0, v_start + acc * np.maximum(t - ta, 0.0))
    raise ValueError(f"unknown behaviour {behaviour}")


def _arclength(s0: float, v: np.ndarray, dt: float) -> np.ndarray:
    return s0 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)])


@dataclass
class _Agent:
    cls: int
    size: tuple
    path: Path
    s: np.ndarray  # arclength along path at every trajectory sample
    group: object = None  # lane-keepers of one lane share a group: they keep their distance
    is_ego: bool = False


def _follow(agents: List[_Agent]) -> None:
    """Followers stay a car length plus 2 m behind the agent ahead on the same lane path."""
    groups = {}
    for a in agents:
        if a.group is not None:
            groups.setdefault(a.group, []).append(a)
    for members in groups.values():
        members.sort(key=lambda a: -a.s[0])
        for lead, f in zip(members, members[1:]):
            f.s = np.minimum(f.s, lead.s - (lead.size[0] + f.size[0]) / 2 - 2.0)


def _spawn_positions(length: float, gap: Tuple[float, float], rng, extent: float = 5.0):
    s, out = rng.uniform(0, gap[1]), []
    while s < length - extent:
        out.append(s)
        s += extent + rng.uniform(*gap)
    return out


def make_agents(roads: List[Road], cfg: WorldConfig, rng: np.random.Generator):
    """(class_id [A], size [A, 3], parts, Trajectories of the agents, Trajectories of the ego)."""
    t = np.arange(0.0, cfg.duration_s + cfg.trajectory_dt_s / 2, cfg.trajectory_dt_s)
    agents: List[_Agent] = []
    main = roads[0]

    def vehicle_class():
        return rng.choice([CAR, TRUCK, BUS], p=[0.8, 0.13, 0.07])

    # Ego: a lane of the main road, going along increasing s.
    ego_lane = int(rng.integers(main.lanes))
    ego_group = (0, 1, ego_lane)
    ego_path = lane_path(main, 1, main.lane_offset(ego_lane))
    ego_v = speed_profile(rng.choice(["keep", "accelerate"]), rng.uniform(*cfg.ego_speed), t, rng)
    ego_s0 = rng.uniform(0.2, 0.3) * ego_path.length
    agents.append(_Agent(CAR, EGO_SIZE, ego_path, _arclength(ego_s0, ego_v, cfg.trajectory_dt_s),
                         ego_group, is_ego=True))

    for ri, road in enumerate(roads):
        for direction in (1, -1):
            for lane in range(road.lanes):
                path = lane_path(road, direction, road.lane_offset(lane))
                for s0 in _spawn_positions(path.length, cfg.vehicle_gap_m, rng, 7.0):
                    if (ri, direction, lane) == ego_group and abs(s0 - ego_s0) < 12:
                        continue
                    cls = vehicle_class()
                    behaviour = rng.choice(["keep", "brake", "accelerate", "lane_change", "turn"],
                                           p=[0.45, 0.2, 0.15, 0.12, 0.08])
                    own_path, group = path, (ri, direction, lane)
                    if behaviour == "lane_change" and road.lanes > 1:
                        other = (lane + 1) % road.lanes
                        s_lc = s0 + rng.uniform(10, 120)
                        w = np.clip((road.s if direction > 0 else road.length - road.s) - s_lc, 0, 40) / 40
                        w = w * w * (3 - 2 * w)
                        own_path = lane_path(road, direction, road.lane_offset(lane) * (1 - w)
                                             + road.lane_offset(other) * w)
                        group = None
                    elif behaviour == "turn" and ri == 0 and len(roads) > 1:
                        own_path, group = _turn(roads, path, s0, direction, rng), None
                    v0 = rng.uniform(6.0, 14.0) if cls == CAR else rng.uniform(5.0, 11.0)
                    prof = behaviour if behaviour in ("brake", "accelerate") else "keep"
                    v = speed_profile(prof, v0, t, rng)
                    agents.append(_Agent(cls, sample_size(cls, rng), own_path,
                                         _arclength(s0, v, cfg.trajectory_dt_s), group))
            # Cyclists in the bike lane, pedestrians on the sidewalk.
            bike = lane_path(road, direction, -(road.lane_edge + cfg.bike_lane_m / 2))
            for s0 in _spawn_positions(bike.length, cfg.cyclist_gap_m, rng, 2.0):
                v = speed_profile(rng.choice(["keep", "brake"], p=[0.8, 0.2]), rng.uniform(3, 7), t, rng)
                agents.append(_Agent(CYCLIST, sample_size(CYCLIST, rng), bike,
                                     _arclength(s0, v, cfg.trajectory_dt_s), (ri, direction, "bike")))
            for s0 in _spawn_positions(road.length, cfg.pedestrian_gap_m, rng, 1.0):
                lat = -(road.curb + cfg.sidewalk_m * rng.uniform(0.25, 0.75))
                walk = lane_path(road, direction, lat)
                v = speed_profile(rng.choice(["keep", "brake"], p=[0.7, 0.3]), rng.uniform(0.8, 1.7), t, rng)
                agents.append(_Agent(PEDESTRIAN, sample_size(PEDESTRIAN, rng), walk,
                                     _arclength(s0, v, cfg.trajectory_dt_s)))
        for _ in range(cfg.crossings_per_street):
            agents.append(_crosser(road, cfg, rng, t))

    _follow(agents)
    agents += _parked(roads, cfg, rng, len(t))
    ego = [a for a in agents if a.is_ego]
    # Lane changers, turners and crossing pedestrians follow no one: drop those that would drive
    # through the ego, whose LiDAR would then sit inside them and see almost nothing.
    others = [a for a in agents if not a.is_ego and not _ever_overlaps(a, ego[0], EGO_CLEARANCE_M)]
    parts = Primitives.from_rows([row for i, a in enumerate(others)
                                  for row in agent_parts(a.cls, a.size, i)])
    return (np.array([a.cls for a in others], np.int64), np.array([a.size for a in others]), parts,
            _trajectories(others, cfg.trajectory_dt_s), _trajectories(ego, cfg.trajectory_dt_s))


def footprints_overlap(a, b, margin: float = 0.0) -> np.ndarray:
    """bool [...]: do the planar rectangles a and b overlap once b grows by ``margin`` on each side?

    a, b: (x, y, yaw, length, width) tuples of broadcastable arrays (metres, radians). Separating
    axis test on the four edge normals, exact for rectangles.
    """
    boxes = [(np.asarray(h, np.float64), np.asarray(l) / 2 + m, np.asarray(w) / 2 + m)
             for (_, _, h, l, w), m in ((a, 0.0), (b, margin))]
    dx, dy = np.asarray(b[0]) - a[0], np.asarray(b[1]) - a[1]
    separated = np.zeros(np.broadcast(dx, dy, boxes[0][0], boxes[1][0]).shape, bool)
    for heading, _, _ in boxes:
        for normal in (heading, heading + np.pi / 2):
            nx, ny = np.cos(normal), np.sin(normal)
            reach = sum(hl * np.abs(np.cos(h) * nx + np.sin(h) * ny) + hw * np.abs(np.cos(h) * ny - np.sin(h) * nx)
                        for h, hl, hw in boxes)
            separated |= np.abs(dx * nx + dy * ny) > reach
    return ~separated


def _ever_overlaps(agent: _Agent, ego: _Agent, margin: float) -> bool:
    """Does ``agent``'s footprint come within ``margin`` of the ego's at any trajectory sample?"""
    pose = lambda a: (*a.path.sample(a.s), a.size[0], a.size[1])  # noqa: E731
    return bool(footprints_overlap(pose(agent), pose(ego), margin).any())


def _turn(roads: List[Road], path: Path, s0: float, direction: int, rng) -> Path:
    """A path that leaves the main-road lane ``path`` into the next cross street ahead of s0."""
    ahead = []
    for cross in roads[1:]:
        c = cross.frame(cross.length / 2)[0]
        s_int = path.s[np.argmin(np.hypot(*(path.points - c).T))]
        if s_int > s0 + 20:
            ahead.append((s_int, cross))
    if not ahead:
        return path
    s_int, cross = min(ahead, key=lambda a: a[0])
    d = int(rng.choice([1, -1]))
    exit = lane_path(cross, d, cross.lane_offset(0))
    s_exit = exit.s[np.argmin(np.hypot(*(exit.points - path.sample(s_int)[:2]).T))] + 10.0
    return turn_path(path, s_int - 12.0, exit, s_exit)


def _crosser(road: Road, cfg: WorldConfig, rng, t) -> _Agent:
    """A pedestrian walking along the sidewalk, crossing the road, and walking on."""
    s_c = rng.uniform(0.1, 0.9) * road.length
    side = rng.choice([1, -1])
    lat = side * (road.curb + cfg.sidewalk_m / 2)
    before = road.at(s_c - np.linspace(rng.uniform(3, 20), 0, 8), np.full(8, lat))
    across = road.at(np.full(8, s_c), np.linspace(lat, -lat, 8))
    after = road.at(s_c + np.linspace(0, 30, 8), np.full(8, -lat))
    v = speed_profile("keep", rng.uniform(0.9, 1.8), t, rng)
    return _Agent(PEDESTRIAN, sample_size(PEDESTRIAN, rng), Path(np.concatenate([before, across, after])),
                  _arclength(rng.uniform(0, 5), v, cfg.trajectory_dt_s))


def _parked(roads: List[Road], cfg: WorldConfig, rng, n_t: int) -> List[_Agent]:
    """Parked cars (and some trucks) in the parking strips, away from intersections."""
    out = []
    for ri, road in enumerate(roads):
        for side in (1, -1):
            slots = np.arange(3.5, road.length - 3.5, 6.5)
            keep = rng.random(len(slots)) < cfg.parked_probability
            lat = side * (road.lane_edge + cfg.bike_lane_m + cfg.parking_m / 2)
            xy = road.at(slots, np.full(len(slots), lat))
            keep &= clear_of_other_roads(roads, ri, xy, margin=3.0)
            for s in slots[keep]:
                cls = CAR if rng.random() < 0.9 else TRUCK
                size = sample_size(cls, rng)
                if cls == CAR or size[0] < 6.4:
                    heading = road.frame(s)[1] + (0.0 if rng.random() < 0.8 else np.pi)
                    p = road.at(s, lat)
                    stub = Path(np.stack([p, p + 0.01 * np.array([np.cos(heading), np.sin(heading)])]))
                    out.append(_Agent(cls, size, stub, np.zeros(n_t)))
    return out


def _trajectories(agents: List[_Agent], dt: float) -> Trajectories:
    if not agents:
        z = np.zeros((0, 2))
        return Trajectories(dt, z, z, z)
    x, y, yaw = zip(*(a.path.sample(a.s) for a in agents))
    return Trajectories(dt, np.stack(x), np.stack(y), np.stack(yaw))
