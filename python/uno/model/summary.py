"""Parameter counts per part of a UnO model; ``python -m uno.model.summary --preset paper`` prints them
with the preset's hyper-parameters."""

import argparse
import dataclasses
from typing import Dict, Optional, Sequence

import torch

from .config import PRESETS, ModelConfig
from .uno import PARTS, UnO, parameter_counts


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, int]:
    parser = argparse.ArgumentParser(prog="python -m uno.model.summary", description=__doc__)
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    args = parser.parse_args(argv)
    cfg = ModelConfig.preset(args.preset)
    with torch.device("meta"):  # counts need no memory, even at paper scale
        counts = parameter_counts(UnO(cfg))
    rows, cols = cfg.grid_shape
    print(f"UnO preset '{args.preset}': BEV {rows} x {cols} cells of {cfg.voxel_size} m, "
          f"Z {cfg.z_shape[0]} x {cfg.z_shape[1]} x {cfg.features}")
    for field in dataclasses.fields(cfg):
        print(f"  {field.name:18s} {getattr(cfg, field.name)}")
    print("parameters:")
    for name in PARTS + ("encoder", "total"):
        print(f"  {name:18s} {counts[name]:>11,d}  ({counts[name] / 1e6:.3f} M)")
    return counts


if __name__ == "__main__":
    main()
