"""Point cloud forecast pictures: predicted against recorded returns, seen from above, per horizon."""

from pathlib import Path
from typing import Mapping, Sequence, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from uno.viz.figures import save_figure  # noqa: E402


def plot_pointcloud_forecast(path: Union[str, Path], clouds: Mapping[str, np.ndarray], times: Sequence[float],
                             extent: float = 40.0, title: str = "") -> None:
    """One panel per time t: ``clouds["true_<t>"]`` (recorded returns, grey) and ``clouds["pred_<t>"]``
    (forecast returns of the same rays, red), [N, 3] metres in the ego frame, within +-``extent`` m."""
    fig, axes = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.4), squeeze=False)
    for ax, t in zip(axes[0], times):
        for key, colour, size in ((f"true_{t:g}", "0.55", 0.6), (f"pred_{t:g}", "tab:red", 0.6)):
            p = np.asarray(clouds[key])
            near = (np.abs(p[:, 0]) < extent) & (np.abs(p[:, 1]) < extent)
            ax.scatter(p[near, 0], p[near, 1], s=size, c=colour, linewidths=0, rasterized=True)
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:g} s: recorded (grey) vs forecast (red)", fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    save_figure(fig, path, title)
