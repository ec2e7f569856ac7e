"""``uno.Forecaster``: a trained UnO as a planner calls it.

All coordinates are in the ego frame at the reference time t' (the newest history sweep): x forward,
y left, z up, metres; times are seconds after t' (history <= 0 < future). The model answers inside its
BEV region ``roi`` only: a query outside it gets NaN (unknown), never a made-up probability.

    f = uno.Forecaster.from_checkpoint("runs/demo/checkpoint.pt", device="cpu")
    scene = f.encode(points)                         # history points [P, 4] -> Z, reusable
    p = f.occupancy(scene, queries)                  # [..., 4] (x, y, z, t) -> [...] probabilities
    grid = f.bev(scene, times=(0, 1, 2, 3))          # BevForecast: [T, rows, cols]
    swept = f.trajectory_occupancy(scene, trajectories, f.box_footprint(4.8, 2.0))
"""

import dataclasses
import math
import pickle
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch

import uno_ext
from uno.loading.models import load_world_model
from uno.model.renderer import RendererConfig, RenderHead, in_roi, logits_along_rays, render_rays
from uno.model.weights import preset_of

Roi = Tuple[Tuple[float, float], Tuple[float, float]]
HEIGHT_STEP = 0.5  # m between the heights a BEV cell's maximum is taken over


@dataclasses.dataclass
class Scene:
    """One window's encoded history: Z [1, H/4, W/4, F] on the forecaster's device."""

    z: torch.Tensor


@dataclasses.dataclass
class BevForecast:
    """Occupancy on a BEV grid: ``occupancy`` [T, rows, cols] float32 probabilities (NaN outside the model's
    region), the maximum over the height band ``height`` = (low, high) m sampled at ``heights``. Rows follow
    y and columns x; cell (i, j) spans x in [x_lo + j * resolution, x_lo + (j + 1) * resolution) and y likewise
    from y_lo; ``extent`` = ((x_lo, x_hi), (y_lo, y_hi)) m; ``times`` [T] s after t'."""

    occupancy: torch.Tensor
    extent: Roi
    resolution: float
    times: Tuple[float, ...]
    height: Tuple[float, float]
    heights: Tuple[float, ...]

    def save_npz(self, path: Union[str, Path], **extra) -> Path:
        """Writes ``occupancy`` and the grid metadata (``x_range``, ``y_range``, ``resolution``, ``times``,
        ``height``, ``heights``, and any ``extra`` arrays) to a compressed ``.npz``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, occupancy=self.occupancy.cpu().numpy(), x_range=np.array(self.extent[0]),
                            y_range=np.array(self.extent[1]), resolution=np.array(self.resolution),
                            times=np.array(self.times), height=np.array(self.height),
                            heights=np.array(self.heights), **extra)
        return path


@dataclasses.dataclass
class SweptOccupancy:
    """Occupancy swept by an ego footprint along K trajectories of T poses.

    ``per_time`` [K, T]: the maximum occupancy probability over the footprint's samples at each pose;
    ``max`` [K]: the maximum over the poses; ``inside`` [K, T]: the fraction of footprint samples inside
    the model's region (the maximum is over those; NaN where none is)."""

    max: torch.Tensor
    per_time: torch.Tensor
    inside: torch.Tensor


def bev_grid(extent: Roi, resolution: float, heights: Sequence[float], times: Sequence[float]) -> torch.Tensor:
    """Queries [rows, cols, len(heights), len(times), 4] at the centres of the cells of ``resolution`` m over
    ``extent`` = ((x_lo, x_hi), (y_lo, y_hi)); rows follow y, columns x."""
    xs = torch.arange(extent[0][0] + resolution / 2, extent[0][1], resolution)
    ys = torch.arange(extent[1][0] + resolution / 2, extent[1][1], resolution)
    yy, xx, zz, tt = torch.meshgrid(ys, xs, torch.tensor([float(h) for h in heights]),
                                    torch.tensor([float(t) for t in times]), indexing="ij")
    return torch.stack([xx, yy, zz, tt], -1)


