"""Bird's-eye pictures of an occupancy forecast: the input sweeps, the model's occupancy at t = 0, 1, 2,
3 s and the oracle's ground truth at the same times.

A BEV cell's value is the maximum over a few heights in a band (probability for the model, 0/1 for
the oracle), so a cell shows as occupied when anything in its column at road-user height is.
"""

from pathlib import Path
from typing import Callable, Sequence, Tuple, Union

import matplotlib

matplotlib.use("Agg")  # files only; no display on training machines
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402


def bev_queries(roi, cell: float, heights: Sequence[float], t: float) -> Tuple[torch.Tensor, Tuple[int, int]]:
    """Queries [rows * cols * len(heights), 4] at the centres of a BEV grid over ``roi`` at time ``t``,
    ordered (row, column, height); rows follow y, columns follow x. Returns them and (rows, cols)."""
    (x_lo, x_hi), (y_lo, y_hi) = roi
    xs = torch.arange(x_lo + cell / 2, x_hi, cell)
    ys = torch.arange(y_lo + cell / 2, y_hi, cell)
    y, x, z = torch.meshgrid(ys, xs, torch.tensor(list(heights), dtype=torch.float32), indexing="ij")
    q = torch.stack([x, y, z, torch.full_like(x, t)], -1).reshape(-1, 4)
    return q, (len(ys), len(xs))


def forecast_maps(predict: Callable[[torch.Tensor], torch.Tensor], oracle: Callable[[torch.Tensor], torch.Tensor],
                  roi, cell: float, heights: Sequence[float], times: Sequence[float]):
    """[T, rows, cols] BEV maps of ``predict(queries) -> prob [N]`` and ``oracle(queries) -> bool [N]``."""
    predicted, truth = [], []
    for t in times:
        q, shape = bev_queries(roi, cell, heights, t)
        predicted.append(predict(q).float().view(*shape, len(heights)).amax(-1))
        truth.append(oracle(q).float().view(*shape, len(heights)).amax(-1))
    return torch.stack(predicted), torch.stack(truth)


def plot_forecast(path: Union[str, Path], points: torch.Tensor, predicted: torch.Tensor, truth: torch.Tensor,
                  roi, times: Sequence[float], title: str = "") -> None:
    """Writes a PNG: column 0 the history points (colour = time) and the newest sweep; then for each time
    the model's occupancy probability (top) above the oracle's occupancy (bottom).

    points [P, 4] (x, y, z, t); predicted, truth [T, rows, cols] on the BEV grid of ``roi``.
    """
    (x_lo, x_hi), (y_lo, y_hi) = roi
    extent = (x_lo, x_hi, y_lo, y_hi)
    fig, axes = plt.subplots(2, len(times) + 1, figsize=(3.2 * (len(times) + 1), 6.4), squeeze=False)
    p = points.cpu()
    history = axes[0, 0].scatter(p[:, 0], p[:, 1], c=p[:, 3], s=0.3, cmap="viridis")
    axes[0, 0].set_title("input sweeps (colour: t [s])")
    fig.colorbar(history, ax=axes[0, 0], fraction=0.046)
    newest = p[p[:, 3] > p[:, 3].max() - 0.1]
    axes[1, 0].scatter(newest[:, 0], newest[:, 1], s=0.3, c="k")
    axes[1, 0].set_title("newest sweep (persistence)")
    for col, t in enumerate(times, start=1):
        axes[0, col].imshow(predicted[col - 1].cpu(), origin="lower", extent=extent, vmin=0, vmax=1, cmap="magma")
        axes[0, col].set_title(f"model, t = {t:g} s")
        axes[1, col].imshow(truth[col - 1].cpu(), origin="lower", extent=extent, vmin=0, vmax=1, cmap="magma")
        axes[1, col].set_title(f"oracle, t = {t:g} s")
    for ax in axes.flat:
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(y_lo, y_hi)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
