"""The learned rendering head (paper appendix "Rendering Header"): occupancy along a ray -> its depth.

A query ray (origin o, unit direction u, time t) is sampled at N_r points o + u * d_i, d_i = step * i
(paper: N_r = 2000, step 0.1 m), all at time t. UnO's logits at the points inside its BEV ROI go through a
linear layer to ``width`` (256) features; points outside take rows of a learned [N_r, width] embedding; a
sinusoidal encoding of d_i is added; a 1D CNN (kernel 4, stride 2, no padding; 64-32-16-16-16-8 channels,
ReLU between) reduces the N_r x width map to 8 x 29 = 232 features; an MLP 232-64-32-16-1 gives the depth (m).
"""

import contextlib
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

import uno_ext
from uno.registry import named_preset


@dataclass
class RendererConfig:
    """Shape and training of the rendering head. ``n_points`` samples every ``step`` metres."""

    n_points: int = 2000
    step: float = 0.1
    width: int = 256
    conv_channels: Tuple[int, ...] = (64, 32, 16, 16, 16, 8)
    kernel: int = 4
    stride: int = 2
    mlp_widths: Tuple[int, ...] = (64, 32, 16)
    rays_per_sweep: int = 90  # 450 rays per step over the 5 future sweeps
    lr: float = 1e-3  # Adam; the paper gives no renderer learning rate
    chunk_rays: int = 1024  # rays per UnO decoder call at inference (bounds memory: chunk * N_r queries)
    val_windows: int = 8  # training windows held out to pick the renderer's step (early stopping)
    eval_every: int = 50  # steps between held-out losses
    patience: int = 4  # held-out losses without improvement before training stops
    max_steps: int = 5000  # steps at most

    def __post_init__(self):
        self.conv_channels = tuple(int(c) for c in self.conv_channels)
        self.mlp_widths = tuple(int(w) for w in self.mlp_widths)
        if self.n_points < 1 or not self.step > 0 or self.width < 2 or self.width % 2:
            raise ValueError(f"RendererConfig: need n_points >= 1, step > 0 and an even width, got "
                             f"{self.n_points}, {self.step}, {self.width}")
        if self.conv_length() < 1:
            raise ValueError(f"RendererConfig: n_points {self.n_points} is too short for "
                             f"{len(self.conv_channels)} convolutions of kernel {self.kernel}, "
                             f"stride {self.stride}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "RendererConfig":
        """``paper`` (2000 points at 0.1 m, 256 features, 90 rays per future sweep) or ``small`` (256
        points at 0.2 m for the small model's 40 m ROI, 64 features, 16 rays per sweep: CPU runs) or
        ``medium`` (the paper's head, larger inference chunks: for the medium model on a GPU) or ``cpu`` (the
        small head at 0.075 m, 19 m deep: the 14 m rig of the CPU study)."""
        return named_preset(PRESETS, name, "RendererConfig.preset", **overrides)

    @property
    def max_depth(self) -> float:
        """Depth of the last sample (m)."""
        return self.step * (self.n_points - 1)

    def conv_length(self) -> int:
        """Length of the CNN's output (29 for the paper's 2000 points)."""
        length = self.n_points
        for _ in self.conv_channels:
            length = (length - self.kernel) // self.stride + 1
        return length


PRESETS = {"paper": RendererConfig(),
           "small": RendererConfig(n_points=256, step=0.2, width=64, rays_per_sweep=16, chunk_rays=64, val_windows=4,
                                   eval_every=20, patience=3, max_steps=400),
           "cpu": RendererConfig(n_points=256, step=0.075, width=64, rays_per_sweep=16, chunk_rays=1024, val_windows=4,
                                 eval_every=20, patience=3, max_steps=400),
           "medium": RendererConfig(chunk_rays=2048)}


def inference_autocast(device) -> contextlib.AbstractContextManager:
    """bf16 autocast on CUDA (how world models and heads are read at evaluation), nothing elsewhere."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def ray_queries(origins: torch.Tensor, directions: torch.Tensor, times: torch.Tensor,
                cfg: RendererConfig, samples: Optional[torch.Tensor] = None) -> torch.Tensor:
    """[R, N_r, 4] queries (x, y, z, t) at depths step * i along each ray.

    origins [R, 3] (m), directions [R, 3] unit, times [R] (s, relative to the reference time);
    ``samples`` the sample indices i (default 0 .. N_r - 1; then N_r = its length).
    """
    if samples is None:
        samples = torch.arange(cfg.n_points, device=origins.device)
    depths = samples.to(origins.device, origins.dtype) * cfg.step
    xyz = origins[:, None, :] + directions[:, None, :] * depths[None, :, None]
    return torch.cat([xyz, times[:, None, None].expand(-1, depths.shape[0], 1).to(xyz.dtype)], dim=2)


def in_roi(queries: torch.Tensor, x_range, y_range) -> torch.Tensor:
    """bool [...]: queries [..., >= 2] inside the half-open BEV ROI x_range x y_range."""
    x, y = queries[..., 0], queries[..., 1]
    return (x >= x_range[0]) & (x < x_range[1]) & (y >= y_range[0]) & (y < y_range[1])


def logits_along_rays(model, z: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor,
                      times: torch.Tensor, cfg: RendererConfig):
    """UnO logits at the ray samples inside its ROI (0 elsewhere) and the inside mask, both [R, N_r].

    ``z`` is the [1, rows, cols, F] map of one window; only inside points are decoded. Keeps the graph, so
    the Depth-Rendering and Free-Space-Rendering objectives can train the world model through it.
    """
    queries = ray_queries(origins, directions, times, cfg)
    inside = in_roi(queries, model.cfg.x_range, model.cfg.y_range)
    logits = queries.new_zeros(inside.shape)
    if inside.any():
        logits = logits.masked_scatter(inside, model.decode(z, queries[inside][None])[0].to(logits.dtype))
    return logits, inside


def sinusoidal_encoding(n: int, width: int) -> torch.Tensor:
    """[n, width] transformer-style encoding of the sample index (so of the depth step * i)."""
    position = torch.arange(n, dtype=torch.float64)[:, None]
    freq = torch.exp(-torch.arange(0, width, 2, dtype=torch.float64) / width * torch.log(torch.tensor(1e4)))
    enc = torch.zeros(n, width, dtype=torch.float64)
    enc[:, 0::2] = torch.sin(position * freq)
    enc[:, 1::2] = torch.cos(position * freq)
    return enc.float()


class RenderHead(nn.Module):
    """logits [R, N_r] and inside mask [R, N_r] -> depth [R] (m): ``forward`` the unbounded regression (trained
    with L1), ``read_depth`` the read-out every evaluation uses."""

    def __init__(self, cfg: RendererConfig):
        super().__init__()
        self.cfg = cfg
        self.occupancy_encoder = nn.Linear(1, cfg.width)
        self.out_of_roi = nn.Parameter(torch.randn(cfg.n_points, cfg.width) * 0.02)
        self.register_buffer("depth_encoding", sinusoidal_encoding(cfg.n_points, cfg.width), persistent=False)
        layers, channels = [], cfg.width
        for i, c in enumerate(cfg.conv_channels):
            layers.append(nn.Conv1d(channels, c, cfg.kernel, cfg.stride))
            if i + 1 < len(cfg.conv_channels):
                layers.append(nn.ReLU())
            channels = c
        self.cnn = nn.Sequential(*layers)
        mlp, width = [], channels * cfg.conv_length()
        for w in cfg.mlp_widths:
            mlp += [nn.Linear(width, w), nn.ReLU()]
            width = w
        mlp.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*mlp)

    @property
    def flat_features(self) -> int:
        """Width of the flattened CNN output (232 for the paper preset)."""
        return self.mlp[0].in_features

    def forward(self, logits: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """logits [R, N_r] and inside mask [R, N_r] -> regressed depth [R] (metres, unbounded)."""
        n = self.cfg.n_points
        if logits.dim() != 2 or logits.shape[1] != n or inside.shape != logits.shape:
            raise ValueError(f"RenderHead: arguments 'logits' and 'inside' must be [R, {n}], got "
                             f"{tuple(logits.shape)} and {tuple(inside.shape)}")
        x = self.cnn[1:](self._first_conv(logits, inside))                               # [R, C, L]
        return self.mlp(x.flatten(1))[:, 0]

    def _first_conv(self, logits: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """The first convolution of the [R, W, N] map x = where(inside, l * w + b, out_of_roi) + depth
        encoding, without forming x: x = inside * (l * w + b - out_of_roi) + (out_of_roi + depth
        encoding), so conv(x) = a 2-channel conv of (inside * l, inside) with kernels folded through w and
        b, minus per-position taps of inside through the folded out-of-ROI rows, plus one [C, L] map
        shared by every ray. Same parameters and value as the unfolded layer; [R, C, L] (C the first
        conv's channels)."""
        conv, k, stride, dtype = self.cnn[0], self.cfg.kernel, self.cfg.stride, self.out_of_roi.dtype
        weight = conv.weight                                                    # [C, W, k]
        enc_w, enc_b = self.occupancy_encoder.weight[:, 0], self.occupancy_encoder.bias
        folded = torch.stack([torch.einsum("cwk,w->ck", weight, enc_w),
                              torch.einsum("cwk,w->ck", weight, enc_b)], dim=1)  # [C, 2, k]
        shared = F.conv1d((self.out_of_roi + self.depth_encoding).T[None], weight, conv.bias, stride)[0]
        rows = torch.einsum("cwk,nw->cnk", weight, self.out_of_roi)            # [C, N, k]
        length = shared.shape[1]
        taps = torch.arange(length, device=rows.device)[:, None] * stride + torch.arange(k, device=rows.device)
        per_position = rows[:, taps, torch.arange(k, device=rows.device)]      # [C, L, k]: rows[c, s j + t, t]
        mask = inside.to(dtype)
        pair = torch.stack([torch.where(inside, logits.to(dtype), torch.zeros((), dtype=dtype,
                                                                              device=logits.device)), mask], 1)
        out = F.conv1d(pair, folded, None, stride)                              # [R, C, L]
        return out - torch.einsum("rlk,clk->rcl", mask.unfold(1, k, stride), per_position) + shared

    def read_depth(self, logits: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """Depth [R] (m, float32) clamped to the samples' reach [0, ``max_depth``], so a poorly trained head
        never reports a negative depth or one beyond the rays' samples."""
        return self(logits, inside).float().clamp_(0.0, self.cfg.max_depth)


def render_rays(model, head: RenderHead, z: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor,
                times: torch.Tensor, progress: bool = False) -> torch.Tensor:
    """Depth [R] (m, float32) of any number of rays of one window, ``head.cfg.chunk_rays`` rays at a time.

    Needs only the rays' origins [R, 3], unit directions [R, 3] and times [R]; memory is bounded by the
    chunk (chunk_rays * N_r decoder queries), whatever R is. Runs under ``torch.inference_mode`` and, on
    CUDA, bf16 autocast; depths are the head's clamped read-out (``RenderHead.read_depth``).
    """
    chunk = head.cfg.chunk_rays
    out = torch.empty(origins.shape[0], device=origins.device)
    with torch.inference_mode(), inference_autocast(origins.device):
        for r0 in tqdm(range(0, origins.shape[0], chunk), desc="render", unit="chunk", disable=not progress):
            sl = slice(r0, r0 + chunk)
            logits, inside = logits_along_rays(model, z, origins[sl], directions[sl], times[sl], head.cfg)
            out[sl] = head.read_depth(logits, inside)
    return out


RAY_OBJECTIVES = ("depth_rendering", "free_space_rendering")  # the world-model baselines' losses


def occupancy_along_rays(logits: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """Probabilities [R, N_r] (float32, contiguous): sigmoid of the logits inside the ROI, 0 outside."""
    return (torch.sigmoid(logits.float()) * inside).contiguous()


def ray_objective(kind: str, logits: torch.Tensor, inside: torch.Tensor, depth: torch.Tensor,
                  cfg: RendererConfig) -> torch.Tensor:
    """The loss of a world-model baseline on rays with GT ``depth`` [R] (m).

    ``depth_rendering``: mean |d - E[l]| with E[l] from ``render_depth(mode="expected")``.
    ``free_space_rendering``: mean BCE of v^ = 1 - cummax(o) (``render_depth(mode="free_space")``) against
    v_i = 1 for samples before the return (step * i < d) and 0 after it.
    """
    occ = occupancy_along_rays(logits, inside)
    if kind == "depth_rendering":
        return (uno_ext.render_depth(occ, cfg.step, mode="expected") - depth).abs().mean()
    if kind == "free_space_rendering":
        free = uno_ext.render_depth(occ, cfg.step, mode="free_space")
        sample_depth = torch.arange(cfg.n_points, device=depth.device, dtype=depth.dtype) * cfg.step
        visible = (sample_depth[None, :] < depth[:, None]).to(free.dtype)
        return F.binary_cross_entropy(free.clamp(1e-6, 1 - 1e-6), visible)
    raise ValueError(f"argument 'kind' must be one of {RAY_OBJECTIVES}, got {kind!r}")