def band_maximum(values: torch.Tensor) -> torch.Tensor:
    """[rows, cols, heights, T] -> [T, rows, cols]: the maximum over the heights."""
    return values.amax(2).permute(2, 0, 1).contiguous()


def footprint_queries(trajectories: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
    """Queries [K, T, M, 4] of footprint samples [M, 3] (body frame: x forward, y left, z up, m) placed at each
    pose of trajectories [K, T, 4] = (x m, y m, yaw rad, t s) in the ego frame at t'."""
    x, y, yaw, t = trajectories.unbind(-1)
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]                 # [K, T, 1]
    fx, fy, fz = (footprint[:, i] for i in range(3))                              # [M]
    qx = x[..., None] + c * fx - s * fy
    qy = y[..., None] + s * fx + c * fy
    qz = fz.expand_as(qx)
    return torch.stack([qx, qy, qz, t[..., None].expand_as(qx)], -1)


def swept_occupancy(occupancy: Callable[[torch.Tensor], torch.Tensor], trajectories: torch.Tensor,
                    footprint: torch.Tensor, roi: Roi) -> SweptOccupancy:
    """``SweptOccupancy`` of any occupancy function ``occupancy(queries [N, 4]) -> [N]`` (probabilities, or
    0/1 of an oracle): every footprint sample of every pose of every trajectory in one call, then maxima."""
    q = footprint_queries(trajectories, footprint)                              # [K, T, M, 4]
    inside = in_roi(q, *roi)
    values = torch.zeros(inside.shape, dtype=torch.float32, device=q.device)
    if inside.any():
        values[inside] = occupancy(q[inside]).to(values.device, torch.float32)
    per_time = values.masked_fill(~inside, -1.0).amax(-1)
    per_time = per_time.masked_fill(~inside.any(-1), float("nan"))
    seen = per_time.nan_to_num(-1.0).amax(-1)
    best = seen.masked_fill(seen < 0, float("nan"))
    return SweptOccupancy(max=best, per_time=per_time, inside=inside.float().mean(-1))


