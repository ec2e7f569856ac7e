"""Bird's-eye-view pictures (matplotlib, Agg): sweeps with their boxes, and pseudo-labels.

``tools/plot_sweep.py`` and ``tools/plot_pseudo_labels.py`` draw them from the command line.
"""

from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402


def _box_corners(box: np.ndarray) -> np.ndarray:
    """BEV corners [4, 2] of a box row (x, y, z, l, w, h, yaw, ...)."""
    x, y, _, l, w, _, yaw = box[:7]
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[l, w], [l, -w], [-l, -w], [-l, w]]) / 2
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1)


def plot_sweep(points: np.ndarray, boxes: Optional[np.ndarray], out: str, class_names=(),
               extent: float = 60.0, title: str = "") -> None:
    """Points [N, >=3] coloured by height and boxes [M, 9] (x, y, z, l, w, h, yaw, t, class)
    outlined by class, within +-extent metres of the ego; written to ``out``."""
    points = np.asarray(points)
    fig, ax = plt.subplots(figsize=(9, 9))
    near = (np.abs(points[:, 0]) < extent) & (np.abs(points[:, 1]) < extent)
    sc = ax.scatter(points[near, 0], points[near, 1], c=points[near, 2], s=0.3, cmap="viridis",
                    vmin=-0.5, vmax=4.0, linewidths=0)
    fig.colorbar(sc, ax=ax, fraction=0.04, label="z (m)")
    if boxes is not None and len(boxes):
        cmap = plt.get_cmap("tab10")
        seen = set()
        for b in np.asarray(boxes):
            k = int(b[8])
            name = class_names[k] if k < len(class_names) else str(k)
            ax.add_patch(Polygon(_box_corners(b), closed=True, fill=False, lw=1.0, color=cmap(k % 10),
                                 label=None if name in seen else name))
            seen.add(name)
        ax.legend(loc="upper right", fontsize=8)
    ax.plot([0], [0], marker="^", color="red", ms=8)
    ax.set(xlim=(-extent, extent), ylim=(-extent, extent), aspect="equal", xlabel="x (m)",
           ylabel="y (m)", title=title)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_pseudo_labels(sample: dict, queries, labels, out: str, extent: float = 40.0) -> None:
    """Sampled negatives (blue) and positives (red) over the window's returns (grey) and ray origins
    (black), whole view and a 6 m zoom ahead of the ego; written to ``out``."""
    q, lab = np.asarray(queries.cpu()), np.asarray(labels.cpu()).astype(bool)
    pts, org = sample["rays_point"].numpy(), sample["rays_origin"].numpy()
    fig, axes = plt.subplots(1, 2, figsize=(16, 8))
    for ax, ext, centre, size in ((axes[0], extent, (0.0, 0.0), 0.4), (axes[1], 3.0, None, 4.0)):
        if centre is None:  # zoom on the positive nearest to 10 m ahead
            pos = q[lab]
            centre = tuple(pos[np.argmin(np.hypot(pos[:, 0] - 10, pos[:, 1])), :2]) if len(pos) else (10.0, 0.0)
        ax.scatter(pts[:, 0], pts[:, 1], s=size * 0.5, c="0.7", linewidths=0, label="returns")
        ax.scatter(q[~lab, 0], q[~lab, 1], s=size, c="tab:blue", linewidths=0, label="negatives (free)")
        ax.scatter(q[lab, 0], q[lab, 1], s=size, c="tab:red", linewidths=0, label="positives (occupied)")
        ax.scatter(org[:, 0], org[:, 1], s=6, c="k", label="ray origins")
        ax.set(xlim=(centre[0] - ext, centre[0] + ext), ylim=(centre[1] - ext, centre[1] + ext),
               aspect="equal", xlabel="x (m)", ylabel="y (m)")
    axes[0].legend(loc="upper right", markerscale=6)
    axes[0].set_title(f"{sample['meta']['dataset']} {sample['meta']['log_id']}: pseudo-labels")
    axes[1].set_title("zoom: positives within delta behind returns")
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
