"""Static scenery of the synthetic town: raised sidewalks, buildings, poles with signs, trees and
hedges along every road, kept off the other roads."""

from typing import List

import numpy as np

from uno.data.synthetic.config import WorldConfig
from uno.data.synthetic.primitives import BOX, CYLINDER, SPHEROID, Primitives
from uno.data.synthetic.roads import Road, clear_of_other_roads

SIDEWALK_SEGMENT_M = 8.0


def _corners(center: np.ndarray, heading: np.ndarray, half_l: np.ndarray, half_w: np.ndarray):
    """Footprint corners and centre [n, 5, 2] of oriented rectangles."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    lx = np.array([1, 1, -1, -1, 0])[None] * half_l[:, None]
    ly = np.array([1, -1, 1, -1, 0])[None] * half_w[:, None]
    return np.stack([center[:, None, 0] + c * lx - s * ly, center[:, None, 1] + s * lx + c * ly], -1)


def _clear(roads, ri, center, heading, half_l, half_w, margin):
    pts = _corners(center, heading, half_l, half_w)
    return clear_of_other_roads(roads, ri, pts.reshape(-1, 2), margin).reshape(-1, 5).all(1)


def _boxes(center, heading, half, z0):
    return [(BOX, -1, (c[0], c[1], z + h[2]), yaw, tuple(h))
            for c, yaw, h, z in zip(center, heading, half, z0)]


def make_static(roads: List[Road], cfg: WorldConfig, rng: np.random.Generator) -> Primitives:
    """The scenery solids (owner -1) along both sides of every road: sidewalk slabs, buildings, poles,
    signs, trees and hedges, none intruding on another road."""
    rows = []
    for ri, road in enumerate(roads):
        for side in (1, -1):
            # Sidewalk slabs (a segment must not intrude on any other road).
            s = np.arange(SIDEWALK_SEGMENT_M / 2, road.length, SIDEWALK_SEGMENT_M)
            lat = side * (road.curb + cfg.sidewalk_m / 2)
            xy, h = road.at(s, np.full(len(s), lat)), road.frame(s)[1]
            hl = np.full(len(s), SIDEWALK_SEGMENT_M / 2 + 0.05)
            ok = _clear(roads, ri, xy, h, hl, np.full(len(s), cfg.sidewalk_m / 2), -cfg.sidewalk_m)
            half = np.stack([hl, np.full(len(s), cfg.sidewalk_m / 2), np.full(len(s), cfg.curb_m / 2)], 1)
            rows += _boxes(xy[ok], h[ok], half[ok], np.zeros(ok.sum()))

            # Buildings: frontage, depth and height vary; set back from the sidewalk.
            fronts, s_pos = [], rng.uniform(0, 10)
            while s_pos < road.length:
                f = rng.uniform(8, 32)
                fronts.append((s_pos + f / 2, f))
                s_pos += f + rng.uniform(1, 8)
            if fronts:
                sc, f = map(np.array, zip(*fronts))
                depth = rng.uniform(8, 25, len(sc))
                height = np.where(rng.random(len(sc)) < 0.2, rng.uniform(15, 40, len(sc)),
                                  rng.uniform(3.5, 15, len(sc)))
                off = road.curb + cfg.sidewalk_m + rng.uniform(0.5, 5, len(sc)) + depth / 2
                xy, h = road.at(sc, side * off), road.frame(sc)[1]
                ok = _clear(roads, ri, xy, h, f / 2, depth / 2, 1.0)
                half = np.stack([f / 2, depth / 2, height / 2], 1)
                rows += _boxes(xy[ok], h[ok], half[ok], np.zeros(ok.sum()))
                # Hedges in front of some buildings.
                hedge = ok & (rng.random(len(sc)) < 0.3)
                hxy = road.at(sc, side * (road.curb + cfg.sidewalk_m + 0.4))
                rows += [(SPHEROID, -1, (p[0], p[1], 0.4), 0.0, (r, r, 0.7))
                         for p, r in zip(hxy[hedge], rng.uniform(0.6, 1.2, hedge.sum()))]

            # Poles (street lights, sign posts), some with a sign plate.
            s = np.cumsum(rng.uniform(18, 35, int(road.length / 18) + 1))
            s = s[s < road.length]
            xy, h = road.at(s, np.full(len(s), side * (road.curb + 0.4))), road.frame(s)[1]
            ok = clear_of_other_roads(roads, ri, xy, 0.5)
            for p, hd in zip(xy[ok], h[ok]):
                ph = rng.uniform(3, 9)
                rows.append((CYLINDER, -1, (p[0], p[1], ph / 2), 0.0, (rng.uniform(0.08, 0.18),) * 2 + (ph / 2,)))
                if rng.random() < 0.35:
                    rows.append((BOX, -1, (p[0], p[1], min(ph, 3.0) - 0.35), hd, (0.03, 0.35, 0.3)))

            # Trees: trunk and crown, near the outer edge of the sidewalk.
            s = np.cumsum(rng.uniform(7, 20, int(road.length / 7) + 1))
            s = s[(s < road.length) & (rng.random(len(s)) < 0.7)]
            xy = road.at(s, np.full(len(s), side * (road.curb + cfg.sidewalk_m - 0.9)))
            ok = clear_of_other_roads(roads, ri, xy, 1.0)
            for p in xy[ok]:
                trunk, r, c = rng.uniform(1.8, 3.5), rng.uniform(1.2, 2.8), rng.uniform(1.3, 3.0)
                rows.append((CYLINDER, -1, (p[0], p[1], trunk / 2), 0.0, (rng.uniform(0.12, 0.25),) * 2 + (trunk / 2,)))
                rows.append((SPHEROID, -1, (p[0], p[1], trunk + 0.7 * c), 0.0, (r, r, c)))
    return Primitives.from_rows(rows)
