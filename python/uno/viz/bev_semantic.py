"""Pictures of BEV semantic occupancy: for one class, the predicted occupancy (top row) against the box
labels (bottom row) at each evaluation time, and the input sweeps; and the Fig. 3-shaped curve of mAP
against the number of labelled frames."""

from pathlib import Path
from typing import Dict, Sequence, Union

import matplotlib

matplotlib.use("Agg")  # files only; no display on training machines
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from uno.viz.figures import save_figure  # noqa: E402


def plot_bev_semantic(path: Union[str, Path], predicted: torch.Tensor, labels: torch.Tensor, grid,
                      points: torch.Tensor, title: str = "") -> None:
    """Writes a PNG: column 0 the history points; then per time the prediction (probability) over the label.

    predicted [T, N] probabilities and labels [T, N] bool at the points of ``grid`` (``uno.jobs.eval_bev.BevGrid``,
    N = side * side, rows following y); points [P, 4] the window's input (x, y, z, t).
    """
    side, h = grid.side, grid.half
    extent = (-h, h, -h, h)
    times = grid.times
    fig, axes = plt.subplots(2, len(times) + 1, figsize=(2.8 * (len(times) + 1), 5.8), squeeze=False)
    p = points.cpu().numpy()
    near = (abs(p[:, 0]) < h) & (abs(p[:, 1]) < h)
    axes[0, 0].scatter(p[near, 0], p[near, 1], c=p[near, 3], s=0.2, cmap="viridis")
    axes[0, 0].set_title("input sweeps (colour: t)")
    axes[1, 0].axis("off")
    for col, t in enumerate(times, start=1):
        for row, (maps, who) in enumerate(((predicted, "predicted"), (labels.float(), "label"))):
            axes[row, col].imshow(maps[col - 1].view(side, side).cpu().numpy(), origin="lower", extent=extent,
                                  vmin=0, vmax=1, cmap="magma")
            axes[row, col].set_title(f"{who}, t = {t:g} s", fontsize=9)
    for ax in axes.flat:
        ax.set_xlim(-h, h)
        ax.set_ylim(-h, h)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    save_figure(fig, path, title, dpi=100)


def plot_label_curve(path: Union[str, Path], curves: Dict[str, Sequence[tuple]], title: str = "") -> None:
    """Writes the Fig. 3-shaped PNG: mAP (percent) against labelled frames (log x axis), one line per method.

    curves: {method: [(labelled frames, mAP in [0, 1] or None), ...]}; None points are left out."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method, points in curves.items():
        pts = sorted((n, m * 100) for n, m in points if m is not None)
        if pts:
            ax.plot([n for n, _ in pts], [m for _, m in pts], marker="o", ms=4, lw=1.5, label=method)
    ax.set_xscale("log")
    ax.set(xlabel="Number of labeled training frames", ylabel="mAP", ylim=(-5, 100), title=title)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(loc="lower right", frameon=False)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
