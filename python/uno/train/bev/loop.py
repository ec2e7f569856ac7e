"""BEV semantic occupancy training (paper §3.3, §4.2): fine-tuning UnO on few labelled frames, and the
ImplicitO and MP3 baselines trained from scratch on the same labels, all through :class:`Trainer`.

    uno finetune --checkpoint runs/small/checkpoint.pt --labels 10 --out runs/bev10 [--frozen]

A fine-tuning config (``uno/configs/bev/<name>.yaml``, default: the one named after the checkpoint's model
preset) has the sections of a training config (``model``, ``data``, ``optim``, ``run``) and ``bev``
(:class:`BevSection`). Per step, each window of the batch gets ``bev.queries`` BEV queries drawn
uniformly in the square region of ``bev.region`` metres around the ego and in t in [0, ``horizon``] s,
labelled by box membership (``uno.data.bev_labels``); the loss is the per-class BCE (the trainer's mean
BCE over queries and classes).

Label budgets: the labelled windows of the training data in an order fixed by ``bev.subset_seed``; a
budget of N trains on the first N (so budgets are nested), repeated to fill one global batch when N is
smaller. Early stopping: at every checkpoint step the loss on a labelled validation split (synthetic:
``bev.val_logs`` logs of seeds no training or held-out log uses; real data: ``bev.val_root``) is
measured on fixed queries; training stops after ``bev.patience`` checks without improvement, and the
checkpoint keeps the best weights (``validator.best_model``) and the step they come from.
"""

import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import torch

from uno.data.labelled import LabelledWindows, budget_indices, class_list
from uno.loading.build import build_bev_model, cached_dataset, check_region, model_config
from uno.loading.checkpoint import load_checkpoint
from uno.loading.finetune_config import FinetuneConfig, finetune_config_names, load_finetune_config
from uno.loading.models import load_world_config, load_world_model
from uno.train.bev.batch import BevQueryBatch, validation_samples
from uno.train.bev.early_stopping import EarlyStopping
from uno.train.distributed import DistInfo
from uno.train.trainer import Trainer, seed_everything

VAL_SEED_OFFSET = 20_000  # validation logs: seeds no training (+0) or held-out (+10 000) log uses


def _check_matches(cfg: FinetuneConfig, found: dict, where: str, keys: Sequence[str]) -> None:
    """ValueError naming ``where`` when one of ``keys`` (``section.name``) of the config ``found`` differs."""
    mine = cfg.to_dict()
    for key in keys:
        section, name = key.split(".")
        a, b = found.get(section, {}).get(name), mine[section][name]
        if a != b:
            raise ValueError(f"checkpoint '{where}' has {key} = {a!r}, but this run has {b!r}")


