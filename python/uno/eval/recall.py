"""Geometric 4D occupancy forecasting: recall inside labelled boxes at precision 0.7, per class
(paper §4.3, Fig. 4 and the Recall@0.7 column of the delta ablation).

Protocol (``RecallConfig``):

- Times: {0.6, 1.2, ..., 3.0} s after the newest history sweep t'.
- Points: the centres of a 0.2 m grid over 80 m x 80 m centred on the ego, z in [0, 3] m
  (``visibility.EvalGrid``), at each time.
- Visibility: the sweep(s) of that time ray traced from each return's own origin
  (``uno_ext.grid_raycast_visibility``): a point's cell is free, occupied or unknown.
- Labels: a point inside any labelled box at that time is a positive of the box's class (boxes label
  their interior, seen or not); a visible point (free or occupied cell) outside every box is a
  negative; the rest (unknown cells outside boxes) is not evaluated. A time without boxes
  contributes negatives only.
- Scores: each model's occupancy probability at (x, y, z, t).
- Threshold: over all evaluated points of all windows and times, "occupied" means score >= tau. The
  threshold is the lowest tau (the highest recall) at which precision >= 0.7, found exactly by
  sorting the scores once and computing precision at every distinct score (a tie is in or out
  together). Precision is not monotone in tau, so this is the operating point with the largest
  recall among all that reach 0.7. If none does, ``reached`` is False, ``threshold`` None and every
  recall 0 (no operating point has that precision); the best precision any threshold gives is
  reported beside it.
- Recall per class: the fraction of the class's positive points with score >= tau (classes with no
  positive point: NaN, shown as "-").
- Intervals: a paired bootstrap over windows (``bootstrap_recall``): the same resampled windows for every
  method, the threshold found again in each resample, 95% percentile intervals of each method's recall
  and of its difference to the first method's. Resamples search the threshold on per-window score
  histograms (``SCORE_BINS``: 0.01 wide in logit, so thresholds up to 1 - 1e-7 stay apart) instead of
  the exact scores; the point estimates above are exact.
"""

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from uno.eval.bootstrap import percentile_interval, window_resamples
from uno.eval.visibility import EvalGrid, available_bytes, check_memory, sweep_rays, visibility_codes
from uno_ext.raycast import UNKNOWN

NEGATIVE, NOT_EVALUATED = -1, -2  # point labels besides the class ids (>= 0) of positives
LOGIT_EDGES = np.linspace(-16.0, 16.0, 3201)
SCORE_BINS = np.r_[0.0, 1.0 / (1.0 + np.exp(-LOGIT_EDGES)), 1.0]
"""Histogram edges of the bootstrap's scores in [0, 1]: 0.01 logit wide over logits [-16, 16]; bin k holds
scores in [SCORE_BINS[k], SCORE_BINS[k + 1]), the last bin also 1.0."""


@dataclass
class RecallConfig:
    """Settings of the Recall@precision protocol (module docstring): times (s after t'), grid, precision."""

    times: Tuple[float, ...] = (0.6, 1.2, 1.8, 2.4, 3.0)  # seconds after t'
    grid: EvalGrid = field(default_factory=EvalGrid)
    precision: float = 0.7
    sweep_tolerance: float = 0.05  # s: a sweep starting this close to an evaluation time is its sweep
    box_tolerance: float = 0.05  # s: boxes annotated this close to an evaluation time label it
    chunk: int = 262_144  # queries per model call


# --------------------------------------------------------------------------- labels


