"""Point cloud forecasting benchmark: every method on every held-out window, each method's depths computed
once and scored per horizon in each protocol, and the results as tables shaped like the paper's: Table 1
(point cloud forecasting, scored by the 4D-Occ protocol) and Table 3 (pre-training procedures on Argoverse 2
Sensor, the challenge kit's protocol), each with a row for every method evaluated, then the same numbers
broken down by range, by static vs moving returns and by inside vs outside the model's region.

Horizons are times (``uno.data.windows.EVAL_HORIZONS_S``): for each, the future sweep of the window whose
first return is nearest that time is scored, and it must lie within half a sweep period of it.
"""

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from tqdm import tqdm

from uno.data.rays import future_rays, select_horizons
from uno.data.windows import spread_indices, window_sweeps
from uno.eval.pointcloud_metrics import (
    METRICS,
    MODES,
    MetricAccumulator,
    depth_errors,
    frame_metrics_4docc,
    frame_metrics_evalkit,
    ray_errors_4docc,
)

DepthMethod = Callable[[Dict, Dict[str, torch.Tensor]], Union[torch.Tensor, Dict[str, torch.Tensor]]]
"""(window, rays) -> depth [R] (m), or {row name: depth [R]} for a method that gives several rows."""

TABLES = {
    "4d-occ": "Table 1 (shape): point cloud forecasting, 4D-Occ protocol (4d-occ)",
    "evalkit": "Table 3 (shape): point cloud forecasting, Argoverse 2 challenge protocol (evalkit)",
}
"""Title of each protocol's table."""
ROWS = ("Oracle occupancy", "RayTracing", "Depth-Rendering", "Free-Space-Rendering", "Unbalanced UnO",
        "UnO, threshold 0.5", "UnO, threshold 0.8", "UnO, threshold 0.9", "UnO, threshold 0.95", "UnO")
"""Row order: the oracle floor, the paper's baselines, UnO with thresholded rendering, UnO (learned renderer)."""
LABELS = {"UnO": "UnO (learned renderer)"}
COLUMNS = (("NFCD", "NFCD (m^2)", 1.0), ("CD", "CD (m^2)", 1.0), ("AbsRel", "AbsRel (%)", 100.0),
           ("L1", "L1 (m)", 1.0))
RANGES_M = ((0.0, 20.0), (20.0, 40.0), (40.0, 70.0), (70.0, math.inf))
"""Bins of the GT return's distance from its ray's origin for the per-range breakdown."""
MOVING_NUDGE_M = 0.05  # a return lies on a surface: test 5 cm behind it whether it is inside a moving box


def non_overlapping_windows(dataset) -> Tuple[List[int], str]:
    """Indices of the windows of ``dataset`` (a ``WindowDataset``) whose time spans, first history sweep to
    last future sweep, do not overlap: greedily in time per log. Returns (indices, a phrase saying so)."""
    chosen, strides, last_end = [], [], {}
    for i, (li, ref) in enumerate(dataset.index):
        ts = dataset.logs[li].sweep_timestamps_ns
        history, future = window_sweeps(ts, ref, dataset.cfg)
        start, end = int(ts[min(history)]), int(ts[max(future + history)])
        if li in last_end and start <= last_end[li][0]:
            continue
        if li in last_end:
            strides.append(ref - last_end[li][1])
        last_end[li] = (end, ref)
        chosen.append(i)
    if not strides:
        return chosen, "every window whose span does not overlap another's (one per log)"
    stride = f"{min(strides)}" if min(strides) == max(strides) else f"{min(strides)}-{max(strides)}"
    return chosen, f"every window whose span does not overlap another's (one every {stride} sweeps per log)"


def held_out_windows(dataset, windows: Optional[int] = None) -> Tuple[List[int], str]:
    """``non_overlapping_windows`` of ``dataset``, or ``windows`` of them spread evenly (a quick option, which
    the returned phrase names)."""
    indices, how = non_overlapping_windows(dataset)
    if windows is None:
        return indices, how
    if windows < 1:
        raise ValueError(f"argument 'windows' must be >= 1, got {windows}")
    picked = [indices[i] for i in spread_indices(len(indices), windows)]
    return picked, f"{len(picked)} windows spread over the non-overlapping ones (quick option --windows {windows})"


