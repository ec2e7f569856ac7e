"""Synthetic logs written as Argoverse 2 Sensor-dataset folders (``uno.data.synthetic.export``).

    python tools/export_synthetic.py --out /data/synthetic_av2 --logs 4 --preset paper
"""

import argparse
from typing import Optional

from uno.data.synthetic import SyntheticConfig, SyntheticWorld
from uno.data.synthetic.export import write_av2_log


def main(argv: Optional[list] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder to write the logs into")
    p.add_argument("--preset", default="paper", help="SyntheticConfig preset (paper, small)")
    p.add_argument("--logs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    config = SyntheticConfig.preset(a.preset)
    for i in range(a.logs):
        print(write_av2_log(SyntheticWorld(a.seed + i, config), a.out, progress=True))



if __name__ == "__main__":
    main()
