"""Point cloud forecasting benchmark: every method on every held-out window, scored per future sweep,
and the results as tables shaped like the paper's Table 1 (methods), Table 3 (pre-training procedures)
and the appendix table of rendering methods (thresholds vs learned).
"""

import json
from pathlib import Path
from typing import Callable, Dict, Sequence

import torch
from tqdm import tqdm

from .pointcloud_metrics import MetricAccumulator, frame_metrics_4docc, frame_metrics_evalkit
from .ray_training import future_rays

DepthMethod = Callable[[Dict, Dict[str, torch.Tensor]], torch.Tensor]

TABLES = {
    "Table 1: point cloud forecasting": ("RayTracing", "UnO"),
    "Table 3: pre-training procedures (learned renderer on each)": (
        "Depth-Rendering", "Free-Space-Rendering", "Unbalanced UnO", "UnO"),
    "Rendering (appendix): thresholded vs learned": (
        "UnO, threshold 0.5", "UnO, threshold 0.8", "UnO, threshold 0.9", "UnO, threshold 0.95", "UnO"),
}
COLUMNS = (("NFCD", "NFCD (m^2)", 1.0), ("CD", "CD (m^2)", 1.0), ("AbsRel", "AbsRel (%)", 100.0),
           ("L1", "L1 (m)", 1.0))


def sweep_label(times: torch.Tensor) -> str:
    """'0.6s'-style label of a future sweep from its rays' emission times (s): a sweep starts at its
    nominal offset and spans one LiDAR turn after it."""
    return f"{float(times.min()):.1f}s"


def evaluate_forecasts(methods: Dict[str, DepthMethod], dataset, indices: Sequence[int], device,
                       mode: str = "evalkit", ray_stride: int = 1, progress: bool = True) -> Dict[str, Dict]:
    """Scores each method on the future sweeps of windows ``indices`` of ``dataset``.

    Every window and every future sweep is a frame (none dropped); ``ray_stride`` keeps every n-th ray
    of a sweep (the AV2 challenge scores a random 10-20 % subset). ``mode``: ``evalkit`` or ``4d-occ``
    (see ``pointcloud_metrics``). Returns {method: MetricAccumulator.summary()}.
    """
    accumulators = {name: MetricAccumulator() for name in methods}
    for index in tqdm(indices, desc="eval windows", unit="window", disable=not progress):
        sample = dataset[index]
        rays = future_rays(sample, device)
        keep = torch.arange(0, rays["depth"].shape[0], ray_stride, device=device)
        rays = {k: v[keep] for k, v in rays.items()}
        for name, method in methods.items():
            depth = method(sample, rays)
            if depth.shape != rays["depth"].shape or not torch.isfinite(depth).all():
                raise ValueError(f"method {name!r} returned depths of shape {tuple(depth.shape)} (finite?) for "
                                 f"{rays['depth'].shape[0]} rays of window {index}")
            for sweep in torch.unique(rays["sweep"]):
                sel = rays["sweep"] == sweep
                accumulators[name].add(sweep_label(rays["times"][sel]),
                                       _frame(mode, rays, sel, depth.to(rays["depth"].dtype)))
    return {name: acc.summary() for name, acc in accumulators.items()}


def _frame(mode: str, rays: Dict[str, torch.Tensor], sel: torch.Tensor, depth: torch.Tensor) -> Dict[str, float]:
    o, u, d_gt, d_pred = rays["origins"][sel], rays["directions"][sel], rays["depth"][sel], depth[sel]
    if mode == "evalkit":
        return frame_metrics_evalkit(o, u, d_gt, d_pred)
    if mode == "4d-occ":
        return frame_metrics_4docc(o.mean(dim=0), o + u * d_gt[:, None], o + u * d_pred[:, None])
    raise ValueError(f"argument 'mode' must be 'evalkit' or '4d-occ', got {mode!r}")


def markdown_tables(summaries: Dict[str, Dict], split: str, mode: str) -> str:
    """The paper-shaped tables (rows = methods present, columns NFCD, CD, AbsRel, L1) in Markdown."""
    lines = [f"Split evaluated: {split}. Protocol: {mode}.", ""]
    for title, rows in TABLES.items():
        rows = [r for r in rows if r in summaries]
        if not rows:
            continue
        lines += [f"### {title}", "", "| method | " + " | ".join(c[1] for c in COLUMNS) + " | frames |",
                  "| --- |" + " ---: |" * (len(COLUMNS) + 1)]
        for r in rows:
            avg = summaries[r]["average"]
            lines.append(f"| {r} | " + " | ".join(f"{avg[k] * scale:.3f}" for k, _, scale in COLUMNS)
                         + f" | {avg['frames']} |")
        lines.append("")
    return "\n".join(lines)


def write_results(out_dir, summaries: Dict[str, Dict], split: str, mode: str, extra: Dict = None) -> str:
    """Writes ``results.md`` and ``results.json`` (per method: averages and per-horizon numbers, AbsRel
    as a fraction) into ``out_dir``; returns the Markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown_tables(summaries, split, mode)
    (out / "results.md").write_text(md)
    doc = {"split": split, "mode": mode, "methods": summaries, **(extra or {})}
    (out / "results.json").write_text(json.dumps(doc, indent=2))
    return md
