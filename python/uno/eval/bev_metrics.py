"""BEV semantic occupancy metrics (the UnO appendix, "Metric"; after ImplicitO and Occupancy Flow Fields):
mAP and Soft-IoU pooled over every grid point of every evaluation example, per class and per time.

AP of one class: thresholds tau_k = k / 100, k = 0..100 (the float64 nearest k/100); a point is
predicted positive at tau_k when its score >= tau_k (compared in float64). At each threshold
P_k = TP / (TP + FP) (1 when nothing is predicted positive: the curve's recall-0 end) and
R_k = TP / (TP + FN); AP is the area under that precision-recall curve taken as steps,
sum_k (R_k - R_{k+1}) P_k with R_101 = 0, so a perfect 0/1 predictor scores 1 and a constant one the
positive rate. mAP is the mean AP over the classes that have positives.

Soft-IoU of one class: sum(p y) / sum(p + y - p y) over the points (p the predicted probability, y the
0/1 label).

Degenerate cases are documented values, never NaN: AP is None when the class has no positive point
(undefined: no recall); Soft-IoU is None when labels and predictions are all zero (0 / 0). Tables print
None as "n/a"; JSON writes null.

Scores are accumulated in histograms (101 bins per class and time), so any number of windows streams
through in constant memory and the result equals a direct threshold sweep over all points.

Intervals: ``summary()["per_window"]`` keeps each window's histograms and sums (pooled over times), and
``paired_bootstrap`` resamples windows (the same resamples for every model scored on those windows) into
95% percentile intervals of each model's mAP and Soft-IoU and of their differences to a reference model.
"""

from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from uno.eval.bootstrap import percentile_interval, window_resamples

THRESHOLDS = torch.arange(101, dtype=torch.float64) / 100


def average_precision(pos_hist: torch.Tensor, neg_hist: torch.Tensor) -> Optional[float]:
    """AP from histograms [101] of positive and negative scores (bin k: tau_k <= score < tau_{k+1},
    the last bin score >= 1; see :func:`histograms`); None without positives."""
    tp = pos_hist.double().flip(0).cumsum(0).flip(0)                       # points with score >= tau_k
    fp = neg_hist.double().flip(0).cumsum(0).flip(0)
    if tp[0] == 0:
        return None
    predicted = tp + fp
    precision = torch.where(predicted > 0, tp / predicted.clamp(min=1), torch.ones_like(tp))
    recall = tp / tp[0]
    drop = recall - torch.cat([recall[1:], recall.new_zeros(1)])
    return float((drop * precision).sum())


def soft_iou(sums: torch.Tensor) -> Optional[float]:
    """Soft-IoU from (sum p y, sum p, sum y); None when sum p = sum y = 0."""
    py, p, y = (float(v) for v in sums)
    union = p + y - py
    return None if union <= 0 else py / union