def build_finetune(cfg: FinetuneConfig, checkpoint: Optional[str] = None, dist_info: Optional[DistInfo] = None,
                   resume: bool = False, datasets: Optional[dict] = None):
    """(trainer, early stopping, class names, budget indices) of a BEV run; see the module docstring.

    ``datasets``: a dict that keeps the built datasets for later runs of the same process (synthetic logs
    are generated once)."""
    check_region(cfg, cfg.bev.region, "config key 'bev.region'")
    own = Path(cfg.run.out_dir) / "checkpoint.pt"
    if resume and own.exists():
        _check_matches(cfg, load_checkpoint(own)["config"], str(own),
                       ("model.preset", "model.overrides", "bev.head", "bev.trainable", "bev.classes",
                        "bev.class_groups", "bev.labels", "bev.subset_seed"))
    uno = None
    if cfg.bev.head == "bev":
        if not checkpoint:
            raise ValueError("head 'bev' fine-tunes a pre-trained UnO: give --checkpoint <uno train checkpoint>")
        uno = pretrained_uno(checkpoint, cfg)
    elif checkpoint:
        raise ValueError(f"head {cfg.bev.head!r} trains from scratch; --checkpoint is only for head 'bev'")

    seed_everything(cfg.run.seed)
    train_set = cached_dataset(datasets, cfg.data, cfg.run.seed)
    names, group = class_list(cfg.bev.classes, cfg.bev.class_groups, train_set, cfg.data.dataset)
    chosen = budget_indices(len(train_set), cfg.bev.labels, cfg.bev.subset_seed)
    global_batch = cfg.data.batch_size * cfg.optim.accumulation * (dist_info.world_size if dist_info else 1)
    repeats = -(-global_batch // len(chosen))
    train = LabelledWindows(train_set, chosen * repeats, group, cfg.bev.horizon, cfg.bev.region)

    val_set = _validation_dataset(cfg, datasets)
    _, val_group = class_list(cfg.bev.classes, cfg.bev.class_groups, val_set, cfg.data.dataset)
    val = validation_samples(LabelledWindows(val_set, range(len(val_set)), val_group, cfg.bev.horizon, cfg.bev.region),
                             cfg.bev.val_windows, cfg.bev.val_queries, cfg.bev, len(names), cfg.run.seed)
    stopper = EarlyStopping(val, cfg.bev.patience, cfg.bev.min_delta)

    seed_everything(cfg.run.seed)  # before the model: its initialisation is part of the run
    model = build_bev_model(cfg, len(names), uno)
    trainer = Trainer(cfg, model, train, BevQueryBatch(cfg.bev, len(names)), dist_info=dist_info, resume=resume,
                      validator=stopper)
    return trainer, stopper, names, chosen


def pretrained_uno(checkpoint: str, cfg: FinetuneConfig) -> torch.nn.Module:
    """The UnO that head ``bev`` fine-tunes: of a ``uno train`` checkpoint (its ``model`` section must be the
    config's) or of a weights file / shipped name (its model config must be the config's preset's)."""
    world = load_world_model(checkpoint)
    if world.path.suffix == ".safetensors":
        if world.model.cfg != model_config(cfg.model):
            raise ValueError(f"weights '{checkpoint}' hold a {world.config.model.preset!r} model, but this run's "
                             f"model is preset {cfg.model.preset!r} with overrides {cfg.model.overrides}")
    else:
        _check_matches(cfg, world.config.to_dict(), checkpoint, ("model.preset", "model.overrides"))
    return world.model


def _validation_dataset(cfg: FinetuneConfig, cache: Optional[dict]):
    """The labelled validation split of early stopping: synthetic logs of their own seeds, or ``bev.val_root``."""
    if cfg.data.dataset == "synthetic":
        options = {**cfg.data.options, "logs": cfg.bev.val_logs}
        return cached_dataset(cache, dataclasses.replace(cfg.data, options=options), cfg.run.seed + VAL_SEED_OFFSET)
    if not cfg.bev.val_root:
        raise ValueError(f"config key 'bev.val_root' must name a labelled {cfg.data.dataset} validation split "
                         f"(early stopping needs one)")
    return cached_dataset(cache, dataclasses.replace(cfg.data, root=cfg.bev.val_root), cfg.run.seed)


def finetune_overrides(out: Optional[str], labels: Optional[str], frozen: bool, head: Optional[str]) -> List[str]:
    """The config overrides that ``uno finetune``'s flags stand for."""
    extra = [f"run.out_dir={out}"] if out else []
    if labels is not None:
        if labels != "all" and not (labels.isdigit() and int(labels) >= 1):
            raise ValueError(f"argument '--labels' must be a positive number of frames or 'all', got {labels!r}")
        extra.append(f"bev.labels={0 if labels == 'all' else int(labels)}")
    if head:
        extra.append(f"bev.head={head}")
    if frozen:
        extra.append("bev.trainable=decoder")
    return extra


def default_config_name(checkpoint: Optional[str], head: Optional[str]) -> str:
    """The shipped fine-tuning config named after the checkpoint's model preset (``small`` without one)."""
    if checkpoint and (head or "bev") == "bev":
        preset = load_world_config(checkpoint).model.preset
        if preset not in finetune_config_names():
            raise ValueError(f"no shipped fine-tuning config for model preset {preset!r} (have "
                             f"{finetune_config_names()}); give --config")
        return preset
    return "small"


def run_finetune(checkpoint: Optional[str], config: Optional[str], overrides: Sequence[str] = (),
                 resume: bool = False, dist_info: Optional[DistInfo] = None, deadline: Optional[float] = None,
                 datasets: Optional[dict] = None) -> Dict:
    """``uno finetune``: trains (or resumes) one BEV run; writes ``<out>/finetune.json``; returns it.

    ``deadline`` (time.time() seconds): pause at the first validation after it (``finished`` False in the
    summary; run again with ``resume`` to continue exactly)."""
    start = time.perf_counter()
    head = next((o.split("=", 1)[1] for o in overrides if o.startswith("bev.head=")), None)
    cfg = load_finetune_config(config or default_config_name(checkpoint, head), overrides)
    trainer, stopper, names, chosen = build_finetune(cfg, checkpoint, dist_info, resume, datasets)
    stopper.deadline = deadline
    info = trainer.dist
    if info.is_main:
        print(f"BEV {cfg.bev.head} (trainable: {cfg.bev.trainable}), classes {list(names)}, "
              f"{len(chosen)} labelled frames, from step {trainer.step} to at most {cfg.optim.total_steps}; "
              f"outputs in {cfg.run.out_dir}", flush=True)
    if not stopper.stopped and trainer.step < cfg.optim.total_steps:
        trainer.fit()
    summary = {"head": cfg.bev.head, "trainable": cfg.bev.trainable, "classes": list(names),
               "labelled_frames": len(chosen), "checkpoint": checkpoint,
               "finished": stopper.stopped or trainer.step >= cfg.optim.total_steps, "best_step": stopper.best_step,
               "best_val_loss": stopper.best_loss, "last_step": trainer.step, "early_stopped": stopper.stopped,
               "validation": stopper.history, "wall_s": time.perf_counter() - start}
    if info.is_main:
        Path(cfg.run.out_dir, "finetune.json").write_text(json.dumps(summary, indent=2))
        how = ("early-stopped" if stopper.stopped else "reached optim.total_steps" if summary["finished"]
               else "paused at the deadline (resume to continue)")
        print(f"{how} at step {trainer.step}; best validation loss {stopper.best_loss:.4f} at step "
              f"{stopper.best_step}", flush=True)
    return summary
