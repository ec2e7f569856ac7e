"""Bird's-eye pictures of an occupancy forecast: the input sweeps, the model's occupancy at t = 0, 1, 2,
3 s and the oracle's ground truth at the same times.

A BEV cell's value is the maximum over a few heights in a band (probability for the model, 0/1 for
the oracle), so a cell shows as occupied when anything in its column at road-user height is.
"""

from pathlib import Path
from typing import Callable, Optional, Sequence, Tuple, Union

import matplotlib

matplotlib.use("Agg")  # files only; no display on training machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from uno.viz.figures import save_figure  # noqa: E402


def bev_queries(roi, cell: float, heights: Sequence[float], t: float) -> Tuple[torch.Tensor, Tuple[int, int]]:
    """Queries [rows * cols * len(heights), 4] at the centres of a BEV grid over ``roi`` at time ``t``,
    ordered (row, column, height); rows follow y, columns follow x. Returns them and (rows, cols)."""
    (x_lo, x_hi), (y_lo, y_hi) = roi
    xs = torch.arange(x_lo + cell / 2, x_hi, cell)
    ys = torch.arange(y_lo + cell / 2, y_hi, cell)
    y, x, z = torch.meshgrid(ys, xs, torch.tensor(list(heights), dtype=torch.float32), indexing="ij")
    q = torch.stack([x, y, z, torch.full_like(x, t)], -1).reshape(-1, 4)
    return q, (len(ys), len(xs))


def forecast_maps(predict: Callable[[torch.Tensor], torch.Tensor],
                  oracle: Callable[[torch.Tensor], torch.Tensor],
                  roi, cell: float, heights: Sequence[float], times: Sequence[float]):
    """[T, rows, cols] BEV maps of ``predict(queries) -> prob [N]`` and ``oracle(queries) -> bool [N]``."""
    predicted, truth = [], []
    for t in times:
        q, shape = bev_queries(roi, cell, heights, t)
        predicted.append(predict(q).float().view(*shape, len(heights)).amax(-1))
        truth.append(oracle(q).float().view(*shape, len(heights)).amax(-1))
    return torch.stack(predicted), torch.stack(truth)


def plot_forecast(path: Union[str, Path], points: torch.Tensor, predicted: torch.Tensor,
                  truth: Optional[torch.Tensor], roi, times: Sequence[float], title: str = "") -> None:
    """Writes a PNG: column 0 the history points (colour = time) and the newest sweep; then for each time
    the model's occupancy probability (top) above the oracle's occupancy (bottom; left out when ``truth`` is
    None, as for real logs).

    points [P, 4] (x, y, z, t); predicted, truth [T, rows, cols] on the BEV grid of ``roi`` (NaN: unknown).
    """
    rows = [(predicted, "model")] + ([(truth, "oracle")] if truth is not None else [])
    fig, axes = plt.subplots(2, len(times) + 1, figsize=(3.2 * (len(times) + 1), 6.4), squeeze=False)
    _history(axes[0, 0], axes[1, 0], fig, points, roi)
    for col, t in enumerate(times, start=1):
        for row, (maps, who) in enumerate(rows):
            _occupancy(axes[row, col], maps[col - 1], roi, f"{who}, t = {t:g} s")
        if truth is None:
            axes[1, col].axis("off")
    for ax in axes.flat:
        _frame(ax, roi)
    save_figure(fig, path, title)


def animate_forecast(path: Union[str, Path], points: torch.Tensor, predicted: torch.Tensor,
                     truth: Optional[torch.Tensor], roi, times: Sequence[float], title: str = "",
                     seconds_per_frame: float = 0.8) -> None:
    """Writes a GIF, one frame per time: the history points, the model's occupancy at t and (unless ``truth``
    is None) the oracle's. Shapes as ``plot_forecast``."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    panels = 3 if truth is not None else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.0 * panels, 4.2), squeeze=False)
    axes = axes[0]
    _history(axes[0], None, fig, points, roi)

    def draw(k: int):
        for ax, (maps, who) in zip(axes[1:], [(predicted, "model"), (truth, "oracle")]):
            ax.clear()
            _occupancy(ax, maps[k], roi, f"{who}, t = {times[k]:g} s")
        for ax in axes:
            _frame(ax, roi)
        return list(axes)

    draw(0)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    FuncAnimation(fig, draw, frames=len(times), blit=False).save(
        path, writer=PillowWriter(fps=1.0 / seconds_per_frame), dpi=80)
    plt.close(fig)


def _history(ax, newest_ax, fig, points: torch.Tensor, roi, cell: float = 0.2) -> None:
    """The history points as BEV images of ``cell`` m (a scatter of 1e5 points is slow to draw): each cell
    coloured by the time of its newest point; below it, the cells the newest sweep hits."""
    (x_lo, x_hi), (y_lo, y_hi) = roi
    p = points.cpu().numpy()
    cols, rows = round((x_hi - x_lo) / cell), round((y_hi - y_lo) / cell)
    j, i = np.floor((p[:, 0] - x_lo) / cell).astype(int), np.floor((p[:, 1] - y_lo) / cell).astype(int)
    ok = (j >= 0) & (j < cols) & (i >= 0) & (i < rows)
    newest = np.full((rows, cols), -np.inf)
    np.maximum.at(newest, (i[ok], j[ok]), p[ok, 3])
    extent = (x_lo, x_hi, y_lo, y_hi)
    shown = np.where(np.isfinite(newest), newest, np.nan)
    image = ax.imshow(shown, origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
    ax.set_title("input sweeps (colour: t [s])")
    fig.colorbar(image, ax=ax, fraction=0.046)
    if newest_ax is not None:
        current = np.isfinite(newest) & (newest > p[:, 3].max() - 0.1) if len(p) else np.zeros_like(newest, bool)
        newest_ax.imshow(current, origin="lower", extent=extent, cmap="gray_r", interpolation="nearest")
        newest_ax.set_title("newest sweep (persistence)")


def _occupancy(ax, bev: torch.Tensor, roi, title: str) -> None:
    (x_lo, x_hi), (y_lo, y_hi) = roi
    ax.imshow(bev.cpu().numpy(), origin="lower", extent=(x_lo, x_hi, y_lo, y_hi), vmin=0, vmax=1, cmap="magma")
    ax.set_title(title)


def _frame(ax, roi) -> None:
    (x_lo, x_hi), (y_lo, y_hi) = roi
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
