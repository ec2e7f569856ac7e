"""``uno eval-bev``: BEV semantic occupancy of a fine-tuned (or from-scratch) BEV model on held-out windows.

Protocol (paper §4.2 and the appendix "BEV Semantic Occupancy Forecasting"): for every evaluated window,
the model is queried at the centres of a square grid around the ego at each evaluation time, the labels
are box membership at the same (x, y, t) (``uno.data.bev_labels``), and mAP and Soft-IoU are pooled over
every grid point of every window (``uno.eval.bev_metrics``), also per class and per time. Named grids
(``GRIDS``): ``main`` (the main text: 0.4 m over 80 m x 80 m at t = 0, 0.5, ..., 3.0 s), ``supplementary``
(the appendix: 0.2 m over 140 m x 140 m at t = 0, 0.6, ..., 3.0 s) and ``small`` (the main grid's cell
and times over the 32 m x 32 m that the ``small`` model preset covers). Reports name the grid.

Held-out windows: the synthetic world's held-out logs (seeds no training or validation log uses; the same
as ``uno demo`` and ``uno eval``), every ``window_stride``-th window; real data: the split at ``eval_root``.
"""

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import torch
from tqdm import tqdm

from uno.data.bev_labels import bev_labels
from uno.data.labelled import LabelledWindows, class_list
from uno.data.windows import spread_indices
from uno.eval.bev_metrics import BevMetrics, fmt
from uno.jobs.common import held_out_seed
from uno.loading.build import cached_dataset, check_region
from uno.loading.device import pick_device
from uno.loading.models import load_bev_model
from uno.viz.bev_semantic import plot_bev_semantic


@dataclass(frozen=True)
class BevGrid:
    """Square grid of ``cell``-metre cells over [-half, half]^2 around the ego at ``times`` (s)."""

    name: str
    cell: float
    half: float
    times: Tuple[float, ...]

    def points(self) -> torch.Tensor:
        """[N, 2] (x, y) cell centres, rows following y."""
        c = torch.arange(-self.half + self.cell / 2, self.half, self.cell, dtype=torch.float64)
        y, x = torch.meshgrid(c, c, indexing="ij")
        return torch.stack([x.flatten(), y.flatten()], 1).float()

    @property
    def side(self) -> int:
        """Cells per side of the square."""
        return round(2 * self.half / self.cell)

    def describe(self) -> str:
        """One line naming the grid, its cell and extent (m) and times (s)."""
        return (f"grid '{self.name}': {self.cell:g} m cells over {2 * self.half:g} m x {2 * self.half:g} m "
                f"around the ego at t = {', '.join(format(t, 'g') for t in self.times)} s")


GRIDS = {
    "main": BevGrid("main", 0.4, 40.0, (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)),
    "supplementary": BevGrid("supplementary", 0.2, 70.0, (0.0, 0.6, 1.2, 1.8, 2.4, 3.0)),
    "small": BevGrid("small", 0.4, 16.0, (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)),
}


def grid_named(name: str) -> BevGrid:
    """The grid of ``GRIDS`` called ``name``; ValueError listing the names otherwise."""
    if name not in GRIDS:
        raise ValueError(f"argument 'grid' must be one of {sorted(GRIDS)}, got {name!r}")
    return GRIDS[name]


@torch.no_grad()
def predict_window(model, points: torch.Tensor, grid: BevGrid, device, chunk: int = 262_144) -> torch.Tensor:
    """Probabilities [T, N, C] of ``model`` at the grid points and times for one window's points [P, 4]."""
    points = points.to(device)
    z = model.encode(points, torch.zeros(len(points), dtype=torch.int64, device=device), 1)
    xy = grid.points().to(device)
    out = []
    for t in grid.times:
        q = torch.cat([xy, torch.full((len(xy), 1), float(t), device=device)], 1)
        out.append(torch.cat([torch.sigmoid(model.decode(z, c[None])[0].float()) for c in q.split(chunk)]))
    return torch.stack(out).cpu()


def window_labels(tracks, grid: BevGrid, classes: int) -> torch.Tensor:
    """bool [T, N, C]: the labels at the grid points and times."""
    xy = grid.points()
    return torch.stack([bev_labels(tracks, torch.cat([xy, torch.full((len(xy), 1), float(t))], 1), classes)
                        for t in grid.times])


def held_out(cfg, eval_root: Optional[str], datasets: Optional[dict] = None, seed: Optional[int] = None):
    """(dataset, description) of the held-out split (``datasets``: see ``cached_dataset``; ``seed``: the first
    synthetic held-out log's, see ``uno.jobs.common.held_out_seed``)."""
    seed = held_out_seed(cfg, seed)
    if cfg.data.dataset == "synthetic":
        data = dataclasses.replace(cfg.data, options={**cfg.data.options, "logs": cfg.bev.eval_logs})
        return cached_dataset(datasets, data, seed), f"{cfg.bev.eval_logs} synthetic held-out logs (seeds {seed}+)"
    if not eval_root:
        raise ValueError(f"argument 'eval_root' must name the labelled {cfg.data.dataset} split to evaluate")
    real = cached_dataset(datasets, dataclasses.replace(cfg.data, root=eval_root), cfg.run.seed)
    return real, f"{cfg.data.dataset} at {eval_root}"


