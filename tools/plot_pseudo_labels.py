"""The BEV picture of UnO's pseudo-labels on the first window of an AV2 root.

    python tools/plot_pseudo_labels.py --root /work/shared/data/av2_sensor_sample --out y.png
"""

import argparse
from typing import Optional

from uno.data.av2 import Av2Dataset
from uno.data.pseudo_labels import pseudo_labels
from uno.data.windows import WindowConfig
from uno.viz.bev import plot_pseudo_labels


def main(argv: Optional[list] = None) -> None:
    """Draws pseudo-labels on the first window of an AV2 root and writes their BEV picture."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="AV2 root, split or log directory")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--n", type=int, default=20000, help="positives and negatives each")
    p.add_argument("--mode", default="balanced", choices=("balanced", "unbalanced"))
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    ds = Av2Dataset(a.root)
    if len(ds) == 0:  # too short for the paper window (the shipped sample has two sweeps)
        ds = Av2Dataset(a.root, WindowConfig(history=1, interval_s=0.1, horizon_s=0.1))
        print("no paper-size window; using the current sweep and the next one")
    if len(ds) == 0:
        p.error("; ".join(ds.no_window))
    sample = ds[0]
    q, lab = pseudo_labels(sample, a.n, a.n, seed=a.seed, mode=a.mode)
    plot_pseudo_labels(sample, q[0], lab[0], a.out)
    print(f"{a.out}: {int(lab.sum())} positives, {int((~lab).sum())} negatives from "
          f"{len(sample['rays_time'])} rays of {sample['meta']['log_id']}")



if __name__ == "__main__":
    main()
