"""The learning-curve picture of a world model: its held-out objective and a forecasting metric against steps."""

from pathlib import Path
from typing import Optional, Sequence, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402


def plot_learning_curve(path: Union[str, Path], title: str, objective: Sequence[Sequence[float]],
                        metric_name: Optional[str] = None, metric: Sequence[Sequence[float]] = ()) -> None:
    """Writes a PNG: the held-out objective [[step, value], ...] (left axis) and, when given, the forecasting
    metric [[step, value], ...] named ``metric_name`` (right axis), against steps on a log axis."""
    fig, ax = plt.subplots(figsize=(7.2, 4.6), layout="constrained")
    ax.plot([s for s, _ in objective], [v for _, v in objective], color="tab:blue", lw=1.5, label="held-out objective")
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # labelled decades only: no overlapping labels
    ax.set(xlabel="training step", ylabel="held-out objective")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    handles, labels = ax.get_legend_handles_labels()
    if metric:
        right = ax.twinx()
        right.plot([s for s, _ in metric], [v for _, v in metric], color="tab:red", marker="o", ms=4, lw=1.2,
                   label=metric_name)
        right.set_ylabel("forecasting metric (legend)")
        more = right.get_legend_handles_labels()
        handles, labels = handles + more[0], labels + more[1]
    fig.legend(handles, labels, loc="outside lower center", frameon=False, fontsize=9)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