def breakdown_groups(rays: Dict[str, torch.Tensor], roi=None, moving: Optional[torch.Tensor] = None
                     ) -> Dict[str, torch.Tensor]:
    """{group: bool [R]} of the rays for the breakdown: GT range bins (``RANGES_M``), inside / outside the
    model's BEV region ``roi`` = ((x_lo, x_hi), (y_lo, y_hi)) by the return's x, y, static / moving
    returns (``moving`` bool [R], when known)."""
    d = rays["depth"]
    groups = {(f"{lo:g}-{hi:g} m" if math.isfinite(hi) else f">{lo:g} m"): (d >= lo) & (d < hi)
              for lo, hi in RANGES_M}
    if roi is not None:
        p = rays["origins"] + rays["directions"] * d[:, None]
        inside = (p[:, 0] >= roi[0][0]) & (p[:, 0] < roi[0][1]) & (p[:, 1] >= roi[1][0]) & (p[:, 1] < roi[1][1])
        groups["inside region"], groups["outside region"] = inside, ~inside
    if moving is not None:
        groups["static"], groups["moving"] = ~moving, moving
    return groups


BREAKDOWN_METRICS = ("AbsRel", "L1")
"""Metrics of the breakdown groups: per-ray errors (a group's rays are part of a cloud, so no CD of their own)."""


def _frame(mode: str, rays: Dict[str, torch.Tensor], sel: torch.Tensor, depth: torch.Tensor, clouds: bool = True,
           distances: Optional[Dict[str, float]] = None):
    """A frame's metrics on the rays ``sel``; only the per-ray errors (L1, AbsRel) unless ``clouds``
    (``distances``: the frame's NFCD and CD when another protocol already computed them)."""
    if not sel.any():
        return None
    o, u, d_gt, d_pred = rays["origins"][sel], rays["directions"][sel], rays["depth"][sel], depth[sel]
    if mode == "evalkit":
        if not clouds:
            l1, absrel = depth_errors(d_gt, d_pred)
            return {"L1": l1, "AbsRel": absrel}
        return frame_metrics_evalkit(o, u, d_gt, d_pred, distances=distances)
    if not clouds:
        return ray_errors_4docc(o, u, d_gt, d_pred)
    return frame_metrics_4docc(o, u, d_gt, d_pred, distances=distances)


CHALLENGE_RAY_STRIDE = 5
"""The AV2 4D occupancy challenge scores a 20% subset of each future sweep: every 5th return of the sweep, in
its order, from the first (the challenge evalkit's ``generate_groundtruth.py`` takes ``rays[::5]`` per
sweep)."""


def frame_rays(sample: Dict, device, horizons: Sequence[float], period_s: float, ray_stride: int,
               where: str) -> Tuple[Dict[str, torch.Tensor], Dict[str, int]]:
    """The rays a window is scored on (``future_rays`` of the sweeps nearest ``horizons``; of each sweep's
    rays, in the sweep's order, every ``ray_stride``-th from its first, so ``CHALLENGE_RAY_STRIDE`` gives
    the AV2 challenge's subset) and {horizon label: sweep id} (``select_horizons``)."""
    rays = future_rays(sample, device)
    chosen = select_horizons(rays, horizons, period_s, where)
    per_sweep = [torch.nonzero(rays["sweep"] == sweep)[:, 0][::ray_stride] for sweep in chosen.values()]
    keep = torch.sort(torch.cat(per_sweep)).values
    return {k: v[keep] for k, v in rays.items()}, chosen