def box_cells(grid: EvalGrid, boxes: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Cells whose centres lie inside boxes [M, 8] (x, y, z, length, width, height, yaw, class_id;
    metres, radians): (flat [K] int64 sorted, class [K] int64), on the boxes' device; a cell in
    several boxes takes the first box's class. Each box tests the cells of its axis-aligned
    bounding box, all boxes at once (padded to the largest)."""
    device = boxes.device
    n = torch.tensor(grid.shape, device=device)
    if len(boxes) == 0:
        return torch.zeros(0, dtype=torch.int64, device=device), torch.zeros(0, dtype=torch.int64, device=device)
    boxes = boxes.double()
    centre, size, yaw = boxes[:, :3], boxes[:, 3:6], boxes[:, 6]
    c, s = torch.cos(yaw), torch.sin(yaw)
    reach = torch.stack([(c.abs() * size[:, 0] + s.abs() * size[:, 1]) / 2,
                         (s.abs() * size[:, 0] + c.abs() * size[:, 1]) / 2, size[:, 2] / 2], 1)
    lower = torch.tensor(grid.lower, dtype=torch.float64, device=device)
    lo = torch.floor((centre - reach - lower) / grid.voxel).long().clamp(min=0)
    hi = torch.minimum(torch.floor((centre + reach - lower) / grid.voxel).long(), n - 1)
    span = (hi - lo + 1).clamp(min=0)  # [M, 3] cells per axis of each box's bounding box
    count = span.prod(1)
    k = torch.arange(int(count.max()), device=device)
    valid = k < count[:, None]  # [M, K]
    ix = lo[:, 0, None] + k % span[:, 0, None].clamp(min=1)
    iy = lo[:, 1, None] + (k // span[:, 0, None].clamp(min=1)) % span[:, 1, None].clamp(min=1)
    iz = lo[:, 2, None] + k // (span[:, 0, None] * span[:, 1, None]).clamp(min=1)
    flat = ((iz * n[1] + iy) * n[0] + ix).clamp(0, grid.cells - 1)
    d = grid.centres(flat.reshape(-1)).double().view(*flat.shape, 3) - centre[:, None]
    along = c[:, None] * d[..., 0] + s[:, None] * d[..., 1]
    across = -s[:, None] * d[..., 0] + c[:, None] * d[..., 1]
    inside = valid & (along.abs() <= size[:, 0, None] / 2) & (across.abs() <= size[:, 1, None] / 2) & \
        (d[..., 2].abs() <= size[:, 2, None] / 2)
    box = torch.arange(len(boxes), device=device)[:, None].expand_as(flat)
    flat, box = flat[inside], box[inside]
    # Keep each cell's first box: order by (cell, box), then the first of each run of a cell.
    order = torch.argsort(flat * len(boxes) + box)
    flat, box = flat[order], box[order]
    first = torch.ones_like(flat, dtype=torch.bool)
    first[1:] = flat[1:] != flat[:-1]
    return flat[first], boxes[box[first], 7].long()


def point_labels(codes: torch.Tensor, boxes: torch.Tensor, grid: EvalGrid) -> torch.Tensor:
    """[cells] int64 label of every cell centre: the class of its box, NEGATIVE where visible and in
    no box, NOT_EVALUATED elsewhere. codes [nz, ny, nx] uint8; boxes [M, 8] (see ``box_cells``)."""
    labels = torch.full((grid.cells,), NOT_EVALUATED, dtype=torch.int64, device=codes.device)
    labels[codes.reshape(-1) != UNKNOWN] = NEGATIVE
    flat, cls = box_cells(grid, boxes)
    labels[flat] = cls
    return labels


def window_points(sample: Dict, cfg: RecallConfig, device: torch.device, where: str
                  ) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """Per evaluation time: (queries [N, 4] float32 (x, y, z, t), labels [N] int64) of one window,
    on ``device``.

    Raises ValueError naming ``where`` when the window has no box annotations at all or no sweep
    at an evaluation time.
    """
    if "boxes" not in sample:
        raise ValueError(f"{where}: the log has no box annotations; the geometric occupancy eval "
                         f"labels its positives with boxes")
    boxes = sample["boxes"].to(device)
    out = []
    for t in cfg.times:
        origins, points = sweep_rays(sample, t, cfg.sweep_tolerance, where)
        codes = visibility_codes(origins, points, cfg.grid, device)
        at_t = boxes[(boxes[:, 7] - t).abs() <= cfg.box_tolerance]
        labels = point_labels(codes, torch.cat([at_t[:, :7], at_t[:, 8:9]], 1), cfg.grid)
        flat = torch.nonzero(labels != NOT_EVALUATED).flatten()
        xyz = cfg.grid.centres(flat)
        queries = torch.cat([xyz, torch.full((len(flat), 1), float(t), device=device)], 1)
        out.append((queries, labels[flat]))
    return out


# --------------------------------------------------------------------------- the metric


@dataclass
class OperatingPoint:
    """The threshold found by ``threshold_at_precision`` and the precision and recall there."""

    threshold: Optional[float]  # None when no threshold reaches the precision
    precision: float  # at the threshold (the best precision of any threshold when not reached)
    recall: float  # of all positives at the threshold (0 when not reached)
    reached: bool


def threshold_at_precision(scores: np.ndarray, positive: np.ndarray, precision: float) -> OperatingPoint:
    """The lowest threshold tau with precision(score >= tau) >= ``precision`` (module docstring)."""
    scores, positive = np.asarray(scores, np.float64), np.asarray(positive, bool)
    if scores.ndim != 1 or scores.shape != positive.shape:
        raise ValueError(f"threshold_at_precision: arguments 'scores' {scores.shape} and 'positive' "
                         f"{positive.shape} must be 1-D of one length")
    if not positive.any():
        raise ValueError("threshold_at_precision: argument 'positive' has no positive point")
    if np.isnan(scores).any():
        raise ValueError("threshold_at_precision: argument 'scores' has NaN entries")
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], positive[order]
    last_of_each_score = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]
    tp = np.cumsum(y)[last_of_each_score]
    predicted = last_of_each_score + 1
    prec = tp / predicted
    ok = np.flatnonzero(prec >= precision)
    if len(ok) == 0:
        return OperatingPoint(None, float(prec.max()), 0.0, False)
    k = ok[-1]
    return OperatingPoint(float(s[last_of_each_score[k]]), float(prec[k]), float(tp[k] / tp[-1]), True)


def recall_per_class(scores: np.ndarray, labels: np.ndarray, num_classes: int,
                     point: OperatingPoint) -> Dict[int, Dict]:
    """{class: {"recall", "positives"}} at ``point``'s threshold (recall NaN without positives)."""
    out = {}
    for c in range(num_classes):
        mine = labels == c
        n = int(mine.sum())
        if n == 0:
            recall = float("nan")
        elif not point.reached:
            recall = 0.0
        else:
            recall = float((scores[mine] >= point.threshold).mean())
        out[c] = {"recall": recall, "positives": n}
    return out


def score_histograms(scores, labels, num_classes: int) -> np.ndarray:
    """int64 [num_classes + 1, len(SCORE_BINS) - 1]: row 0 counts the negatives' scores per bin, row c + 1
    the positives of class c (labels as ``point_labels``; not-evaluated points are left out). Scores and
    labels [N] are numpy arrays or tensors on any device (binned there, in float64)."""
    scores = torch.as_tensor(scores).double().flatten()
    labels = torch.as_tensor(labels, device=scores.device).flatten()
    edges = torch.as_tensor(SCORE_BINS, device=scores.device)
    bins = (torch.bucketize(scores, edges, right=True) - 1).clamp(0, len(SCORE_BINS) - 2)
    keep = labels >= NEGATIVE
    rows = torch.where(labels >= 0, labels + 1, torch.zeros_like(labels))
    flat = rows[keep] * (len(SCORE_BINS) - 1) + bins[keep]
    counts = torch.bincount(flat, minlength=(num_classes + 1) * (len(SCORE_BINS) - 1))
    return counts.cpu().numpy().reshape(num_classes + 1, -1)


def binned_operating_point(hist: np.ndarray, precision: float) -> Tuple[float, np.ndarray]:
    """(recall over all positives, recall per class [C] (NaN without positives)) at the lowest bin edge
    whose precision reaches ``precision``, from ``score_histograms`` rows summed over windows; 0 where no
    edge reaches it."""
    tail = np.cumsum(hist[:, ::-1], axis=1)  # points with score >= each bin's lower edge, highest first
    tp, total = tail[1:].sum(0), tail[:, -1]
    predicted = tp + tail[0]
    ok = np.flatnonzero((predicted > 0) & (tp >= precision * np.maximum(predicted, 1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        if len(ok) == 0 or tp[-1] == 0:
            return 0.0, np.where(total[1:] > 0, 0.0, np.nan)
        k = ok[-1]
        return float(tp[k] / tp[-1]), np.where(total[1:] > 0, tail[1:, k] / total[1:], np.nan)


def bootstrap_recall(histograms: Dict[str, np.ndarray], class_names: Sequence[str], precision: float,
                     samples: int = 1000, seed: int = 0) -> Dict:
    """Paired bootstrap over windows of recall at ``precision``: ``histograms`` {method: int [W, C + 1, bins]}
    (``score_histograms`` per window). Returns {"samples", "windows", "reference", "methods": {name:
    {"recall": [lo, hi], "difference": [lo, hi] (to the reference, the first method), "classes": {class:
    [lo, hi]}}}}, 95% percentile intervals."""
    names = list(histograms)
    windows = next(iter(histograms.values())).shape[0]
    recall = {n: np.empty(samples) for n in names}
    per_class = {n: np.empty((samples, len(class_names))) for n in names}
    for b, counts in enumerate(window_resamples(windows, samples, seed)):
        for n in names:
            recall[n][b], per_class[n][b] = binned_operating_point(
                np.tensordot(counts, histograms[n], axes=1), precision)
    return {"samples": samples, "windows": windows, "reference": names[0], "methods": {
        n: {"recall": percentile_interval(recall[n]),
            "difference": percentile_interval(recall[n] - recall[names[0]]),
            "classes": {c: percentile_interval(per_class[n][:, i]) for i, c in enumerate(class_names)}}
        for n in names}}


# --------------------------------------------------------------------------- evaluation

Predictor = Callable[[torch.Tensor], torch.Tensor]  # queries [N, 4] -> probabilities [N]
PredictorFactory = Callable[[Dict], Predictor]  # a window dict -> its predictor


def evaluate_recall(predictors: Dict[str, PredictorFactory], dataset, indices: Sequence[int],
                    class_names: Sequence[str], cfg: RecallConfig = RecallConfig(),
                    device: torch.device = torch.device("cpu"), progress: bool = False,
                    bootstrap: int = 1000, seed: int = 0) -> Dict:
    """Recall at precision ``cfg.precision`` per class of each model on windows ``indices``.

    ``predictors`` maps a method name to a factory that, given a window dict, returns the model's
    occupancy probabilities at queries [N, 4] (e.g. ``occupancy.model_predictor`` bound to a model).
    Returns ``{"config", "windows", "points": {"positives", "negatives"}, "methods": {name:
    {"threshold", "precision", "recall", "reached", "classes": {class name: {"recall",
    "positives"}}}}, "bootstrap": bootstrap_recall(...)}`` (intervals with ``bootstrap`` resamples, seed
    ``seed``).
    """
    if not predictors:
        raise ValueError("evaluate_recall: argument 'predictors' is empty")
    if len(indices) == 0:
        raise ValueError("evaluate_recall: argument 'indices' names no window")
    bytes_per_point = 16 + 8 + 4 * len(predictors)  # query, label, one score per method
    check_memory(cfg.grid, cfg.times, bytes_per_point, device, available_bytes(device))
    scores = {name: [] for name in predictors}
    labels, histograms = [], {name: [] for name in predictors}
    for index in tqdm(indices, desc="recall", unit="window", disable=not progress):
        sample = dataset[index]
        meta = sample.get("meta", {})
        where = f"window {index} (log {meta.get('log_id', '?')}, t' = {meta.get('timestamp_ns', '?')})"
        per_time = window_points(sample, cfg, device, where)
        queries = torch.cat([q for q, _ in per_time])
        window_labels = torch.cat([y for _, y in per_time])
        labels.append(window_labels.cpu().numpy())
        for name, factory in predictors.items():
            predict = factory(sample)
            window_scores = torch.cat([predict(q) for q in queries.split(cfg.chunk)]).float()
            histograms[name].append(score_histograms(window_scores, window_labels, len(class_names)))
            scores[name].append(window_scores.cpu().numpy())
    labels = np.concatenate(labels)
    positive = labels >= 0
    if not positive.any():
        raise ValueError(f"evaluate_recall: no point of the {len(indices)} evaluated windows lies in a "
                         f"labelled box at the evaluation times {cfg.times}: recall is undefined")
    results = {"config": _config_dict(cfg), "windows": list(indices),
               "points": {"positives": int(positive.sum()), "negatives": int((~positive).sum())},
               "methods": {}}
    for name, parts in scores.items():
        s = np.concatenate(parts)
        point = threshold_at_precision(s, positive, cfg.precision)
        per_class = recall_per_class(s, labels, len(class_names), point)
        results["methods"][name] = {**asdict(point), "classes": {
            class_names[c]: v for c, v in per_class.items() if v["positives"] > 0}}
    results["bootstrap"] = bootstrap_recall({n: np.stack(h) for n, h in histograms.items()}, class_names,
                                            cfg.precision, bootstrap, seed)
    return results


def _config_dict(cfg: RecallConfig) -> Dict:
    d = asdict(cfg)
    d["grid"]["shape"] = list(cfg.grid.shape)
    return d


# --------------------------------------------------------------------------- outputs


def format_table(results: Dict) -> str:
    """Markdown: one row per method (threshold, precision, overall recall, recall per class)."""
    methods = results["methods"]
    classes = sorted({c for m in methods.values() for c in m["classes"]},
                     key=lambda c: -next(iter(methods.values()))["classes"].get(c, {"positives": 0})["positives"])
    boot = results.get("bootstrap")
    span = (lambda iv: "-" if iv is None else "[{:.3f}, {:.3f}]".format(*(round(v, 3) + 0.0 for v in iv)))
    head = ["method", "threshold", "precision", "recall"] + (
        ["95% interval", f"difference to {boot['reference']} [95%]"] if boot else []) + classes
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in methods.items():
        if m["reached"]:
            cells = [name, f"{m['threshold']:.4f}", f"{m['precision']:.3f}", f"{m['recall']:.3f}"]
        else:
            cells = [name, f"not reached (best precision {m['precision']:.3f})", "-", "0"]
        if boot:
            mine = boot["methods"][name]
            cells += [span(mine["recall"]), "-" if name == boot["reference"] else span(mine["difference"])]
        for c in classes:
            r = m["classes"].get(c, {"recall": float("nan")})["recall"]
            cells.append("-" if math.isnan(r) else f"{r:.3f}")
        rows.append("| " + " | ".join(cells) + " |")
    first = next(iter(methods.values()))["classes"]
    counts = " | ".join(str(first[c]["positives"]) if c in first else "0" for c in classes)
    rows.append("| positive points | | | | " + ("| | " if boot else "") + counts + " |")
    return "\n".join(rows)


def plot_per_class(results: Dict, path: Path) -> None:
    """Fig. 4-shaped grouped bar chart: recall at the precision per class, one bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = results["methods"]
    first = next(iter(methods.values()))["classes"]
    classes = sorted(first, key=lambda c: -first[c]["positives"])
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(classes) + 2), 3.6))
    for k, (name, m) in enumerate(methods.items()):
        values = [m["classes"][c]["recall"] for c in classes]
        label = name if m["reached"] else f"{name} (precision {results['config']['precision']} not reached)"
        ax.bar(np.arange(len(classes)) + (k - (len(methods) - 1) / 2) * width, values, width, label=label)
    ax.set_xticks(np.arange(len(classes)))
    ax.set_xticklabels([f"{c}\n({first[c]['positives']} pts)" for c in classes], fontsize=8)
    top = max([v for m in methods.values() for v in (m["classes"][c]["recall"] for c in classes)
               if not math.isnan(v)] + [0.0])
    ax.set_ylim(0, min(1.0, max(0.05, 1.2 * top)))  # small recalls stay visible; the axis says the scale
    ax.set_ylabel(f"recall @ precision {results['config']['precision']}")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(out_dir, results: Dict, split: str) -> str:
    """recall.md (the table), recall.json and recall_per_class.png in ``out_dir``; returns the md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = results["config"]
    md = (f"# Geometric 4D occupancy: recall at precision {cfg['precision']} inside labelled boxes\n\n"
          f"Split: {split}. Times {cfg['times']} s; {cfg['grid']['voxel']} m grid over "
          f"{cfg['grid']['extent']} m x {cfg['grid']['extent']} m, z in {cfg['grid']['z_range']} m; "
          f"{results['points']['positives']} positive and {results['points']['negatives']} negative "
          f"points. Threshold: the lowest at which precision over all points >= {cfg['precision']}."
          + (f" Intervals: paired bootstrap over the {results['bootstrap']['windows']} windows "
             f"({results['bootstrap']['samples']} resamples, threshold found again in each on binned scores)."
             if "bootstrap" in results else "") + "\n\n"
          + format_table(results) + "\n")
    (out / "recall.md").write_text(md)
    (out / "recall.json").write_text(json.dumps({**results, "split": split}, indent=1))
    plot_per_class(results, out / "recall_per_class.png")
    return md
