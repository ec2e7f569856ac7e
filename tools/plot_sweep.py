"""The BEV picture of one sweep with its boxes, of a synthetic world or an AV2 log.

    python tools/plot_sweep.py --out x.png [--dataset synthetic|av2 --root ... --seed 0 --sweep 40]
"""

import argparse
from typing import Optional

import numpy as np

from uno.data.av2 import find_av2_logs, load_av2_log
from uno.data.synthetic import SyntheticWorld
from uno.viz.bev import plot_sweep


def main(argv: Optional[list] = None) -> None:
    """Writes the BEV picture of one sweep with its boxes."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--dataset", default="synthetic", choices=("synthetic", "av2"))
    p.add_argument("--root", default=None, help="AV2 root, split or log directory")
    p.add_argument("--seed", type=int, default=0, help="synthetic world seed")
    p.add_argument("--sweep", type=int, default=40, help="sweep index (clamped to the log)")
    p.add_argument("--extent", type=float, default=60.0, help="half-size of the view (m)")
    a = p.parse_args(argv)
    if a.dataset == "synthetic":
        log = SyntheticWorld(a.seed).log()
    else:
        if a.root is None:
            p.error("--dataset av2 needs --root")
        log = load_av2_log(find_av2_logs(a.root)[0])
    k = min(max(a.sweep, 0), len(log) - 1)
    sweep = log.sweep(k)
    boxes = None
    if log.boxes is not None:
        idx = log.boxes.at(sweep.timestamp_ns, log.sweep_period_ns // 4)
        b = log.boxes
        boxes = np.column_stack([b.center[idx], b.size[idx], b.yaw[idx], np.zeros(len(idx)), b.class_id[idx]])
    plot_sweep(sweep.points, boxes, a.out, log.class_names, a.extent,
               f"{log.dataset} {log.log_id} sweep {k}: {len(sweep)} points")
    print(f"{a.out}: sweep {k} of {log.log_id}, {len(sweep)} points, "
          f"{0 if boxes is None else len(boxes)} boxes")



if __name__ == "__main__":
    main()
