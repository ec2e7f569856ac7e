"""Held-out 4D occupancy score against the synthetic world's exact oracle (the demo's score).

Protocol, in the spirit of the paper's geometric 4D occupancy evaluation (visible space only, exact
labels, every method scored on the same points):

- Times: t = 0, 1, 2, 3 s after the newest history sweep (0 s is the present, the rest forecasts).
- Queries: where the held-out window's LiDAR looks at each time: uniformly along rays of the held-out
  sweep emitted in [t, t + 0.1 s), drawn uniformly, each from the sensor to 0.2 m behind its return
  (the paper's 0.2 m visibility voxel), clipped to the model's ROI, at the ray's emission time. Space
  no sensor sees (behind surfaces, inside buildings) is left out: neither a model trained on rays nor
  the baseline can know it.
- Labels: the exact oracle occ(x, y, z, t) of the very solids the LiDAR saw (ground included).
- Subsets: ``all``, and ``moving``: the points inside a moving agent's box (speed > 0.5 m/s) at any
  of the evaluation times, so a point is positive where the agent is at its time and negative where
  it was or will be; that is where forecasting matters.
- Score: average precision, pooled over times and at each time.

Two predictors are scored: the trained model, and **persistence**, "the world stays as the last sweep
shows it": a point is occupied iff its 0.2 m voxel holds a point of the newest sweep.
"""

from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

import numpy as np
import torch

from uno.data.rays import clip_rays_to_roi


@dataclass
class OccupancyEvalConfig:
    """Settings of the held-out occupancy protocol (module docstring): times, queries, labels' margins."""

    times: Tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)  # seconds after the newest history sweep
    queries_per_time: int = 50_000  # per window and time
    sweep_duration: float = 0.1  # s: rays emitted in [t, t + this) belong to the sweep at t
    behind_return: float = 0.2  # m: queries reach this far past each return (its visible surface)
    voxel: float = 0.2  # persistence voxel side, metres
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


def draw_queries(dataset, index: int, sample: Dict, roi, cfg: OccupancyEvalConfig,
                 gen: torch.Generator) -> Dict:
    """Query points along window ``index``'s rays at each evaluation time, with oracle labels.

    ``sample`` is ``dataset[index]``; ``roi`` is ((x_lo, x_hi), (y_lo, y_hi)) in metres. Returns
    ``{"queries" [N, 4], "occupied" [N] bool, "subset": {"all", "moving": [N] bool}}``.
    """
    points, times = sample["rays_point"], sample["rays_time"]
    origins, clipped, _ = clip_rays_to_roi(sample["rays_origin"], points,
                                           torch.ones(len(points), dtype=torch.bool), roi)
    reaches = torch.where((clipped == points).all(1), cfg.behind_return, 0.0)  # stop at the ROI edge
    in_roi = (clipped - origins).norm(dim=1) > 0
    queries = []
    for t in cfg.times:
        rays = torch.nonzero((times >= t) & (times < t + cfg.sweep_duration) & in_roi).flatten()
        if len(rays) == 0:
            raise ValueError(f"window {index} has no rays in the ROI emitted in [{t}, "
                             f"{t + cfg.sweep_duration}) s")
        pick = rays[torch.randint(len(rays), (cfg.queries_per_time,), generator=gen)]
        direction = clipped[pick] - origins[pick]
        length = direction.norm(dim=1, keepdim=True).clamp(min=1e-6)
        along = torch.rand(len(pick), 1, generator=gen) * (length + reaches[pick, None])
        xyz = origins[pick] + direction / length * along
        queries.append(torch.cat([xyz, times[pick, None]], 1))
    queries = torch.cat(queries)
    moving = torch.zeros(len(queries), dtype=torch.bool)
    for t in cfg.times:
        at_t = torch.cat([queries[:, :3], torch.full((len(queries), 1), t)], 1)
        moving |= torch.as_tensor(dataset.moving_mask(index, at_t), dtype=torch.bool)
    return {"queries": queries,
            "occupied": torch.as_tensor(dataset.occupancy(index, queries), dtype=torch.bool),
            "subset": {"all": torch.ones(len(queries), dtype=torch.bool), "moving": moving}}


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

    Returns ``{method: {subset: {"ap": pooled over times, "ap_forecast": pooled over times > 0,
    "ap_at": {t: ap}, "queries": n, "occupied": fraction}}}`` for methods ``model`` and
    ``persistence``, subsets ``all`` and ``moving``. ``ap_forecast`` is the paper's choice (future
    times only): at t = 0 persistence replays the very sweep whose rays the queries lie on.
    """
    gen = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    pooled = {"model": [], "persistence": [], "occupied": [], "t": [], "all": [], "moving": []}
    for index in indices:
        sample = dataset[index]
        drawn = draw_queries(dataset, index, sample, roi, cfg, gen)
        points = torch.as_tensor(sample["points"])
        pooled["model"].append(model_predictor(model, points, device, cfg.chunk)(drawn["queries"]))
        pooled["persistence"].append(persistence_scores(points, drawn["queries"], cfg))
        pooled["occupied"].append(drawn["occupied"])
        pooled["t"].append(_time_bucket(drawn["queries"][:, 3], cfg))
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
                "ap_forecast": average_precision(scores[times > 0], labels[times > 0]),
                "ap_at": {t: average_precision(scores[times == t], labels[times == t]) for t in cfg.times},
                "queries": int(keep.sum()),
                "occupied": float(labels.mean()) if len(labels) else float("nan"),
            }
    return results


def _time_bucket(t: torch.Tensor, cfg: OccupancyEvalConfig) -> torch.Tensor:
    """The evaluation time each query's emission time belongs to."""
    times = torch.tensor(cfg.times, dtype=t.dtype)
    return times[(t[:, None] - times).abs().argmin(1)]


def format_results(results: Dict) -> str:
    """A plain-text table: one row per method and subset, AP pooled and at each time."""
    times = list(next(iter(results.values()))["all"]["ap_at"])
    head = f"{'method':12s} {'queries':9s} {'n':>8s} {'occ.':>6s} {'AP':>6s} {'AP t>0':>7s} " + \
        " ".join(f"{'t=' + format(t, 'g') + 's':>7s}" for t in times)
    rows = [head, "-" * len(head)]
    for name in ("all", "moving"):
        for method, per_subset in results.items():
            r = per_subset[name]
            rows.append(f"{method:12s} {name:9s} {r['queries']:8d} {r['occupied']:6.3f} {r['ap']:6.3f} "
                        f"{r['ap_forecast']:7.3f} " + " ".join(f"{r['ap_at'][t]:7.3f}" for t in times))
    return "\n".join(rows)
