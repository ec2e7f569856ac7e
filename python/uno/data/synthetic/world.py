"""The synthetic driving world: roads, scenery, agents, the ego's drive, its LiDAR, and the exact
occupancy oracle occ(x, y, z, t) for the very solids the LiDAR sees.

World frame: metres, z up, the ground is the plane z = 0 (occupied below). Time: seconds from the
start of the log, which spans [0, duration_s]; poses are clamped outside it.
"""

from typing import Optional, Tuple

import numpy as np

from uno.data.log import Boxes, Log, PoseTrajectory
from uno.data.synthetic.agents import CLASS_NAMES, MOVING_SPEED, Trajectories, make_agents
from uno.data.synthetic.cache import SweepCache, world_key
from uno.data.synthetic.config import SyntheticConfig
from uno.data.synthetic.layout import make_static
from uno.data.synthetic.lidar import LidarRig, render_sweep
from uno.data.synthetic.primitives import BOX, Primitives, inside, posed, ragged_arange
from uno.data.synthetic.roads import make_roads
from uno.data.transforms import se3
from uno.data.windows import sweep_origins

CELL_M = 4.0  # spatial bucket of the oracle
BIN_S = 0.5  # temporal bucket of the oracle
BOX_RANGE_M = 150.0  # boxes are listed for agents this close to the ego


