"""What the paired bootstraps over windows share (``recall.bootstrap_recall``, ``bev_metrics.paired_bootstrap``):
the resamples, drawn once for every model so that differences are paired, and percentile intervals."""

from typing import List, Optional

import numpy as np


def window_resamples(windows: int, samples: int, seed: int) -> np.ndarray:
    """int64 [samples, windows]: how often each window is drawn in each of ``samples`` resamples of the
    ``windows`` windows with replacement (numpy's generator seeded with ``seed``)."""
    picks = np.random.default_rng(seed).integers(0, windows, size=(samples, windows))
    counts = np.zeros((samples, windows), np.int64)
    np.add.at(counts, (np.arange(samples)[:, None], picks), 1)
    return counts


def percentile_interval(values: np.ndarray, level: float = 0.95) -> Optional[List[float]]:
    """[lo, hi]: the ``level`` percentile interval of the finite ``values``; None when none is finite."""
    finite = values[np.isfinite(values)]
    if not len(finite):
        return None
    return [float(v) for v in np.percentile(finite, [50 * (1 - level), 50 * (1 + level)])]