class WindowStore:
    """Each window's scored frames, saved as the window finishes (``window_<index>_<key>.json``, written whole
    then renamed), so a long evaluation that stops (a device call's time limit) goes on from there; a later
    run with the same ``key`` reads them back instead of scoring again. ``key`` (JSON-able) must name
    everything a frame's metrics depend on: the data and split, the rays, horizons and protocols, each
    method's weights and the device type. A missing, unreadable or foreign file is scored again; ``reused``
    counts the windows read back."""

    def __init__(self, directory: os.PathLike, key):
        self.directory = Path(directory)
        self.key = json.dumps(key, sort_keys=True, default=str)
        self.tag = hashlib.sha256(self.key.encode()).hexdigest()[:24]
        self.reused = 0

    def _path(self, index: int) -> Path:
        return self.directory / f"window_{index}_{self.tag}.json"

    def load(self, index: int) -> Optional[Dict]:
        """Window ``index``'s saved frames, or None when missing, unreadable or of another key."""
        try:
            record = json.loads(self._path(index).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(record, dict) or record.get("key") != self.key:
            return None
        self.reused += 1
        return record["frames"]

    def save(self, index: int, frames: Dict) -> None:
        """Writes window ``index``'s frames under this key (whole, then renamed into place)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self._path(index)
        partial = path.with_suffix(".partial")
        partial.write_text(json.dumps({"key": self.key, "frames": frames}))
        os.replace(partial, path)


def score_window(methods: Dict[str, DepthMethod], sample: Dict, index: int, device, horizons: Sequence[float],
                 period_s: float, modes: Sequence[str], ray_stride: int = 1, roi=None, moving_fn=None,
                 ray_frame=None) -> Dict[str, Dict[str, List]]:
    """One window's frames, in scoring order: {mode: {row: [[horizon label, group, {metric: value} or None],
    ...]}} (groups: "all", then ``breakdown_groups``; None: no scored ray). Arguments as
    ``evaluate_forecasts``'s."""
    rays, chosen = frame_rays(sample, device, horizons, period_s, ray_stride, f"window {index}")
    scored = rays
    if ray_frame is not None:
        rays, transform = ray_frame(index, rays)
        rot, shift = transform[:3, :3].to(rays["origins"]), transform[:3, 3].to(rays["origins"])
        scored = {**rays, "origins": rays["origins"] @ rot.T + shift, "directions": rays["directions"] @ rot.T}
    moving = None
    if moving_fn is not None:
        behind = rays["origins"] + rays["directions"] * (rays["depth"] + MOVING_NUDGE_M)[:, None]
        moving = moving_fn(sample, behind, rays["times"]).to(device)
    groups = {"all": torch.ones_like(rays["depth"], dtype=torch.bool), **breakdown_groups(rays, roi, moving)}
    frames: Dict[str, Dict[str, List]] = {mode: {} for mode in modes}
    for name, method in methods.items():
        out = method(sample, rays)
        for row, depth in (out.items() if isinstance(out, dict) else [(name, out)]):
            if depth.shape != rays["depth"].shape or not torch.isfinite(depth).all():
                raise ValueError(f"method {row!r} returned depths of shape {tuple(depth.shape)} (finite?) "
                                 f"for {rays['depth'].shape[0]} rays of window {index}")
            depth = depth.to(rays["depth"].dtype)
            distances = {}  # {horizon: NFCD and CD}: the same clouds in both protocols, computed once
            for mode in modes:
                entries = frames[mode].setdefault(row, [])
                for label, sweep in chosen.items():
                    in_sweep = rays["sweep"] == sweep
                    for group, mask in groups.items():
                        whole = group == "all"
                        metrics = _frame(mode, scored, in_sweep & mask, depth, clouds=whole,
                                         distances=distances.get(label) if whole else None)
                        if whole and metrics is not None:
                            distances.setdefault(label, {k: metrics[k] for k in ("NFCD", "CD")})
                        entries.append([label, group, None if metrics is None
                                        else {k: float(v) for k, v in metrics.items()}])
    return frames