def histograms(scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """[2, 101] int64 counts of positive (row 0) and negative (row 1) scores per threshold bin.

    scores [N] in [0, 1] (any float dtype), labels [N] bool."""
    s = scores.detach().double().flatten().contiguous()
    if s.numel() and (s.min() < 0 or s.max() > 1 or not torch.isfinite(s).all()):
        raise ValueError("argument 'scores' must be probabilities in [0, 1]")
    bins = torch.searchsorted(THRESHOLDS.to(s.device), s, right=True) - 1
    y = labels.flatten().bool()
    out = torch.zeros(2, 101, dtype=torch.int64, device=s.device)
    out[0].index_add_(0, bins[y], torch.ones_like(bins[y]))
    out[1].index_add_(0, bins[~y], torch.ones_like(bins[~y]))
    return out.cpu()


class BevMetrics:
    """Accumulates scores and labels per class and evaluation time; :meth:`summary` gives the metrics."""

    def __init__(self, classes: Sequence[str], times: Sequence[float]):
        self.classes, self.times = list(classes), [float(t) for t in times]
        self.hist = torch.zeros(len(self.classes), len(self.times), 2, 101, dtype=torch.int64)
        self.sums = torch.zeros(len(self.classes), len(self.times), 3, dtype=torch.float64)
        self.window_hist, self.window_sums = [], []  # per window: [C, 2, 101] and [C, 3], over its times

    def add(self, scores: torch.Tensor, labels: torch.Tensor) -> None:
        """scores [T, N, C] probabilities and labels [T, N, C] bool of one window at the T times."""
        if scores.shape != labels.shape or scores.dim() != 3 or scores.shape[0] != len(self.times) \
                or scores.shape[2] != len(self.classes):
            raise ValueError(f"BevMetrics.add: arguments 'scores' {tuple(scores.shape)} and 'labels' "
                             f"{tuple(labels.shape)} must both be [times {len(self.times)}, N, classes "
                             f"{len(self.classes)}]")
        p, y = scores.detach().double(), labels.bool()
        hist = torch.stack([torch.stack([histograms(p[t, :, c], y[t, :, c]) for t in range(len(self.times))])
                            for c in range(len(self.classes))])                        # [C, T, 2, 101]
        yf = y.double()
        sums = torch.stack([(p * yf).sum(1), p.sum(1), yf.sum(1)], -1).permute(1, 0, 2).cpu()  # [C, T, 3]
        self.hist += hist
        self.sums += sums
        self.window_hist.append(hist.sum(1))
        self.window_sums.append(sums.sum(1))

    def summary(self) -> Dict:
        """``{"mAP", "soft_iou", "per_class": {c: {"ap", "soft_iou", "positives", "points", "per_time":
        {t: {"ap", "soft_iou", "positives"}}}}, "per_time": {t: {"mAP", "soft_iou"}}}``; None where
        undefined (module docstring). Soft-IoU over classes is their mean."""
        per_class, per_time = {}, {}
        for c, name in enumerate(self.classes):
            h, s = self.hist[c].sum(0), self.sums[c].sum(0)
            per_class[name] = {
                "ap": average_precision(h[0], h[1]), "soft_iou": soft_iou(s),
                "positives": int(h[0].sum()), "points": int(h.sum()),
                "per_time": {t: {"ap": average_precision(*self.hist[c, i]), "soft_iou": soft_iou(self.sums[c, i]),
                                 "positives": int(self.hist[c, i, 0].sum())} for i, t in enumerate(self.times)},
            }
        for i, t in enumerate(self.times):
            per_time[t] = {"mAP": _mean([per_class[n]["per_time"][t]["ap"] for n in self.classes]),
                           "soft_iou": _mean([per_class[n]["per_time"][t]["soft_iou"] for n in self.classes])}
        return {"mAP": _mean([per_class[n]["ap"] for n in self.classes]),
                "soft_iou": _mean([per_class[n]["soft_iou"] for n in self.classes]),
                "per_class": per_class, "per_time": per_time,
                "per_window": {"hist": [h.tolist() for h in self.window_hist],
                               "sums": [v.tolist() for v in self.window_sums]}}


def _pooled(hist: np.ndarray, sums: np.ndarray) -> tuple:
    """(mAP, Soft-IoU) of histograms [C, 2, 101] and sums [C, 3] pooled over some windows (NaN: undefined)."""
    aps = [average_precision(torch.from_numpy(h[0]), torch.from_numpy(h[1])) for h in hist]
    ious = [soft_iou(torch.from_numpy(v)) for v in sums]
    m, i = _mean(aps), _mean(ious)
    return (np.nan if m is None else m), (np.nan if i is None else i)


def paired_bootstrap(per_window: Dict[str, Dict], reference: str, samples: int = 1000, seed: int = 0) -> Dict:
    """Paired bootstrap over windows of mAP and Soft-IoU: ``per_window`` {model: ``summary()["per_window"]``}
    of models scored on the same windows. Returns {"samples", "windows", "reference", "models": {name:
    {"mAP": [lo, hi], "soft_iou": [lo, hi], "mAP_difference": [lo, hi], "soft_iou_difference": [lo, hi]}}}:
    95% percentile intervals, differences to ``reference`` (None where undefined in every resample)."""
    if reference not in per_window:
        raise ValueError(f"argument 'reference' {reference!r} is not among the models {sorted(per_window)}")
    hist = {n: np.asarray(v["hist"], np.int64) for n, v in per_window.items()}
    sums = {n: np.asarray(v["sums"], np.float64) for n, v in per_window.items()}
    windows = hist[reference].shape[0]
    for n, h in hist.items():
        if h.shape[0] != windows or sums[n].shape[0] != windows:
            raise ValueError(f"model {n!r} was scored on {h.shape[0]} windows, {reference!r} on {windows}: "
                             f"a paired bootstrap needs the same windows")
    if windows == 0:
        raise ValueError("argument 'per_window' holds no window")
    values = {n: np.empty((samples, 2)) for n in hist}
    for b, counts in enumerate(window_resamples(windows, samples, seed)):
        for n in hist:
            values[n][b] = _pooled(np.tensordot(counts, hist[n], axes=1), np.tensordot(counts, sums[n], axes=1))
    return {"samples": samples, "windows": windows, "reference": reference, "models": {
        n: {"mAP": percentile_interval(v[:, 0]), "soft_iou": percentile_interval(v[:, 1]),
            "mAP_difference": percentile_interval(v[:, 0] - values[reference][:, 0]),
            "soft_iou_difference": percentile_interval(v[:, 1] - values[reference][:, 1])}
        for n, v in values.items()}}


def _mean(values: List[Optional[float]]) -> Optional[float]:
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None


def fmt(value: Optional[float], scale: float = 100.0) -> str:
    """A metric for a table: percent with one decimal, "n/a" for None."""
    return "n/a" if value is None else f"{value * scale:.1f}"
