"""Scene statistics of the synthetic world over many seeds: how busy it is to learn from.

    python tools/scene_stats.py --seeds 20
"""

import argparse
from typing import Optional

import numpy as np

from uno.data.stats import scene_statistics
from uno.data.synthetic.config import SyntheticConfig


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
