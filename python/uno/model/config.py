"""Hyper-parameters of the UnO model, with the ``paper`` and ``small`` presets.

The paper fixes the ROI, the voxel size, F = 128, the layer counts and the decoder widths; the values it
leaves open (dynamic-convolution kernels K, squeeze-excitation reduction, deformable-attention layers,
point-MLP and FPN widths, decoder block width) are chosen here so that the ``paper`` preset lands on the
paper's parameter counts (17.4 M in all, 0.06 M in the decoder; ``uno info --preset paper``).
"""

import math
from dataclasses import dataclass
from typing import Tuple

import torch

from uno.registry import named_preset

# The backbone's deepest level is at 1/16 of the BEV grid and Z at 1/4.
DEEPEST_STRIDE = 16
Z_STRIDE = 4


@dataclass
class ModelConfig:
    """Everything that shapes a UnO model. Lengths in metres, times in seconds.

    The BEV grid covers ``x_range`` x ``y_range`` (half-open) with square cells of ``voxel_size``;
    rows follow y and columns follow x. ``z_range`` and ``horizon`` only normalise the inputs: points and
    queries are mapped to about [-1, 1] inside the model, so callers pass metres and seconds.
    """

    x_range: Tuple[float, float] = (-100.0, 150.0)
    y_range: Tuple[float, float] = (-100.0, 100.0)
    z_range: Tuple[float, float] = (-5.0, 5.0)
    voxel_size: float = 0.15625
    horizon: float = 3.0
    features: int = 128
    point_mlp_widths: Tuple[int, ...] = (32, 64)
    dynamic_kernels: int = 5
    dynamic_reduction: int = 4
    se_reduction: int = 16
    dropout: float = 0.1
    msda_layers: int = 6
    msda_heads: int = 8
    msda_points: int = 4
    msda_ffn: int = 1024
    decoder_width: int = 64
    decoder_hidden: int = 16
    decoder_blocks: int = 3
    offset_init_std: float = 0.01

    def __post_init__(self):
        # YAML gives lists; keep tuples so configs compare and hash by value.
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = _pair(name, getattr(self, name))
            setattr(self, name, (lo, hi))
        self.point_mlp_widths = tuple(int(w) for w in self.point_mlp_widths)
        _positive("voxel_size", self.voxel_size)
        _positive("horizon", self.horizon)
        for name in ("features", "dynamic_kernels", "dynamic_reduction", "se_reduction", "msda_layers",
                     "msda_heads", "msda_points", "msda_ffn", "decoder_width", "decoder_hidden",
                     "decoder_blocks"):
            _positive(name, getattr(self, name), integer=True)
        if any(w <= 0 for w in self.point_mlp_widths):
            _fail("point_mlp_widths", f"must be positive, got {self.point_mlp_widths}")
        if not 0.0 <= self.dropout < 1.0:
            _fail("dropout", f"must be in [0, 1), got {self.dropout}")
        if self.features % 4:  # the sinusoidal position embedding splits F into four parts
            _fail("features", f"must be a multiple of 4, got {self.features}")
        if self.features % self.msda_heads:
            _fail("msda_heads", f"must divide features ({self.features}), got {self.msda_heads}")
        for name, (lo, hi) in (("x_range", self.x_range), ("y_range", self.y_range)):
            cells = (hi - lo) / self.voxel_size
            if abs(cells - round(cells)) > 1e-6 or round(cells) % DEEPEST_STRIDE:
                _fail(name, f"must span a multiple of {DEEPEST_STRIDE} voxels of {self.voxel_size} m, "
                            f"got {cells:g} voxels")

    @classmethod
    def preset(cls, name: str, **overrides) -> "ModelConfig":
        """The named preset (``paper``, ``medium``, ``small`` or ``cpu``) with optional field overrides."""
        return named_preset(PRESETS, name, "ModelConfig.preset", **overrides)

    @property
    def grid_shape(self) -> Tuple[int, int]:
        """BEV grid (rows, columns) = (ny, nx)."""
        return (round((self.y_range[1] - self.y_range[0]) / self.voxel_size),
                round((self.x_range[1] - self.x_range[0]) / self.voxel_size))

    @property
    def z_shape(self) -> Tuple[int, int]:
        """Rows and columns of the decoder's map Z (1/4 of the BEV grid)."""
        rows, cols = self.grid_shape
        return rows // Z_STRIDE, cols // Z_STRIDE

    @property
    def z_cell(self) -> float:
        """Side of one cell of Z in metres."""
        return self.voxel_size * Z_STRIDE

    def normalise(self, xyzt: torch.Tensor) -> torch.Tensor:
        """Maps [..., 4] (x, y, z, t) in metres and seconds to about [-1, 1]: x, y over the ROI, z over
        ``z_range``, t divided by ``horizon``."""
        lows = (self.x_range[0], self.y_range[0], self.z_range[0])
        highs = (self.x_range[1], self.y_range[1], self.z_range[1])
        centre = [(lo + hi) / 2 for lo, hi in zip(lows, highs)] + [0.0]
        half = [(hi - lo) / 2 for lo, hi in zip(lows, highs)] + [self.horizon]
        # Column by column with Python scalars: no host-to-device copy, so CUDA graphs can capture it.
        return torch.stack([(xyzt[..., i] - c) / h for i, (c, h) in enumerate(zip(centre, half))], dim=-1)


