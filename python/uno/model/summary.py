"""Parameter counts per part of a UnO model with the preset's hyper-parameters (``uno info --preset``)."""

import dataclasses
from typing import Dict

import torch

from uno.model.config import ModelConfig
from uno.model.uno import PARTS, UnO, parameter_counts


def print_summary(preset: str) -> Dict[str, int]:
    """Prints preset ``preset``'s grid, hyper-parameters and parameter counts per part; returns the counts."""
    cfg = ModelConfig.preset(preset)
    with torch.device("meta"):  # counts need no memory, even at paper scale
        counts = parameter_counts(UnO(cfg))
    rows, cols = cfg.grid_shape
    print(f"UnO preset '{preset}': BEV {rows} x {cols} cells of {cfg.voxel_size} m, "
          f"Z {cfg.z_shape[0]} x {cfg.z_shape[1]} x {cfg.features}")
    for field in dataclasses.fields(cfg):
        print(f"  {field.name:18s} {getattr(cfg, field.name)}")
    print("parameters:")
    for name in PARTS + ("encoder", "total"):
        print(f"  {name:18s} {counts[name]:>11,d}  ({counts[name] / 1e6:.3f} M)")
    return counts