def evaluate_forecasts(methods: Dict[str, DepthMethod], dataset, indices: Sequence[int], device,
                       horizons: Sequence[float], period_s: float, modes: Sequence[str] = MODES,
                       ray_stride: int = 1, roi=None, moving_fn=None, ray_frame=None,
                       progress: bool = True, store: Optional[WindowStore] = None) -> Dict[str, Dict[str, Dict]]:
    """Scores each method on windows ``indices`` of ``dataset`` at each horizon (s) in each protocol.

    Per window and horizon, the future sweep nearest the horizon (``select_horizons``, within ``period_s``
    / 2, the dataset's sweep period) is a frame; a frame with no scored ray is counted as empty, never
    dropped. ``ray_stride`` keeps every n-th ray (1: all). A method predicts each window's selected sweeps
    once; the same depths are scored in every protocol of ``modes`` (``evalkit``, ``4d-occ``: see
    ``pointcloud_metrics``), on all rays and on each ``breakdown_groups`` group (``roi`` the model's BEV
    region; ``moving_fn(sample, points [R, 3], times [R]) -> bool [R]`` when the data knows motion).
    ``ray_frame(index, rays) -> (rays, transform [4, 4])`` replaces the rays methods predict on and gives
    the frame they are scored in (``av2_challenge.ChallengeFrame``: the challenge's frame on AV2).
    ``store`` (a ``WindowStore``) keeps each finished window's frames and gives back those of an earlier run.
    Returns {mode: {method: MetricAccumulator.summary() + {"breakdown": {group: summary}, "per_window":
    [{metric: mean over the window's scored frames} or None, one per index]}}}.
    """
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise ValueError(f"argument 'modes' must name one or more of {MODES}, got {list(modes)}")
    if ray_stride < 1:
        raise ValueError(f"argument 'ray_stride' must be >= 1, got {ray_stride}")
    if not horizons:
        raise ValueError("argument 'horizons' must name at least one horizon (s)")
    acc: Dict[str, Dict[str, Dict[str, MetricAccumulator]]] = {mode: {} for mode in modes}
    per_window: Dict[str, Dict[str, List]] = {mode: {} for mode in modes}
    for index in tqdm(indices, desc="eval windows", unit="window", disable=not progress):
        frames = store.load(index) if store is not None else None
        if frames is None:
            frames = score_window(methods, dataset[index], index, device, horizons, period_s, modes, ray_stride,
                                  roi, moving_fn, ray_frame)
            if store is not None:
                store.save(index, frames)
        for mode in modes:
            for row, entries in frames[mode].items():
                row_acc, window = acc[mode].setdefault(row, {}), MetricAccumulator()
                for label, group, metrics in entries:
                    whole = group == "all"
                    row_acc.setdefault(group, MetricAccumulator(METRICS if whole else BREAKDOWN_METRICS)
                                       ).add(label, metrics)
                    if whole:
                        window.add(label, metrics)
                mean = window.summary()["average"]
                per_window[mode].setdefault(row, []).append(
                    {k: mean[k] for k in METRICS} if mean["frames"] else None)
    return {mode: {row: {**groups["all"].summary(),
                         "breakdown": {g: a.summary() for g, a in groups.items() if g != "all"},
                         "per_window": per_window[mode][row]}
                   for row, groups in rows.items()} for mode, rows in acc.items()}


def paired_bootstrap(results: Dict[str, Dict[str, Dict]], reference: str = "UnO", samples: int = 2000,
                     seed: int = 0, level: float = 0.95) -> Dict[str, Dict]:
    """Paired bootstrap over windows of each method's difference to ``reference``.

    Per protocol and method, over the windows both scored: the mean over windows of (method - reference)
    of each metric's per-window mean, and its ``level`` percentile interval from ``samples`` resamplings of
    the windows with replacement (the same resampling for every method). Returns {mode: {"windows": n,
    "methods": {method: {metric: {"diff", "lo", "hi"}}}}} (positive: the method's error is larger)."""
    rng = np.random.default_rng(seed)
    out = {}
    for mode, rows in results.items():
        if reference not in rows:
            continue
        ref = rows[reference]["per_window"]
        n = len(ref)
        draws = rng.integers(0, n, size=(samples, n)) if n else np.zeros((samples, 0), np.int64)
        methods = {}
        for row, summary in rows.items():
            if row == reference:
                continue
            both = [w for w in range(n) if ref[w] is not None and summary["per_window"][w] is not None]
            if not both:
                continue
            methods[row] = {}
            for k in METRICS:
                diff = np.array([summary["per_window"][w][k] - ref[w][k] if w in both else np.nan
                                 for w in range(n)])
                boot = np.nanmean(diff[draws], axis=1)
                lo, hi = np.nanpercentile(boot, [50 * (1 - level), 50 * (1 + level)])
                methods[row][k] = {"diff": float(np.nanmean(diff)), "lo": float(lo), "hi": float(hi)}
        out[mode] = {"windows": n, "reference": reference, "level": level, "methods": methods}
    return out


