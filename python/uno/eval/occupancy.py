"""Held-out 4D occupancy score against the synthetic world's exact oracle (the demo's score).

For each held-out window, query points are drawn at t = 0, 1, 2, 3 s after the newest history sweep:
``all`` uniformly over the model's ROI in x, y and a height band in z; ``moving`` uniformly over the
places a moving agent occupies at one of those times (so a point is positive where the agent is
at time t and negative where it was or will be). The oracle labels every point. Two predictors are
scored by average precision: the trained model, and **persistence**, "the world stays as the last sweep
shows it": a point is occupied iff its voxel holds a point of the current sweep.
"""

from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

import numpy as np
import torch


@dataclass
class OccupancyEvalConfig:
    times: Tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)  # seconds after the newest history sweep
    queries_per_time: int = 20_000  # ``all`` queries per window and time
    moving_candidates: int = 200_000  # uniform draws per window, kept where an agent moves through
    z_band: Tuple[float, float] = (0.2, 2.0)  # metres, ego frame (ground at z = 0): road users' height
    voxel: float = 0.4  # persistence voxel side, metres
    current_sweep_after: float = -0.05  # points with t > this (s) belong to the newest sweep (t = 0)
    chunk: int = 65_536  # queries per decoder call


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve, sum over thresholds of (R_k - R_{k-1}) P_k.

    Tied scores form one threshold (so a 0/1 predictor gets P and R at its single operating point).
    NaN when there is no positive.
    """
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels, dtype=bool)
    if scores.shape != labels.shape or scores.ndim != 1:
        raise ValueError(f"average_precision: arguments 'scores' {scores.shape} and 'labels' "
                         f"{labels.shape} must be 1-D of one length")
    if not labels.any():
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    last_of_each_score = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]
    tp = np.cumsum(y)[last_of_each_score]
    fp = np.cumsum(~y)[last_of_each_score]
    precision, recall = tp / (tp + fp), tp / tp[-1]
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def draw_queries(dataset, index: int, roi, cfg: OccupancyEvalConfig, gen: torch.Generator) -> Dict:
    """Query points of one window with oracle labels.

    Returns ``{"queries" [N, 4], "occupied" [N] bool, "subset": {"all", "moving": [N] bool}}``;
    ``roi`` is ((x_lo, x_hi), (y_lo, y_hi)) in metres.
    """
    def uniform_xyz(n):
        lo = torch.tensor([roi[0][0], roi[1][0], cfg.z_band[0]])
        hi = torch.tensor([roi[0][1], roi[1][1], cfg.z_band[1]])
        return lo + (hi - lo) * torch.rand(n, 3, generator=gen)

    def at_times(xyz):
        return torch.cat([torch.cat([xyz, torch.full((len(xyz), 1), t)], 1) for t in cfg.times])

    everywhere = at_times(uniform_xyz(cfg.queries_per_time))
    candidates = uniform_xyz(cfg.moving_candidates)
    moves_through = torch.zeros(len(candidates), dtype=torch.bool)
    for t in cfg.times:
        at_t = torch.cat([candidates, torch.full((len(candidates), 1), t)], 1)
        moves_through |= torch.as_tensor(dataset.moving_mask(index, at_t), dtype=torch.bool)
    moving = at_times(candidates[moves_through])
    queries = torch.cat([everywhere, moving])
    subset = torch.zeros(len(queries), dtype=torch.bool)
    subset[len(everywhere):] = True
    return {"queries": queries,
            "occupied": torch.as_tensor(dataset.occupancy(index, queries), dtype=torch.bool),
            "subset": {"all": ~subset, "moving": subset}}


def persistence_scores(points: torch.Tensor, queries: torch.Tensor, cfg: OccupancyEvalConfig) -> torch.Tensor:
    """1.0 where the query's voxel holds a point of the newest sweep, else 0.0 (any query time).

    points [P, 4] history (x, y, z, t); queries [N, 4] -> [N] float32.
    """
    current = points[points[:, 3] > cfg.current_sweep_after, :3]
    return torch.isin(_voxel_keys(queries[:, :3], cfg.voxel), _voxel_keys(current, cfg.voxel)).float()


def _voxel_keys(xyz: torch.Tensor, voxel: float) -> torch.Tensor:
    """One int64 per voxel index (i, j, k), |i|, |j|, |k| < 2^20 (400 km at 0.4 m)."""
    ijk = torch.floor(xyz.double() / voxel).long() + 2**20
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def model_predictor(model, points: torch.Tensor, device: torch.device, chunk: int = 65_536):
    """Encodes one window's history points [P, 4] once; returns ``predict(queries [N, 4]) -> [N]``,
    the model's occupancy probabilities (float32, CPU), decoded ``chunk`` queries at a time."""
    with torch.no_grad():
        points = points.to(device)
        z = model.encode(points, torch.zeros(len(points), dtype=torch.int64, device=device), 1)

    @torch.no_grad()
    def predict(queries: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.sigmoid(model.decode(z, q.to(device)[None]))[0].float().cpu()
                          for q in queries.split(chunk)])

    return predict


def evaluate(model, dataset, indices: Sequence[int], roi, cfg: OccupancyEvalConfig = OccupancyEvalConfig(),
             device: torch.device = torch.device("cpu"), seed: int = 0) -> Dict:
    """AP of the model and of persistence on the windows ``indices`` of a dataset with an oracle.

    Returns ``{method: {subset: {"ap": pooled over times, "ap_at": {t: ap}, "queries": n,
    "occupied": fraction}}}`` for methods ``model`` and ``persistence``, subsets ``all`` and ``moving``.
    """
    gen = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    pooled = {"model": [], "persistence": [], "occupied": [], "t": [], "all": [], "moving": []}
    for index in indices:
        drawn = draw_queries(dataset, index, roi, cfg, gen)
        points = torch.as_tensor(dataset[index]["points"])
        pooled["model"].append(model_predictor(model, points, device, cfg.chunk)(drawn["queries"]))
        pooled["persistence"].append(persistence_scores(points, drawn["queries"], cfg))
        pooled["occupied"].append(drawn["occupied"])
        pooled["t"].append(drawn["queries"][:, 3])
        for name in ("all", "moving"):
            pooled[name].append(drawn["subset"][name])
    model.train(was_training)
    cat = {k: torch.cat(v).numpy() for k, v in pooled.items()}
    results = {}
    for method in ("model", "persistence"):
        results[method] = {}
        for name in ("all", "moving"):
            keep = cat[name]
            scores, labels, times = cat[method][keep], cat["occupied"][keep], cat["t"][keep]
            results[method][name] = {
                "ap": average_precision(scores, labels),
                "ap_at": {t: average_precision(scores[times == t], labels[times == t]) for t in cfg.times},
                "queries": int(keep.sum()),
                "occupied": float(labels.mean()) if len(labels) else float("nan"),
            }
    return results


def format_results(results: Dict) -> str:
    """A plain-text table: one row per method and subset, AP pooled and at each time."""
    times = list(next(iter(results.values()))["all"]["ap_at"])
    head = f"{'method':12s} {'queries':9s} {'n':>8s} {'occ.':>6s} {'AP':>6s} " + \
        " ".join(f"{'t=' + format(t, 'g') + 's':>7s}" for t in times)
    rows = [head, "-" * len(head)]
    for name in ("all", "moving"):
        for method, per_subset in results.items():
            r = per_subset[name]
            rows.append(f"{method:12s} {name:9s} {r['queries']:8d} {r['occupied']:6.3f} {r['ap']:6.3f} "
                        + " ".join(f"{r['ap_at'][t]:7.3f}" for t in times))
    return "\n".join(rows)
