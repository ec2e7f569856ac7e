"""``uno eval --train-baselines`` / ``--train-only``: the baseline world models of the point cloud benchmark,
trained with ``uno train``'s trainer on the UnO checkpoint's data and schedule, each with its own loss mode."""

from pathlib import Path
from typing import Dict, Optional, Sequence, Union

from uno.jobs.benchmark import run_benchmark
from uno.jobs.common import BASELINE_FOLDER, BASELINES, LOSS_MODE, eval_config
from uno.loading.config import TrainConfig, from_dict
from uno.train.build import build_trainer


def train_world_model(name: str, cfg: TrainConfig, out: Union[str, Path]) -> Path:
    """Trains baseline ``name`` (one of ``BASELINES``) on ``cfg``'s data and schedule into ``out / <folder>``
    (resumable: a run cut short goes on, a finished one is kept); returns its checkpoint's path."""
    if name not in BASELINES:
        raise ValueError(f"argument 'name' must be one of {BASELINES}, got {name!r}")
    tree = cfg.to_dict()
    tree["loss"]["mode"] = LOSS_MODE[name]
    tree["run"]["out_dir"] = str(Path(out) / BASELINE_FOLDER[name])
    build_trainer(from_dict(TrainConfig, tree, ""), resume=True).fit()
    return Path(tree["run"]["out_dir"]) / "checkpoint.pt"


def train_world_models(names: Sequence[str], cfg: TrainConfig, out: Union[str, Path]) -> Dict[str, Path]:
    """``train_world_model`` of each of ``names``: {name: checkpoint path}."""
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ValueError(f"argument 'names' must name baselines among {BASELINES}, got {unknown}")
    return {name: train_world_model(name, cfg, out) for name in names}


def run_eval(checkpoint, out_dir, overrides: Sequence[str] = (), baseline_checkpoints: Optional[Dict[str, str]] = None,
             train_baselines: bool = False, train_only: Sequence[str] = (), **benchmark) -> Dict:
    """``uno eval``: trains the baselines asked for (``train_only``: those, then stop, a run in parts;
    ``train_baselines``: every one not given), then ``run_benchmark`` with them; returns its results."""
    given = {k: str(v) for k, v in (baseline_checkpoints or {}).items() if v}
    if train_only or train_baselines:
        cfg = eval_config(checkpoint, overrides)
        if train_only:
            trained = train_world_models(train_only, cfg, out_dir)
            print("trained: " + ", ".join(f"{k} -> {v}" for k, v in trained.items()))
            return {}
        given.update({k: str(v) for k, v in train_world_models([n for n in BASELINES if n not in given], cfg,
                                                               out_dir).items()})
    return run_benchmark(checkpoint, out_dir, overrides, baseline_checkpoints=given, **benchmark)