def _rows(summaries: Dict[str, Dict]) -> List[str]:
    return [r for r in ROWS if r in summaries] + [r for r in summaries if r not in ROWS]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> List[str]:
    return (["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1)]
            + ["| " + " | ".join(row) + " |" for row in rows] + [""])


def _cell(value, scale: float, best=None) -> str:
    if value is None:
        return "n/a"
    text = f"{value * scale:.3f}"
    return f"**{text}**" if best is not None and value == best else text


def _frames(average: Dict) -> str:
    return f"{average['frames']}" + (f" (+{average['empty']} empty)" if average.get("empty") else "")


def markdown_tables(results: Dict[str, Dict[str, Dict]], split: str) -> str:
    """Markdown: per protocol, the paper-shaped table (a row per method, columns NFCD, CD, AbsRel, L1 averaged
    over all frames, the lowest of each column in bold, frames scored and empty), each metric per horizon,
    then the breakdown tables (AbsRel, L1 per group)."""
    lines = [f"Split evaluated: {split}.", ""]
    for mode in [m for m in TABLES if m in results]:  # Table 1 first
        summaries = results[mode]
        rows = _rows(summaries)
        scored = [r for r in rows if r != "Oracle occupancy"]  # the floor is not a contender
        best = {k: min((summaries[r]["average"][k] for r in scored if summaries[r]["average"][k] is not None),
                       default=None) for k in METRICS}
        cells = [[LABELS.get(r, r)] + [_cell(summaries[r]["average"][k], scale, best[k] if r in scored else None)
                                       for k, _, scale in COLUMNS] + [_frames(summaries[r]["average"])]
                 for r in rows]
        lines += [f"### {TABLES[mode]}", ""] + _table(["method", *(c[1] for c in COLUMNS), "frames"], cells)
        horizons = sorted(summaries[rows[0]]["per_horizon"], key=lambda h: float(h.rstrip("s")))
        for k, title, scale in COLUMNS:
            cells = [[LABELS.get(r, r)] + [_cell(summaries[r]["per_horizon"][h][k], scale) for h in horizons]
                     for r in rows]
            lines += [f"#### {mode}, {title} per horizon", ""] + _table(["method", *horizons], cells)
        groups = list(summaries[rows[0]].get("breakdown", {}))
        for k, title, scale in [c for c in COLUMNS if c[0] in BREAKDOWN_METRICS] if groups else []:
            cells = [[LABELS.get(r, r)] + [_cell(summaries[r]["breakdown"][g]["average"][k], scale) for g in groups]
                     for r in rows]
            frames = [["frames"] + [_frames(summaries[rows[0]]["breakdown"][g]["average"]) for g in groups]]
            lines += [f"#### {mode}, {title} by range, motion and region (breakdown)", ""] \
                + _table(["method", *groups], cells + frames)
    return "\n".join(lines)


def bootstrap_tables(bootstrap: Dict[str, Dict]) -> str:
    """Markdown: per protocol, each method's difference to UnO with its paired bootstrap interval."""
    lines = []
    for mode, b in bootstrap.items():
        rows = _rows(b["methods"])
        cells = [[LABELS.get(r, r)] + [f"{m['diff'] * s:+.3f} [{m['lo'] * s:+.3f}, {m['hi'] * s:+.3f}]"
                                       for k, _, s in COLUMNS for m in [b["methods"][r][k]]] for r in rows]
        lines += [f"#### {mode}: difference to {LABELS.get(b['reference'], b['reference'])}, paired "
                  f"{b['level']:.0%} bootstrap interval over {b['windows']} windows (positive: larger error "
                  f"than UnO)", ""] + _table(["method", *(c[1] for c in COLUMNS)], cells)
    return "\n".join(lines)


def write_results(out_dir, results: Dict[str, Dict[str, Dict]], split: str, bootstrap: Optional[Dict] = None,
                  extra: Dict = None) -> str:
    """Writes ``results.md`` and ``results.json`` ({"split", "protocols": {mode: {"table", "methods": {method:
    averages, per-horizon, breakdown and per-window numbers, AbsRel as a fraction}}}, "bootstrap", **extra})
    into ``out_dir``; returns the Markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown_tables(results, split) + ("\n" + bootstrap_tables(bootstrap) if bootstrap else "")
    (out / "results.md").write_text(md)
    protocols = {mode: {"table": TABLES[mode], "methods": summaries} for mode, summaries in results.items()}
    (out / "results.json").write_text(json.dumps({"split": split, "protocols": protocols,
                                                  "bootstrap": bootstrap or {}, **(extra or {})}, indent=2))
    return md
