"""Scene statistics of the synthetic world over many seeds: how busy it is to learn from.

    python -m uno.data.stats --seeds 20
"""

import argparse
from typing import Dict, Optional

import numpy as np

from .synthetic.agents import CLASS_NAMES, MOVING_SPEED
from .synthetic.config import SyntheticConfig
from .synthetic.world import SyntheticWorld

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


def main(argv: Optional[list] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=20, help="number of worlds (seeds 0..n-1)")
    p.add_argument("--every", type=float, default=2.0, help="seconds between measured sweeps")
    p.add_argument("--preset", default="paper", choices=("paper", "small"))
    a = p.parse_args(argv)
    cfg = SyntheticConfig.preset(a.preset)
    head = f"{'seed':>4} {'moving<50m':>10} {'classes':>7} {'points':>8} {'moving returns<50m':>18}  classes seen"
    print(head)
    stats = []
    for seed in range(a.seeds):
        s = scene_statistics(seed, cfg, a.every)
        stats.append(s)
        print(f"{seed:>4} {s['moving_agents_50m']:>10.1f} {s['moving_classes_50m']:>7.2f} {s['points']:>8.0f} "
              f"{100 * s['moving_return_fraction_50m']:>17.1f}%  {','.join(s['classes_seen'])}")
    keys = ("moving_agents_50m", "moving_classes_50m", "points", "moving_return_fraction_50m")
    mean = {k: float(np.mean([s[k] for s in stats])) for k in keys}
    union = sorted(set().union(*(s["classes_seen"] for s in stats)))
    print(f"mean {mean['moving_agents_50m']:>10.1f} {mean['moving_classes_50m']:>7.2f} {mean['points']:>8.0f} "
          f"{100 * mean['moving_return_fraction_50m']:>17.1f}%  {','.join(union)}")


if __name__ == "__main__":
    main()
