"""Point cloud forecasting benchmark: every method on every held-out window, each method's depths computed
once and scored per future sweep in each protocol, and the results as tables shaped like the paper's:
Table 1 (point cloud forecasting, scored by the 4D-Occ protocol) and Table 3 (pre-training procedures on
Argoverse 2 Sensor, the challenge kit's protocol), each with a row for every method evaluated.
"""

import json
from pathlib import Path
from typing import Callable, Dict, List, Sequence

import torch
from tqdm import tqdm

from .pointcloud_metrics import MODES, MetricAccumulator, frame_metrics_4docc, frame_metrics_evalkit
from .ray_training import future_rays

DepthMethod = Callable[[Dict, Dict[str, torch.Tensor]], torch.Tensor]

TABLES = {
    "4d-occ": "Table 1 (shape): point cloud forecasting, 4D-Occ protocol (4d-occ)",
    "evalkit": "Table 3 (shape): point cloud forecasting, Argoverse 2 challenge protocol (evalkit)",
}
"""Title of each protocol's table."""
ROWS = ("RayTracing", "Depth-Rendering", "Free-Space-Rendering", "Unbalanced UnO", "UnO, threshold 0.5",
        "UnO, threshold 0.8", "UnO, threshold 0.9", "UnO, threshold 0.95", "UnO")
"""Row order: the paper's baselines, then UnO with thresholded rendering, then UnO (learned renderer)."""
LABELS = {"UnO": "UnO (learned renderer)"}
COLUMNS = (("NFCD", "NFCD (m^2)", 1.0), ("CD", "CD (m^2)", 1.0), ("AbsRel", "AbsRel (%)", 100.0),
           ("L1", "L1 (m)", 1.0))


def sweep_label(times: torch.Tensor) -> str:
    """'0.6s'-style label of a future sweep from its rays' emission times (s): a sweep starts at its
    nominal offset and spans one LiDAR turn after it."""
    return f"{float(times.min()):.1f}s"


def evaluate_forecasts(methods: Dict[str, DepthMethod], dataset, indices: Sequence[int], device,
                       modes: Sequence[str] = MODES, ray_stride: int = 1,
                       progress: bool = True) -> Dict[str, Dict[str, Dict]]:
    """Scores each method on the future sweeps of windows ``indices`` of ``dataset`` in each protocol.

    Every window and every future sweep is a frame (none dropped); ``ray_stride`` keeps every n-th ray
    of a sweep (the AV2 challenge scores a random 10-20 % subset). A method predicts each window once; the
    same depths are scored in every protocol of ``modes`` (``evalkit``, ``4d-occ``: see
    ``pointcloud_metrics``). Returns {mode: {method: MetricAccumulator.summary()}}.
    """
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise ValueError(f"argument 'modes' must name one or more of {MODES}, got {list(modes)}")
    accumulators = {mode: {name: MetricAccumulator() for name in methods} for mode in modes}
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
            depth = depth.to(rays["depth"].dtype)
            for sweep in torch.unique(rays["sweep"]):
                sel = rays["sweep"] == sweep
                for mode in modes:
                    accumulators[mode][name].add(sweep_label(rays["times"][sel]), _frame(mode, rays, sel, depth))
    return {mode: {name: acc.summary() for name, acc in accs.items()} for mode, accs in accumulators.items()}


def _frame(mode: str, rays: Dict[str, torch.Tensor], sel: torch.Tensor, depth: torch.Tensor) -> Dict[str, float]:
    o, u, d_gt, d_pred = rays["origins"][sel], rays["directions"][sel], rays["depth"][sel], depth[sel]
    if mode == "evalkit":
        return frame_metrics_evalkit(o, u, d_gt, d_pred)
    return frame_metrics_4docc(o.mean(dim=0), o + u * d_gt[:, None], o + u * d_pred[:, None])


def _rows(summaries: Dict[str, Dict]) -> List[str]:
    return [r for r in ROWS if r in summaries] + [r for r in summaries if r not in ROWS]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> List[str]:
    return (["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1)]
            + ["| " + " | ".join(row) + " |" for row in rows] + [""])


def markdown_tables(results: Dict[str, Dict[str, Dict]], split: str) -> str:
    """Markdown: per protocol, the paper-shaped table (a row per method, columns NFCD, CD, AbsRel, L1 averaged
    over all frames, the lowest of each column in bold), then each metric per horizon."""
    lines = [f"Split evaluated: {split}.", ""]
    for mode in [m for m in TABLES if m in results]:  # Table 1 first
        summaries = results[mode]
        rows = _rows(summaries)
        best = {k: min(summaries[r]["average"][k] for r in rows) for k, _, _ in COLUMNS}
        cells = [[LABELS.get(r, r)]
                 + [(f"**{v * scale:.3f}**" if v == best[k] else f"{v * scale:.3f}")
                    for k, _, scale in COLUMNS for v in [summaries[r]["average"][k]]]
                 + [str(summaries[r]["average"]["frames"])] for r in rows]
        lines += [f"### {TABLES[mode]}", ""] + _table(["method", *(c[1] for c in COLUMNS), "frames"], cells)
        horizons = sorted(summaries[rows[0]]["per_horizon"], key=lambda h: float(h.rstrip("s")))
        for k, title, scale in COLUMNS:
            cells = [[LABELS.get(r, r)] + [f"{summaries[r]['per_horizon'][h][k] * scale:.3f}" for h in horizons]
                     for r in rows]
            lines += [f"#### {mode}, {title} per horizon", ""] + _table(["method", *horizons], cells)
    return "\n".join(lines)


def write_results(out_dir, results: Dict[str, Dict[str, Dict]], split: str, extra: Dict = None) -> str:
    """Writes ``results.md`` and ``results.json`` ({"split", "protocols": {mode: {"table", "methods": {method:
    averages and per-horizon numbers, AbsRel as a fraction}}}, **extra}) into ``out_dir``; returns the
    Markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown_tables(results, split)
    (out / "results.md").write_text(md)
    protocols = {mode: {"table": TABLES[mode], "methods": summaries} for mode, summaries in results.items()}
    (out / "results.json").write_text(json.dumps({"split": split, "protocols": protocols, **(extra or {})},
                                                 indent=2))
    return md