class Forecaster:
    """A trained UnO in eval mode on one device, with the history window it reads (``window``: H sweeps
    ``interval_s`` apart, the newest at t = 0)."""

    def __init__(self, model, window: Dict, device: Union[str, torch.device] = "cpu", chunk: int = 65_536):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.window = dict(window)
        self.chunk = chunk

    @classmethod
    def from_checkpoint(cls, path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> "Forecaster":
        """A ``.safetensors`` weights file (``uno.model.weights``; a bare name is one shipped in
        ``uno/checkpoints/``) or a training checkpoint (``uno train``, ``uno demo``; read with
        ``weights_only=True``), through ``uno.loading.load_world_model``. Neither unpickles code."""
        world = load_world_model(path, device)
        return cls(world.model, world.window, device)

    @property
    def cfg(self):
        """The model's ``ModelConfig``."""
        return self.model.cfg

    @property
    def roi(self) -> Roi:
        """The BEV region the model answers in: ((x_lo, x_hi), (y_lo, y_hi)) m."""
        return (self.cfg.x_range, self.cfg.y_range)

    @torch.no_grad()
    def encode(self, points: torch.Tensor) -> Scene:
        """History points [P, 4] (x, y, z m, t s <= 0; any float dtype, any device) -> Scene."""
        points = torch.as_tensor(points, dtype=torch.float32).to(self.device)
        batch = torch.zeros(points.shape[0] if points.dim() else 0, dtype=torch.int64, device=self.device)
        return Scene(self.model.encode(points, batch, 1))

    def _scene(self, points_or_scene) -> Scene:
        return points_or_scene if isinstance(points_or_scene, Scene) else self.encode(points_or_scene)

    @torch.no_grad()
    def occupancy(self, points, queries: torch.Tensor) -> torch.Tensor:
        """Occupancy probabilities [...] float32 on the CPU at queries [..., 4] (x, y, z m, t s after t'), NaN
        outside the model's region. ``points``: history points [P, 4] or a Scene from ``encode``."""
        queries = torch.as_tensor(queries, dtype=torch.float32)
        if queries.dim() < 1 or queries.shape[-1] != 4:
            raise ValueError(f"Forecaster.occupancy: argument 'queries' must be [..., 4], got shape "
                             f"{tuple(queries.shape)}")
        if not torch.isfinite(queries).all():
            raise ValueError("Forecaster.occupancy: argument 'queries' must be finite, got NaN or infinite entries")
        scene = self._scene(points)
        flat = queries.reshape(-1, 4)
        inside = in_roi(flat, *self.roi)
        out = torch.full((flat.shape[0],), float("nan"))
        if inside.any():
            out[inside] = torch.cat([torch.sigmoid(self.model.decode(scene.z, q.to(self.device)[None]))[0].float().cpu()
                                     for q in flat[inside].split(self.chunk)])
        return out.reshape(queries.shape[:-1])

    def bev(self, points, extent: Optional[Roi] = None, resolution: Optional[float] = None,
            times: Sequence[float] = (0.0, 1.0, 2.0, 3.0), height: Tuple[float, float] = (0.25, 2.0)) -> BevForecast:
        """BEV occupancy forecast: for each time in ``times`` (s after t') and each cell of a grid over
        ``extent`` (default the model's region) with square cells of ``resolution`` m (default two voxels of
        the model's BEV grid), the maximum probability over heights sampled in ``height`` = (low, high) m above
        the ego frame's origin, at most ``HEIGHT_STEP`` apart. ``points``: history points [P, 4] or a Scene."""
        extent = tuple(tuple(float(v) for v in pair) for pair in (extent or self.roi))
        resolution = float(resolution or 2 * self.cfg.voxel_size)
        lo, hi = (float(v) for v in height)
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(f"Forecaster.bev: argument 'resolution' must be a positive length in metres, got {resolution}")
        if any(not (a < b) for a, b in extent) or not lo <= hi:
            raise ValueError(f"Forecaster.bev: arguments 'extent' {extent} and 'height' {height} must be "
                             f"(low, high) pairs with low < high")
        if len(times) == 0:
            raise ValueError("Forecaster.bev: argument 'times' is empty")
        n = math.ceil((hi - lo) / HEIGHT_STEP) + 1 if hi > lo else 1
        heights = tuple(float(h) for h in torch.linspace(lo, hi, n))
        times = tuple(float(t) for t in times)
        grid = bev_grid(extent, resolution, heights, times)
        occupancy = self.occupancy(self._scene(points), grid)                   # [rows, cols, heights, T]
        return BevForecast(band_maximum(occupancy), extent, resolution, times, (lo, hi), heights)

    def trajectory_occupancy(self, points, trajectories: torch.Tensor, footprint: torch.Tensor) -> SweptOccupancy:
        """Occupancy swept by the ego ``footprint`` [M, 3] (sample points in the body frame, m; see
        ``box_footprint``) along K candidate trajectories [K, T, 4] = (x m, y m, yaw rad, t s after t') of T
        poses each, in one batched decoder pass: per pose the maximum over the footprint, per trajectory the
        maximum over its poses (``SweptOccupancy``). ``points``: history points [P, 4] or a Scene."""
        trajectories = torch.as_tensor(trajectories, dtype=torch.float32)
        footprint = torch.as_tensor(footprint, dtype=torch.float32)
        if trajectories.dim() != 3 or trajectories.shape[-1] != 4 or 0 in trajectories.shape[:2]:
            raise ValueError(f"Forecaster.trajectory_occupancy: argument 'trajectories' must be [K, T, 4] "
                             f"(x, y, yaw, t) with K, T >= 1, got shape {tuple(trajectories.shape)}")
        if footprint.dim() != 2 or footprint.shape[1] != 3 or footprint.shape[0] == 0:
            raise ValueError(f"Forecaster.trajectory_occupancy: argument 'footprint' must be [M, 3] body-frame "
                             f"points with M >= 1, got shape {tuple(footprint.shape)}")
        for name, t in (("trajectories", trajectories), ("footprint", footprint)):
            if not torch.isfinite(t).all():
                raise ValueError(f"Forecaster.trajectory_occupancy: argument '{name}' must be finite")
        scene = self._scene(points)
        return swept_occupancy(lambda q: self.occupancy(scene, q), trajectories, footprint, self.roi)

    @torch.no_grad()
    def ray_depths(self, points, origins: torch.Tensor, directions: torch.Tensor, times: torch.Tensor,
                   renderer: Optional[RenderHead] = None, tau: float = 0.5) -> torch.Tensor:
        """Forecast depth [R] (m, CPU float32) along query rays: origins [R, 3] (m), unit directions [R, 3] and
        times [R] (s after t'). With a learned ``renderer`` (``load_renderer``) its depth; otherwise the depth
        of the first sample whose occupancy exceeds ``tau`` (samples every ``RendererConfig.step`` m of the
        model's preset; the last sample's depth when none does). ``points``: history points [P, 4] or a Scene."""
        scene = self._scene(points)
        o, d, t = (torch.as_tensor(v, dtype=torch.float32).to(self.device) for v in (origins, directions, times))
        if o.dim() != 2 or o.shape[1] != 3 or d.shape != o.shape or t.shape != o.shape[:1]:
            raise ValueError(f"Forecaster.ray_depths: arguments 'origins' [R, 3], 'directions' [R, 3] and "
                             f"'times' [R] disagree: {tuple(o.shape)}, {tuple(d.shape)}, {tuple(t.shape)}")
        if renderer is not None:
            return render_rays(self.model, renderer.to(self.device), scene.z, o, d, t).float().cpu()
        cfg = self.renderer_config()
        out = []
        for sl in torch.arange(o.shape[0]).split(cfg.chunk_rays):
            logits, inside = logits_along_rays(self.model, scene.z, o[sl], d[sl], t[sl], cfg)
            occ = (torch.sigmoid(logits.float()) * inside).contiguous()
            out.append(uno_ext.render_depth(occ, cfg.step, mode="threshold", tau=tau).float().cpu())
        return torch.cat(out) if out else torch.zeros(0)

    def renderer_config(self) -> RendererConfig:
        """The ``RendererConfig`` preset of the model's preset (``paper`` for a custom model)."""
        preset = preset_of(self.cfg)
        return RendererConfig.preset(preset if preset in ("paper", "small") else "paper")

    def load_renderer(self, path: Union[str, Path]) -> RenderHead:
        """A learned rendering head from its state dict (``uno eval`` writes ``renderer_uno.pt``), read with
        ``weights_only=True``; one of another preset than the model's raises ValueError."""
        head = RenderHead(self.renderer_config())
        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
            head.load_state_dict(state)
        except (RuntimeError, OSError, EOFError, ValueError, KeyError, TypeError, pickle.UnpicklingError) as e:
            raise ValueError(f"renderer '{path}' is not a rendering head of this model's preset "
                             f"({' '.join(str(e).split())[:300]})") from e
        return head.to(self.device).eval()

    @staticmethod
    def box_footprint(length: float, width: float, heights: Sequence[float] = (0.5, 1.0, 1.5),
                      spacing: float = 0.25, rear_to_center: float = 0.0) -> torch.Tensor:
        """Sample points [M, 3] (body frame, m) filling a ``length`` x ``width`` rectangle at ``heights``, at
        most ``spacing`` apart, edges included; the rectangle's centre is ``rear_to_center`` m ahead of the
        pose (0: the pose is the box centre)."""
        if not (length > 0 and width > 0 and spacing > 0) or len(heights) == 0:
            raise ValueError(f"Forecaster.box_footprint: need length, width, spacing > 0 and some heights, got "
                             f"{length}, {width}, {spacing}, {tuple(heights)}")
        xs = torch.linspace(-length / 2, length / 2, math.ceil(length / spacing) + 1) + rear_to_center
        ys = torch.linspace(-width / 2, width / 2, math.ceil(width / spacing) + 1)
        x, y, z = torch.meshgrid(xs, ys, torch.tensor([float(h) for h in heights]), indexing="ij")
        return torch.stack([x, y, z], -1).reshape(-1, 3)