class SyntheticWorld:
    """A procedural world, deterministic from ``seed``.

    ``occupancy(xyz, t)`` and ``moving(xyz, t)`` answer for world points [N, 3] at times [N];
    ``sweep(k)`` renders LiDAR sweep k; ``log()`` wraps it all as a :class:`Log`.
    """

    def __init__(self, seed: int, config: Optional[SyntheticConfig] = None):
        self.seed = int(seed)
        self.config = config or SyntheticConfig()
        wcfg = self.config.world
        rng = np.random.default_rng([self.seed, 0])
        self.roads = make_roads(wcfg, rng)
        self.static = make_static(self.roads, wcfg, rng)
        self.agent_class, self.agent_size, parts, self.agents, self.ego = make_agents(self.roads, wcfg, rng)
        self.solids = Primitives.concat([self.static, parts])
        n = len(self.agent_class)
        # The boxes that annotate agents (and decide "moving"), as solids of their own.
        self.agent_boxes = Primitives(np.full(n, BOX, np.int8), np.arange(n), np.column_stack(
            [np.zeros((n, 2)), self.agent_size[:, 2] / 2]), np.zeros(n), self.agent_size / 2)
        self.rig = LidarRig(self.config.lidar)
        self.n_sweeps = int(np.floor(wcfg.duration_s / self.rig.period + 1e-9))
        self._sweeps = {}  # k -> (Sweep, labels) when config.cache_sweeps
        self._disk = (SweepCache(self.config.cache_dir, world_key(self.seed, wcfg, self.config.lidar))
                      if self.config.cache_dir else None)
        self._poses = None

    # --- time --------------------------------------------------------------------------------
    def sweep_timestamp_ns(self, k: int) -> int:
        """Start time of sweep k, integer nanoseconds (k rig periods after 0)."""
        return int(round(k * self.rig.period * 1e9))

    # --- LiDAR ----------------------------------------------------------------------------------
    def sweep(self, k: int):
        """(Sweep, hit label [N]) of sweep k: label = agent index, -1 scenery, -2 ground."""
        if not 0 <= k < self.n_sweeps:
            raise IndexError(f"synthetic world {self.seed}: sweep {k} outside [0, {self.n_sweeps})")
        if k in self._sweeps:
            return self._sweeps[k]
        rendered = self._disk.load(k) if self._disk is not None else None
        if rendered is None:
            rendered = render_sweep(self, k, np.random.default_rng([self.seed, 1, k]))
            if self.config.cache_sweeps or self._disk is not None:  # kept: worth its ray origins
                if self._poses is None:
                    self._poses = self.poses()
                sweep = rendered[0]
                mounts = np.asarray(self.config.lidar.mounts, np.float64)
                sweep.origins = sweep_origins(sweep, self._poses, mounts).astype(np.float32)
            if self._disk is not None:
                self._disk.store(k, *rendered)
        if self.config.cache_sweeps:
            self._sweeps[k] = rendered
        return rendered

    # --- oracle ---------------------------------------------------------------------------------
    def _pairs(self, prims: Primitives, traj: Trajectories, x, y, t):
        """Candidate (solid, query) pairs: solids whose swept footprint over a time bin overlaps the
        query's spatial cell in that bin."""
        m = max(1, int(round(BIN_S / traj.dt)))  # trajectory knots per time bin
        tb = np.floor(t / (m * traj.dt)).astype(np.int64)
        ix, iy = np.floor(x / CELL_M).astype(np.int64), np.floor(y / CELL_M).astype(np.int64)
        lo = np.array([tb.min(), iy.min(), ix.min()])
        dims = np.array([tb.max(), iy.max(), ix.max()]) - lo + 1
        key = ((tb - lo[0]) * dims[1] + (iy - lo[1])) * dims[2] + (ix - lo[2])
        order = np.argsort(key, kind="stable")
        skey = key[order]

        bins = np.arange(lo[0], lo[0] + dims[0])
        nb = len(bins)
        reach = prims.radius_xy + np.hypot(prims.center[:, 0], prims.center[:, 1]) * (prims.owner >= 0)
        # Extent of each solid's reference point per (solid, bin): static solids stand still; an
        # agent's piecewise-linear motion stays inside the hull of the knots of the bin.
        xmin = xmax = np.repeat(prims.center[:, :1], nb, 1)
        ymin = ymax = np.repeat(prims.center[:, 1:2], nb, 1)
        dyn = np.flatnonzero(prims.owner >= 0)
        if len(dyn):
            knots = np.clip(bins[:, None] * m + np.arange(m + 1)[None], 0, traj.x.shape[1] - 1)
            ax, ay = traj.x[:, knots], traj.y[:, knots]  # [A, nb, m + 1]
            own = prims.owner[dyn]
            xmin, xmax, ymin, ymax = xmin.copy(), xmax.copy(), ymin.copy(), ymax.copy()
            xmin[dyn], xmax[dyn] = ax.min(2)[own], ax.max(2)[own]
            ymin[dyn], ymax[dyn] = ay.min(2)[own], ay.max(2)[own]
        r = reach[:, None]
        cx0 = np.maximum(np.floor((xmin - r) / CELL_M).astype(np.int64), lo[2])
        cx1 = np.minimum(np.floor((xmax + r) / CELL_M).astype(np.int64), lo[2] + dims[2] - 1)
        cy0 = np.maximum(np.floor((ymin - r) / CELL_M).astype(np.int64), lo[1])
        cy1 = np.minimum(np.floor((ymax + r) / CELL_M).astype(np.int64), lo[1] + dims[1] - 1)
        nx, ny = np.maximum(cx1 - cx0 + 1, 0), np.maximum(cy1 - cy0 + 1, 0)
        combo, cell = ragged_arange((nx * ny).ravel())
        solid, b = np.divmod(combo, nb)
        cy = cy0.ravel()[combo] + cell // nx.ravel()[combo]
        cx = cx0.ravel()[combo] + cell % nx.ravel()[combo]
        k = (b * dims[1] + (cy - lo[1])) * dims[2] + (cx - lo[2])
        start = np.searchsorted(skey, k, "left")
        row, local = ragged_arange(np.searchsorted(skey, k, "right") - start)
        return solid[row], order[start[row] + local]

    def _inside_any(self, prims, x, y, z, t) -> np.ndarray:
        out = np.zeros(len(x), bool)
        if len(x) == 0 or len(prims) == 0:
            return out
        sid, q = self._pairs(prims, self.agents, x, y, t)
        cx, cy, cz, yaw = posed(prims, sid, t[q], self.agents)
        hit = inside(prims.kind[sid], cx, cy, cz, yaw, prims.half[sid], x[q], y[q], z[q])
        out[q[hit]] = True
        return out

    @staticmethod
    def _check(xyz, t) -> Tuple[np.ndarray, ...]:
        xyz = np.asarray(xyz, np.float64)
        t = np.asarray(t, np.float64).reshape(-1)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(t) != len(xyz):
            raise ValueError(f"SyntheticWorld: argument 'xyz' must be [N, 3] and 't' [N], got "
                             f"{xyz.shape} and {t.shape}")
        if not (np.isfinite(xyz).all() and np.isfinite(t).all()):
            raise ValueError("SyntheticWorld: arguments 'xyz' and 't' must be finite")
        return xyz[:, 0], xyz[:, 1], xyz[:, 2], t

    def occupancy(self, xyz, t) -> np.ndarray:
        """bool [N]: world points [N, 3] occupied at times t [N] (ground: z <= 0)."""
        x, y, z, t = self._check(xyz, t)
        return (z <= 0) | self._inside_any(self.solids, x, y, z, t)

    def moving(self, xyz, t) -> np.ndarray:
        """bool [N]: points inside the box of an agent that moves faster than 0.5 m/s at t."""
        x, y, z, t = self._check(xyz, t)
        out = np.zeros(len(x), bool)
        if len(x) == 0:
            return out
        sid, q = self._pairs(self.agent_boxes, self.agents, x, y, t)
        cx, cy, cz, yaw = posed(self.agent_boxes, sid, t[q], self.agents)
        hit = inside(self.agent_boxes.kind[sid], cx, cy, cz, yaw, self.agent_boxes.half[sid], x[q], y[q], z[q])
        hit &= self.agents.speed(sid, t[q]) > MOVING_SPEED
        out[q[hit]] = True
        return out

    # --- log ------------------------------------------------------------------------------------
    def poses(self) -> PoseTrajectory:
        """world_SE3_ego at the trajectory samples (yaw-only rotations: slerp = linear yaw)."""
        T = self.ego.x.shape[1]
        yaw = self.ego.yaw[0]
        quat = np.stack([np.cos(yaw / 2), np.zeros(T), np.zeros(T), np.sin(yaw / 2)], 1)
        stamps = np.round(np.arange(T) * self.ego.dt * 1e9).astype(np.int64)
        trans = np.stack([self.ego.x[0], self.ego.y[0], np.zeros(T)], 1)
        return PoseTrajectory(stamps, quat, trans, source=f"synthetic world {self.seed}")

    def boxes(self) -> Boxes:
        """Every agent within 150 m of the ego at every sweep time, in the ego frame then."""
        rows = []
        n = len(self.agent_class)
        for k in range(self.n_sweeps):
            t = np.full(n, k * self.rig.period)
            ax, ay, ayaw = self.agents.pose(np.arange(n), t)
            ex, ey, eyaw = self.ego.pose(np.zeros(1, np.int64), t[:1])
            dx, dy = ax - ex, ay - ey
            near = np.flatnonzero(np.hypot(dx, dy) < BOX_RANGE_M)
            c, s = np.cos(eyaw), np.sin(eyaw)
            rows.append((np.full(len(near), self.sweep_timestamp_ns(k)),
                         np.stack([c * dx[near] + s * dy[near], -s * dx[near] + c * dy[near],
                                   self.agent_size[near, 2] / 2], 1),
                         self.agent_size[near], ayaw[near] - eyaw, self.agent_class[near], near))
        cols = [np.concatenate(c) for c in zip(*rows)]
        return Boxes(*cols)

    def log(self) -> Log:
        """The world as a Log: its rig's extrinsics, ego poses, every sweep (rendered on demand) and boxes."""
        cfg = self.config.lidar
        ext = np.stack([se3(np.eye(3), m) for m in cfg.mounts])
        stamps = np.array([self.sweep_timestamp_ns(k) for k in range(self.n_sweeps)], np.int64)
        return Log(dataset="synthetic", log_id=f"synthetic-{self.seed}", sensor_names=tuple(cfg.names),
                   extrinsics=ext, poses=self.poses(), sweep_timestamps_ns=stamps,
                   load_sweep=lambda k: self.sweep(k)[0], boxes=self.boxes(), class_names=CLASS_NAMES)
