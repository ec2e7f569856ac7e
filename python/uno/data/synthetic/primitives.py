"""Vertical-axis solids of the synthetic world and their exact ray and inside tests.

Every solid stands upright (its axis is the world z axis), which is what lets the LiDAR split a ray
test into a planar part shared by all beams of a firing column and a cheap per-beam part:

- BOX: oriented box, centre (x, y, z), yaw, half-sizes (hx, hy, hz);
- CYLINDER: vertical cylinder, radius hx (= hy), half-height hz;
- SPHEROID: ellipsoid of revolution, horizontal radius hx (= hy), vertical semi-axis hz.

A solid belongs to an agent (``owner`` >= 0, centre and yaw in the agent's frame, z above the
ground) or to the static world (``owner`` = -1, world frame). Planar ray parameters ``d`` are
horizontal distances from the ray's origin; a ray with elevation tangent tau is at height
z_s + d * tau.
"""

from dataclasses import dataclass
from typing import Sequence

import numpy as np

BOX, CYLINDER, SPHEROID = 0, 1, 2


@dataclass
class Primitives:
    """A table of n solids: kind int8 [n], owner int64 [n], center float64 [n, 3], yaw [n],
    half float64 [n, 3] (metres, radians)."""

    kind: np.ndarray
    owner: np.ndarray
    center: np.ndarray
    yaw: np.ndarray
    half: np.ndarray

    @classmethod
    def from_rows(cls, rows: Sequence[tuple]) -> "Primitives":
        """From (kind, owner, (cx, cy, cz), yaw, (hx, hy, hz)) tuples."""
        if not rows:
            return cls(np.zeros(0, np.int8), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0),
                       np.zeros((0, 3)))
        k, o, c, y, h = zip(*rows)
        return cls(np.array(k, np.int8), np.array(o, np.int64), np.array(c, np.float64),
                   np.array(y, np.float64), np.array(h, np.float64))

    @classmethod
    def concat(cls, parts: Sequence["Primitives"]) -> "Primitives":
        """One table of the rows of ``parts``, in order."""
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("kind", "owner", "center", "yaw", "half")))

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def radius_xy(self) -> np.ndarray:
        """Radius [n] of the vertical cylinder around each solid's axis that contains it."""
        return np.where(self.kind == BOX, np.hypot(self.half[:, 0], self.half[:, 1]), self.half[:, 0])


def ragged_arange(counts: np.ndarray):
    """For counts [n]: (row [sum], local [sum]) with local running 0..counts[row]-1 per row."""
    counts = np.asarray(counts, np.int64)
    row = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return row, np.arange(int(counts.sum())) - starts[row]


def posed(prims: Primitives, idx: np.ndarray, t: np.ndarray, trajectories):
    """World centre (x, y, z) and yaw of solids ``idx`` at times ``t`` (arrays [P])."""
    c = prims.center[idx]
    cx, cy, cz, yaw = c[:, 0].copy(), c[:, 1].copy(), c[:, 2], prims.yaw[idx].copy()
    owner = prims.owner[idx]
    dyn = owner >= 0
    if dyn.any():
        ax, ay, ayaw = trajectories.pose(owner[dyn], np.broadcast_to(t, idx.shape)[dyn])
        cos, sin = np.cos(ayaw), np.sin(ayaw)
        lx, ly = cx[dyn], cy[dyn]
        cx[dyn] = ax + cos * lx - sin * ly
        cy[dyn] = ay + sin * lx + cos * ly
        yaw[dyn] += ayaw
    return cx, cy, cz, yaw


def planar_hits(kind, cx, cy, yaw, half, ox, oy, ux, uy):
    """Planar entry/exit distances [P] of rays (origin o, unit direction u in the xy plane) through
    the footprints; d_in > d_out where a ray misses. For spheroids also returns the distance of
    closest approach b and the half-chord a' of the footprint circle."""
    dx, dy = ox - cx, oy - cy
    d_in = np.full(len(kind), np.inf)
    d_out = np.full(len(kind), -np.inf)
    is_box = kind == BOX
    if is_box.any():
        c, s = np.cos(yaw[is_box]), np.sin(yaw[is_box])
        lx = c * dx[is_box] + s * dy[is_box]
        ly = -s * dx[is_box] + c * dy[is_box]
        lux = c * ux[is_box] + s * uy[is_box]
        luy = -s * ux[is_box] + c * uy[is_box]
        hx, hy = half[is_box, 0], half[is_box, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            tx1, tx2 = (-hx - lx) / lux, (hx - lx) / lux
            ty1, ty2 = (-hy - ly) / luy, (hy - ly) / luy
        d_in[is_box] = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        d_out[is_box] = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    b = -(dx * ux + dy * uy)
    h = half[:, 0] ** 2 - (dx * dx + dy * dy - b * b)
    round_ = ~is_box & (h >= 0)
    chord = np.sqrt(np.where(round_, h, 0.0))
    d_in[round_] = (b - chord)[round_]
    d_out[round_] = (b + chord)[round_]
    return d_in, d_out, b, chord


def prism_beam_hits(d_in, d_out, z_lo, z_hi, z_s: float, tau):
    """Exact planar hit distance [E] of beams (sensor height z_s, elevation tangent tau [E]) with
    boxes or cylinders spanning planar [d_in, d_out] and heights [z_lo, z_hi]; inf on a miss."""
    inv = 1.0 / tau
    za, zb = (z_lo - z_s) * inv, (z_hi - z_s) * inv
    lo = np.maximum(np.maximum(np.minimum(za, zb), d_in), 0.0)
    hi = np.minimum(np.maximum(za, zb), d_out)
    return np.where(lo <= hi, lo, np.inf)


def spheroid_beam_hits(b, chord, kappa, cz, z_s: float, tau):
    """Exact planar hit distance [E] of beams with spheroids whose cut by the column's vertical plane
    is the ellipse centred at planar distance b, height cz, semi-axes chord (planar) and kappa
    (vertical); inf on a miss or when the sensor is inside."""
    g = z_s + b * tau - cz
    k2 = kappa * kappa
    A = 1.0 / (chord * chord) + tau * tau / k2
    B = tau * g / k2
    disc = B * B - A * (g * g / k2 - 1.0)
    with np.errstate(invalid="ignore"):
        d = b + (-B - np.sqrt(disc)) / A
    return np.where((disc >= 0) & (d >= 0), d, np.inf)


def inside(kind, cx, cy, cz, yaw, half, x, y, z):
    """bool [P]: points (x, y, z) inside the posed solids (boundary included)."""
    dx, dy, dz = x - cx, y - cy, z - cz
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    in_box = (np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1]) & (np.abs(dz) <= half[:, 2])
    r2 = (dx * dx + dy * dy) / half[:, 0] ** 2
    in_cyl = (r2 <= 1.0) & (np.abs(dz) <= half[:, 2])
    in_sph = r2 + (dz / half[:, 2]) ** 2 <= 1.0
    return np.where(kind == BOX, in_box, np.where(kind == CYLINDER, in_cyl, in_sph))