def evaluate_bev(model, cfg, names: Sequence[str], grid: BevGrid, dataset, indices: Sequence[int], device,
                 pictures: Optional[Path] = None, progress: bool = True) -> Dict:
    """Metrics summary (``BevMetrics.summary``) of ``model`` on windows ``indices`` of ``dataset``; with
    ``pictures``, writes the first window's per-class prediction-vs-label figures there."""
    found, group = class_list(cfg.bev.classes, cfg.bev.class_groups, dataset, cfg.data.dataset)
    if tuple(found) != tuple(names):
        raise ValueError(f"the model predicts classes {list(names)}, the config asks for {list(found)}")
    windows = LabelledWindows(dataset, indices, group, max(grid.times), grid.half)
    metrics = BevMetrics(names, grid.times)
    for j in tqdm(range(len(windows)), desc="eval-bev", unit="window", disable=not progress):
        sample = windows[j]
        scores = predict_window(model, sample["points"], grid, device)
        labels = window_labels(sample["bev_tracks"], grid, len(names))
        metrics.add(scores, labels)
        if pictures is not None and j == 0:
            for c, name in enumerate(names):
                plot_bev_semantic(pictures / f"bev_{name}_window{indices[0]}.png", scores[..., c], labels[..., c],
                                  grid, sample["points"], title=f"{name}: held-out window {indices[0]}")
    return metrics.summary()


def format_table(summary: Dict, grid: BevGrid) -> str:
    """Markdown: mAP and Soft-IoU (percent) pooled, then per class and per time."""
    lines = [f"{grid.describe()}", "", "| | mAP | Soft-IoU |", "|---|---|---|",
             f"| all classes | {fmt(summary['mAP'])} | {fmt(summary['soft_iou'])} |"]
    for name, r in summary["per_class"].items():
        lines.append(f"| {name} ({r['positives']} of {r['points']} points positive) | {fmt(r['ap'])} | "
                     f"{fmt(r['soft_iou'])} |")
    lines += ["", "| t (s) | " + " | ".join(format(t, "g") for t in grid.times) + " |",
              "|---" * (len(grid.times) + 1) + "|"]
    lines.append("| mAP | " + " | ".join(fmt(summary["per_time"][t]["mAP"]) for t in grid.times) + " |")
    lines.append("| Soft-IoU | " + " | ".join(fmt(summary["per_time"][t]["soft_iou"]) for t in grid.times) + " |")
    return "\n".join(lines)


def run_eval_bev(checkpoint, out_dir=None, grid: Optional[str] = None, windows: Optional[int] = None,
                 window_stride: int = 10, eval_root: Optional[str] = None, pictures: bool = True,
                 progress: bool = True, datasets: Optional[dict] = None,
                 held_out_seed: Optional[int] = None) -> Dict:
    """``uno eval-bev``: evaluates a BEV checkpoint; writes ``bev_eval_<grid>.json`` / ``.md`` (and
    pictures) to ``out_dir`` (default: the checkpoint's folder); returns the JSON's content."""
    start = time.perf_counter()
    out = Path(out_dir) if out_dir else Path(checkpoint).parent
    out.mkdir(parents=True, exist_ok=True)
    model, cfg, names = load_bev_model(checkpoint)
    device = pick_device(cfg.run.device)
    model.to(device)
    g = grid_named(grid or cfg.bev.eval_grid)
    check_region(cfg, g.half, f"evaluation grid '{g.name}'")
    if window_stride < 1:
        raise ValueError(f"argument 'window_stride' must be >= 1, got {window_stride}")
    dataset, split = held_out(cfg, eval_root, datasets, held_out_seed)
    indices = list(range(0, len(dataset), window_stride))
    if windows is not None:
        if windows < 1:
            raise ValueError(f"argument 'windows' must be >= 1, got {windows}")
        indices = [indices[i] for i in spread_indices(len(indices), windows)]
    split += f", {len(indices)} of {len(dataset)} windows (every {window_stride}th" + \
        (f", {windows} spread evenly)" if windows else ")")
    print(f"evaluating {checkpoint} on {split}; {g.describe()}", flush=True)
    summary = evaluate_bev(model, cfg, names, g, dataset, indices, device, out if pictures else None, progress)
    result = {"checkpoint": str(checkpoint), "head": cfg.bev.head, "trainable": cfg.bev.trainable,
              "labelled_frames": cfg.bev.labels or "all", "grid": dataclasses.asdict(g), "split": split,
              "windows": indices,
              "device": torch.cuda.get_device_name(device) if device.type == "cuda" else str(device), "wall_s": time.perf_counter() - start, **summary}
    (out / f"bev_eval_{g.name}.json").write_text(json.dumps(result, indent=2))
    table = f"BEV semantic occupancy of {checkpoint} on {split}\n\n" + format_table(summary, g)
    (out / f"bev_eval_{g.name}.md").write_text(table + "\n")
    print(table)
    return result
