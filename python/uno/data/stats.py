"""Scene statistics of the synthetic world over many seeds: how busy it is to learn from.

``tools/scene_stats.py`` prints them per seed.
"""

from typing import Dict, Optional

import numpy as np

from uno.data.synthetic.agents import CLASS_NAMES, MOVING_SPEED
from uno.data.synthetic.config import SyntheticConfig
from uno.data.synthetic.world import SyntheticWorld

NEAR_M = 50.0


def scene_statistics(seed: int, config: Optional[SyntheticConfig] = None, every_s: float = 2.0) -> Dict:
    """Means over sweeps taken every ``every_s`` seconds of world ``seed``: moving agents within
    50 m of the ego, distinct classes among them, points per sweep, and the fraction of returns
    within 50 m that lie on moving agents; plus the set of moving classes seen near the ego."""
    world = SyntheticWorld(seed, config)
    step = max(1, int(round(every_s / world.rig.period)))
    n_agents = len(world.agent_class)
    rows, classes = [], set()
    for k in range(0, world.n_sweeps, step):
        t = k * world.rig.period
        ax, ay, _ = world.agents.pose(np.arange(n_agents), np.full(n_agents, t))
        ex, ey, _ = world.ego.pose(np.zeros(1, np.int64), np.array([t]))
        moving = world.agents.speed(np.arange(n_agents), np.full(n_agents, t)) > MOVING_SPEED
        near = moving & (np.hypot(ax - ex, ay - ey) < NEAR_M)
        seen = set(world.agent_class[near].tolist())
        classes |= seen
        sweep, label = world.sweep(k)
        close = np.hypot(sweep.points[:, 0], sweep.points[:, 1]) < NEAR_M
        on_agent = label >= 0
        agent_moving = np.zeros(len(label), bool)
        agent_moving[on_agent] = world.agents.speed(label[on_agent], t + sweep.offset_s[on_agent]) > MOVING_SPEED
        rows.append((near.sum(), len(seen), len(sweep), (agent_moving & close).sum() / max(close.sum(), 1)))
    m = np.mean(rows, axis=0)
    return {"seed": seed, "moving_agents_50m": m[0], "moving_classes_50m": m[1], "points": m[2],
            "moving_return_fraction_50m": m[3], "classes_seen": sorted(CLASS_NAMES[c] for c in classes)}