def _fail(name: str, what: str) -> None:
    raise ValueError(f"ModelConfig: argument '{name}' {what}")


def _pair(name: str, v) -> Tuple[float, float]:
    v = tuple(float(x) for x in v)
    if len(v) != 2 or not all(math.isfinite(x) for x in v) or not v[0] < v[1]:
        _fail(name, f"must be two finite numbers (low, high) with low < high, got {v}")
    return v


def _positive(name: str, v, integer: bool = False) -> None:
    if integer and (not isinstance(v, int) or isinstance(v, bool)):
        _fail(name, f"must be an integer, got {v!r}")
    if not (math.isfinite(v) and v > 0):
        _fail(name, f"must be positive, got {v!r}")


PRESETS = {
    # Paper scale: 1280 x 1600 BEV cells of 0.15625 m, Z of 320 x 400 x 128.
    "paper": ModelConfig(),
    # The paper's region, F, layer counts and decoder at twice the voxel (0.3125 m): 640 x 800 BEV cells,
    # Z of 160 x 200 x 128, for a results run on one GPU in minutes (configs/medium.yaml). Two of the
    # choices the paper leaves open are smaller (K = 2 dynamic kernels, 3 attention layers): 7.8 M
    # parameters, so that its bf16 weights (14.8 MiB) fit the 16 MB a committed checkpoint may take.
    "medium": ModelConfig(voxel_size=0.3125, dynamic_kernels=2, msda_layers=3),
    # The same architecture for 2 CPU cores: a 40 m x 40 m ROI (ahead-biased like the paper's) at
    # 0.3125 m -> 128 x 128 cells, Z of 32 x 32 x 32.
    "small": ModelConfig(
        x_range=(-16.0, 24.0), y_range=(-20.0, 20.0), z_range=(-3.0, 5.0), voxel_size=0.3125,
        features=32, point_mlp_widths=(16, 32), dynamic_kernels=2, se_reduction=4, dropout=0.0,
        msda_layers=1, msda_heads=4, msda_points=4, msda_ffn=64, decoder_width=32,
    ),
    # The CPU study's (docs/results/synthetic_cpu): the small architecture over a 48 m x 48 m ROI
    # (x -16..32 m, y -24..24 m: every ray of the `cpu` synthetic rig, which sees 14 m, over a 3 s horizon)
    # at 0.75 m -> 64 x 64 cells, Z of 16 x 16 x 32: about 4 steps/s of batch 2 on two CPU cores.
    "cpu": ModelConfig(
        x_range=(-16.0, 32.0), y_range=(-24.0, 24.0), z_range=(-3.0, 5.0), voxel_size=0.75,
        features=32, point_mlp_widths=(16, 32), dynamic_kernels=2, se_reduction=4, dropout=0.0,
        msda_layers=1, msda_heads=4, msda_points=4, msda_ffn=64, decoder_width=32,
    ),
}
