"""The learning curves of ``uno reproduce``: each world model's bf16 snapshots (one per doubling of steps) scored
on a few held-out windows with a forecasting metric, beside the held-out objective its training recorded."""

from pathlib import Path
from typing import Dict, Sequence

from uno.data.rays import sweep_period_s
from uno.data.windows import EVAL_HORIZONS_S
from uno.eval.baselines import ExpectedDepthRendering, ThresholdRendering
from uno.eval.forecast import evaluate_forecasts, held_out_windows
from uno.jobs.common import held_out_data, held_out_seed
from uno.loading.build import build_dataset
from uno.loading.device import pick_device
from uno.loading.models import load_world_model
from uno.model.renderer import RendererConfig
from uno.viz.curves import plot_learning_curve

CURVE_RAY_STRIDE = 4  # every 4th ray of each horizon's sweep: a curve point costs seconds, not minutes
THRESHOLD = 0.5


def metric_name(method: str) -> str:
    """What the curve of world model ``method`` (a key of ``reproduce.WORLD_MODELS``) plots beside its objective."""
    if method == "4docc":
        return "held-out depth L1 of its rendering, m (its objective)"
    readout = "expected depth" if method == "dr" else f"threshold {THRESHOLD} readout"
    return f"held-out depth L1 of the {readout}, m (4d-occ protocol)"


def score_snapshots(method: str, snapshots: Sequence[Path], windows: int, device: str) -> Dict:
    """{"metric": name, "values": [[step, L1], ...]} of each snapshot on ``windows`` held-out windows (every
    ``CURVE_RAY_STRIDE``-th ray); the 4D-Occ-style model's objective is its depth L1, so it is not re-scored."""
    if method == "4docc":
        return {"metric": metric_name(method), "values": []}
    dev = pick_device(device)
    values, dataset = [], None
    for path in snapshots:
        world = load_world_model(path)
        cfg = world.config
        if dataset is None:
            dataset = build_dataset(held_out_data(cfg), held_out_seed(cfg))
            indices, _ = held_out_windows(dataset, windows)
        rcfg = RendererConfig.preset(cfg.model.preset)
        model = world.model.to(dev).eval()
        depth = ExpectedDepthRendering(model, rcfg) if method == "dr" else ThresholdRendering(model, rcfg, THRESHOLD)
        roi = (model.cfg.x_range, model.cfg.y_range)
        results = evaluate_forecasts({"model": depth}, dataset, indices, dev, EVAL_HORIZONS_S[cfg.data.dataset],
                                     sweep_period_s(dataset), modes=("4d-occ",), ray_stride=CURVE_RAY_STRIDE, roi=roi,
                                     progress=False)
        values.append([world.step, results["4d-occ"]["model"]["average"]["L1"]])
    return {"metric": metric_name(method), "values": values}


def plot_curve(path: Path, label: str, history, metric: Dict, tolerance: float) -> None:
    """The picture of one world model's curve (``uno.viz.curves``)."""
    plot_learning_curve(path, f"{label}: converged when the objective changes < {100 * tolerance:g}% per doubling",
                        history, metric["metric"], metric["values"] or history)
