"""``uno eval-recall``: the geometric 4D occupancy evaluation (paper §4.3, Fig. 4) of trained world
models — any UnO-family checkpoint (UnO, Unbalanced UnO, Free-Space-Rendering, Depth-Rendering: the
model's occupancy at the query points) and 4D-Occ-style checkpoints (``--config 4docc*``) — on the
synthetic held-out logs or a real dataset root; writes recall.md, recall.json and
recall_per_class.png.
"""

import dataclasses
from typing import Dict, Optional, Sequence

import torch

from uno.eval.forecast import held_out_windows
from uno.eval.occupancy import model_predictor
from uno.eval.recall import RecallConfig, evaluate_recall, write_results
from uno.jobs.common import held_out_data, held_out_seed, with_overrides
from uno.loading.build import build_dataset
from uno.loading.config import TrainConfig
from uno.loading.device import pick_device
from uno.loading.models import load_world_model


def _history(cfg: TrainConfig) -> tuple:
    window = cfg.data.options.get("window", {})
    return cfg.data.dataset, window.get("history"), window.get("interval_s")


def eval_dataset(cfg: TrainConfig, eval_root: Optional[str], horizon: float, seed: Optional[int] = None):
    """(dataset, split description): the checkpoint's windows with every future sweep (the
    evaluation needs the sweep at each evaluation time) out to ``horizon`` s; synthetic held-out logs from
    ``seed`` (``held_out_seed``)."""
    options = dict(cfg.data.options)
    options["window"] = {**options.get("window", {}), "future_stride": 1,
                         "horizon_s": max(horizon, options.get("window", {}).get("horizon_s", 0.0))}
    data = dataclasses.replace(cfg.data, options=options)
    seed = held_out_seed(cfg, seed)
    if cfg.data.dataset == "synthetic":
        return build_dataset(held_out_data(cfg, data), seed), f"synthetic held-out logs (seeds {seed}+)"
    if not eval_root:
        raise ValueError(f"argument 'eval_root' must name the {cfg.data.dataset} split to evaluate")
    return build_dataset(dataclasses.replace(data, root=eval_root), cfg.run.seed), \
        f"{cfg.data.dataset} at {eval_root}"


def check_roi(name: str, model_cfg, cfg: RecallConfig) -> None:
    """Raises ValueError when the evaluated square is not inside the model's x_range x y_range
    (a model says nothing outside its region)."""
    nx, ny, _ = cfg.grid.shape
    lower = cfg.grid.lower
    square = ((lower[0], lower[0] + nx * cfg.grid.voxel), (lower[1], lower[1] + ny * cfg.grid.voxel))
    for (lo, hi), (m_lo, m_hi) in zip(square, (model_cfg.x_range, model_cfg.y_range)):
        if lo < m_lo or hi > m_hi:
            raise ValueError(f"argument 'extent': the evaluated square {square} m is not inside "
                             f"checkpoint '{name}''s region x {model_cfg.x_range}, y "
                             f"{model_cfg.y_range} m; give a smaller --extent")


def run_recall(checkpoints: Dict[str, str], out_dir, cfg: RecallConfig = RecallConfig(),
               windows: Optional[int] = None, eval_root: Optional[str] = None, overrides: Sequence[str] = (),
               device: str = "auto", progress: bool = True, held_out_seed: Optional[int] = None) -> Dict:
    """Evaluates each named checkpoint on the same windows; returns ``evaluate_recall``'s dict.

    The windows are those of the first checkpoint's data config (every checkpoint must have been
    trained on the same dataset and history), held-out logs for the synthetic world: every window whose
    span does not overlap another's, or ``windows`` of them spread evenly (``held_out_windows``; a quick
    option, named in the split).
    """
    if not checkpoints:
        raise ValueError("argument 'checkpoints' is empty: name at least one NAME=PATH")
    worlds = {name: load_world_model(path) for name, path in checkpoints.items()}  # each file read once
    configs = {name: with_overrides(world.config, overrides, checkpoints[name]) for name, world in worlds.items()}
    first = next(iter(configs.values()))
    for name, c in configs.items():
        if _history(c) != _history(first):
            raise ValueError(f"checkpoint '{name}' was trained on {_history(c)} (dataset, history, "
                             f"interval_s), the first on {_history(first)}: evaluate them separately")
    dev = pick_device(device)
    dataset, split = eval_dataset(first, eval_root, max(cfg.times), held_out_seed)
    indices, how = held_out_windows(dataset, windows)
    split += f"; {how}: {len(indices)} of {len(dataset)} windows"
    print(f"geometric occupancy eval on {split}: {', '.join(checkpoints)}", flush=True)
    models = {name: world.model.to(dev) for name, world in worlds.items()}
    for name, model in models.items():
        check_roi(name, model.cfg, cfg)
    predictors = {name: (lambda sample, m=m: model_predictor(m, torch.as_tensor(sample["points"]), dev,
                                                            cfg.chunk))
                  for name, m in models.items()}
    results = evaluate_recall(predictors, dataset, indices, dataset.class_names, cfg, dev, progress)
    results["checkpoints"] = {name: str(path) for name, path in checkpoints.items()}
    print(write_results(out_dir, results, split))
    return results
