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
import math
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
import yaml

from uno.data.bev_labels import DEFAULT_CLASSES, annotation_tracks, bev_labels, resolve_classes, \
    synthetic_tracks
from uno.data.windows import history_points, spread_indices, window_sweeps
from uno.model import ModelConfig
from uno.model.weights import load_weights, read_header, resolve

from .build import build_dataset, model_of, replace_nested
from .checkpoint import load_checkpoint
from .config import DataSection, ModelSection, OptimSection, RunSection, apply_override, from_dict
from .distributed import DistInfo, all_reduce_sum
from .trainer import Trainer, seed_everything

HEADS = ("bev", "implicito", "mp3")
REACH_MARGIN_M = 60.0  # an agent inside the square at some time is that close at a trajectory knot
VAL_SEED_OFFSET = 20_000  # validation logs: seeds no training (+0) or held-out (+10 000) log uses


@dataclass
class BevSection:
    """What the BEV stage trains and on which labels (module docstring)."""

    head: str = "bev"  # bev: UnO + psi (from a checkpoint) | implicito | mp3 (from scratch)
    trainable: str = "all"  # all | decoder (the paper's "UnO frozen": encoder frozen) | head (psi only)
    classes: list = field(default_factory=lambda: list(DEFAULT_CLASSES))  # group names (bev_labels)
    class_groups: dict = field(default_factory=dict)  # extra groups {name: [categories]} for `classes`
    labels: int = 0  # label budget: labelled training windows; 0 = all of them
    subset_seed: int = 0
    region: float = 40.0  # half side of the square BEV region around the ego, metres (paper: 80 m x 80 m)
    horizon: float = 3.0  # future seconds the queries cover
    queries: int = 100_000  # training queries per window and step
    psi_init: float = 1.0  # metres: the learned z of head bev starts at road-user height
    val_logs: int = 2  # synthetic validation logs
    val_root: str = ""  # real data: the labelled validation split
    val_windows: int = 16  # validation windows (spread over the split)
    val_queries: int = 32_768  # fixed validation queries per window
    patience: int = 5  # validation checks without improvement before stopping
    min_delta: float = 0.0  # an improvement must lower the validation loss by more than this
    mp3_time_step: float = 0.5  # s between MP3's decoded occupancy steps
    mp3_upsample: int = 2  # MP3's output grid: Z upsampled this many times
    eval_grid: str = "main"  # the evaluation grid `uno eval-bev` uses by default (uno.jobs.eval_bev)
    eval_logs: int = 4  # synthetic held-out logs `uno eval-bev` scores


@dataclass
class FinetuneConfig:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    run: RunSection = field(default_factory=RunSection)
    bev: BevSection = field(default_factory=BevSection)

    def __post_init__(self):
        b = self.bev
        checks = {"head": (b.head, HEADS), "trainable": (b.trainable, ("all", "decoder", "head"))}
        for key, (value, allowed) in checks.items():
            if value not in allowed:
                raise ValueError(f"config key 'bev.{key}' must be one of {allowed}, got {value!r}")
        for key in ("queries", "val_windows", "val_queries", "patience", "val_logs", "eval_logs", "mp3_upsample"):
            if getattr(b, key) < 1:
                raise ValueError(f"config key 'bev.{key}' must be >= 1, got {getattr(b, key)!r}")
        if b.labels < 0:
            raise ValueError(f"config key 'bev.labels' must be >= 0 (0: all labelled frames), got {b.labels}")
        for key in ("region", "horizon", "mp3_time_step"):
            if not getattr(b, key) > 0:
                raise ValueError(f"config key 'bev.{key}' must be > 0, got {getattr(b, key)!r}")
        if b.head != "bev" and b.trainable != "all":
            raise ValueError(f"config key 'bev.trainable' is {b.trainable!r}, but head {b.head!r} trains from "
                             f"scratch: only 'all' makes sense")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def finetune_config_names() -> list:
    return sorted(p.name[:-5] for p in (resources.files("uno.configs") / "bev").iterdir()
                  if p.name.endswith(".yaml"))


def load_finetune_config(name_or_path: str, overrides: Sequence[str] = ()) -> FinetuneConfig:
    """A shipped fine-tuning config by name (``small``, ``paper``) or a YAML path, with overrides."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"config file '{path}' does not exist")
        text = path.read_text()
    else:
        shipped = resources.files("uno.configs") / "bev" / f"{name_or_path}.yaml"
        if not shipped.is_file():
            raise ValueError(f"unknown fine-tuning config '{name_or_path}': give a YAML path or one of "
                             f"{finetune_config_names()}")
        text = shipped.read_text()
    tree = yaml.safe_load(text) or {}
    for item in overrides:
        apply_override(tree, item)
    return from_dict(FinetuneConfig, tree, "")


def config_from_checkpoint(state: dict, where: str) -> FinetuneConfig:
    if "bev" not in state["config"]:
        raise ValueError(f"checkpoint '{where}' is not a BEV fine-tuning checkpoint (no 'bev' config section): "
                         f"give the checkpoint.pt that `uno finetune` wrote")
    return from_dict(FinetuneConfig, state["config"], "")


# --- labelled windows -----------------------------------------------------------------------------

def class_list(cfg: FinetuneConfig, dataset) -> tuple:
    """(class names, category -> class [n categories]) of the config on ``dataset``."""
    groups = {name: cfg.bev.class_groups[name] for name in cfg.bev.classes if name in cfg.bev.class_groups}
    if groups and len(groups) != len(cfg.bev.classes):
        raise ValueError(f"config key 'bev.classes' {cfg.bev.classes} mixes groups of 'bev.class_groups' with "
                         f"built-in ones: define all of them in 'bev.class_groups'")
    return resolve_classes(groups or cfg.bev.classes, dataset.class_names, cfg.data.dataset)


class LabelledWindows(torch.utils.data.Dataset):
    """Windows ``indices`` of a window dataset as BEV samples for queries within ``half`` metres of the ego
    (x and y) and ``horizon`` seconds: ``points`` [P, 4] (the history sweeps only), ``bev_tracks``
    (:class:`BoxTracks`, classes by ``group``) and ``meta``."""

    def __init__(self, dataset, indices: Sequence[int], group: np.ndarray, horizon: float, half: float):
        self.dataset, self.indices, self.group, self.horizon = dataset, list(indices), group, horizon
        # Synthetic agents that cannot reach the square of half side ``half`` within the horizon are left out.
        self.reach = half * math.sqrt(2) + REACH_MARGIN_M
        for log in dataset.logs:
            if log.boxes is None:
                raise ValueError(f"log {log.log_id} has no box annotations: BEV labels need annotated logs "
                                 f"(AV2: the Sensor dataset, whose logs have annotations.feather)")

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, j: int) -> Dict:
        i = self.indices[j]
        li, ref = self.dataset.index[i]
        log = self.dataset.logs[li]
        history, _ = window_sweeps(log.sweep_timestamps_ns, ref, self.dataset.cfg)
        worlds = getattr(self.dataset, "worlds", None)
        tracks = (synthetic_tracks(worlds[li], log, ref, self.horizon, self.group, self.reach) if worlds is not None
                  else annotation_tracks(log, ref, self.horizon, self.group))
        return {"points": history_points(log, ref, history), "bev_tracks": tracks,
                "meta": {"dataset": log.dataset, "log_id": log.log_id, "index": i,
                         "timestamp_ns": int(log.sweep_timestamps_ns[ref])}}


def budget_indices(available: int, budget: int, seed: int) -> List[int]:
    """The first ``budget`` windows (0: all) of a permutation of ``available`` fixed by ``seed``: nested."""
    if budget > available:
        raise ValueError(f"label budget {budget} is larger than the {available} labelled training frames "
                         f"available (use --labels all, or more data)")
    order = np.random.default_rng(seed).permutation(available)
    return [int(i) for i in order[:budget or available]]


def draw_queries(n: int, region: float, horizon: float, gen: torch.Generator) -> torch.Tensor:
    """[n, 3] (x, y, t): uniform in the square [-region, region]^2 and in [0, horizon] s."""
    u = torch.rand(n, 3, generator=gen, dtype=torch.float32)
    return torch.stack([(2 * u[:, 0] - 1) * region, (2 * u[:, 1] - 1) * region, u[:, 2] * horizon], 1)


class BevQueryBatch:
    """``make_batch`` of the BEV stage: history points and per-window seeded queries with their labels."""

    def __init__(self, bev: BevSection, classes: int):
        self.bev, self.classes = bev, classes

    def __call__(self, samples: list, seeds: list, device: torch.device):
        queries, labels = [], []
        for sample, seed in zip(samples, seeds):
            q = draw_queries(self.bev.queries, self.bev.region, self.bev.horizon,
                             torch.Generator().manual_seed(seed)).to(device)
            queries.append(q)
            labels.append(bev_labels(sample["bev_tracks"], q, self.classes))
        return _inputs(samples, device, torch.stack(queries)), torch.stack(labels)


def _inputs(samples: list, device, queries: torch.Tensor) -> dict:
    points = torch.cat([s["points"] for s in samples]).to(device, non_blocking=True)
    batch = torch.cat([torch.full((len(s["points"]),), b, dtype=torch.int64) for b, s in enumerate(samples)])
    return {"points": points, "points_batch": batch.to(device), "batch_size": len(samples), "queries": queries}


# --- early stopping -------------------------------------------------------------------------------

class EarlyStopping:
    """The trainer's validator: mean BCE on fixed labelled validation queries at every checkpoint step.

    State (saved in the checkpoint): ``best_loss``, ``best_step``, ``bad`` (checks since the best),
    ``stopped``, ``history`` [(step, loss)] and ``best_model`` (the weights at ``best_step``)."""

    def __init__(self, samples: List[Dict], patience: int, min_delta: float, chunk: int = 65_536):
        self.samples, self.patience, self.min_delta, self.chunk = samples, patience, min_delta, chunk
        self.best_loss, self.best_step, self.bad, self.stopped = math.inf, 0, 0, False
        self.history: List[list] = []
        self.best_model: Optional[dict] = None
        self.deadline: Optional[float] = None

    @torch.no_grad()
    def loss(self, trainer: Trainer) -> float:
        """Mean BCE over every validation query of every window (windows split over processes)."""
        model, device, info = trainer.model, trainer.device, trainer.dist
        was_training = model.training
        model.eval()
        sums = torch.zeros(2, dtype=torch.float64, device=device)
        for s in self.samples[info.rank::info.world_size]:
            inputs = _inputs([s], device, s["queries"].to(device)[None])
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=trainer.bf16):
                z = model.encode(inputs["points"], inputs["points_batch"], 1)
                logits = torch.cat([model.decode(z, q) for q in inputs["queries"].split(self.chunk, 1)], 1)
            y = s["labels"].to(device)[None].float()
            sums += torch.stack([torch.nn.functional.binary_cross_entropy_with_logits(
                logits.float(), y, reduction="sum").double(), torch.tensor(float(y.numel()), device=device,
                                                                           dtype=torch.float64)])
        model.train(was_training)
        total, count = all_reduce_sum(sums, info).tolist()
        return total / count

    def __call__(self, trainer: Trainer, writer) -> bool:
        # Only at the regular checkpoint steps: a run cut short by fit(until_step) and resumed must make
        # the same checks as an uninterrupted one.
        regular = trainer.step % trainer.cfg.run.checkpoint_every == 0 or trainer.step == trainer.cfg.optim.total_steps
        if self.stopped or not regular:
            return self.stopped or self._past_deadline()
        loss = self.loss(trainer)
        self.history.append([trainer.step, loss])
        if loss < self.best_loss - self.min_delta:
            self.best_loss, self.best_step, self.bad = loss, trainer.step, 0
            self.best_model = {k: v.detach().cpu().clone() for k, v in trainer.model.state_dict().items()}
        else:
            self.bad += 1
        self.stopped = self.bad >= self.patience
        if writer is not None:
            writer.add_scalar("val/loss", loss, trainer.step - 1)
            writer.add_scalar("val/best_loss", self.best_loss, trainer.step - 1)
        return self.stopped or self._past_deadline()

    def _past_deadline(self) -> bool:
        """A wall-clock pause (``deadline``, time.time() seconds): ends this fit after the checkpoint
        without marking the run stopped, so a resume continues it exactly."""
        return self.deadline is not None and time.time() > self.deadline

    def state_dict(self) -> dict:
        return {"best_loss": self.best_loss, "best_step": self.best_step, "bad": self.bad, "stopped": self.stopped,
                "history": self.history, "best_model": self.best_model}

    def load_state_dict(self, state: dict) -> None:
        for key in ("best_loss", "best_step", "bad", "stopped", "history", "best_model"):
            setattr(self, key, state[key])


def validation_samples(dataset: LabelledWindows, windows: int, queries: int, bev: BevSection, classes: int,
                       seed: int) -> List[Dict]:
    """Fixed validation windows: history points, ``queries`` seeded queries and their labels each."""
    out = []
    for j in spread_indices(len(dataset), windows):
        s = dataset[j]
        q = draw_queries(queries, bev.region, bev.horizon, torch.Generator().manual_seed(seed + j))
        out.append({"points": s["points"], "queries": q, "labels": bev_labels(s["bev_tracks"], q, classes)})
    return out


# --- models ---------------------------------------------------------------------------------------

def model_config(section: ModelSection) -> ModelConfig:
    return replace_nested(ModelConfig.preset(section.preset), section.overrides)


def build_bev_model(cfg: FinetuneConfig, classes: int, uno=None) -> torch.nn.Module:
    """The BEV model of ``cfg.bev.head``; head ``bev`` starts from the pre-trained ``uno`` when given."""
    from uno.model.bev_head import BevUnO, ImplicitO
    from uno.model.mp3 import MP3

    mcfg, b = model_config(cfg.model), cfg.bev
    if b.head == "bev":
        if uno is not None:
            return BevUnO.from_uno(uno, classes, b.trainable, b.psi_init)
        return BevUnO(mcfg, classes, b.trainable, b.psi_init)
    if b.head == "implicito":
        return ImplicitO(mcfg, classes)
    return MP3(mcfg, classes, b.horizon, b.mp3_time_step, b.mp3_upsample)


def check_region(cfg: FinetuneConfig, half: float, what: str) -> None:
    """A square of half side ``half`` around the ego must lie in the model's ROI."""
    m = model_config(cfg.model)
    if not (m.x_range[0] <= -half and half <= m.x_range[1] and m.y_range[0] <= -half and half <= m.y_range[1]):
        raise ValueError(f"{what} ({2 * half:g} m x {2 * half:g} m around the ego) is not inside the model's "
                         f"region x {m.x_range}, y {m.y_range} (model preset {cfg.model.preset!r})")


def _check_matches(cfg: FinetuneConfig, found: dict, where: str, keys: Sequence[str]) -> None:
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
    names, group = class_list(cfg, train_set)
    chosen = budget_indices(len(train_set), cfg.bev.labels, cfg.bev.subset_seed)
    global_batch = cfg.data.batch_size * cfg.optim.accumulation * (dist_info.world_size if dist_info else 1)
    repeats = -(-global_batch // len(chosen))
    train = LabelledWindows(train_set, chosen * repeats, group, cfg.bev.horizon, cfg.bev.region)

    val_set = _validation_dataset(cfg, datasets)
    _, val_group = class_list(cfg, val_set)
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
    path = resolve(checkpoint)
    if path.suffix == ".safetensors":
        uno, header = load_weights(path)
        if header["model_config"] != model_config(cfg.model):
            raise ValueError(f"weights '{checkpoint}' hold a {header['preset']!r} model, but this run's model is "
                             f"preset {cfg.model.preset!r} with overrides {cfg.model.overrides}")
        return uno
    state = load_checkpoint(path)
    if "bev" in state["config"]:
        raise ValueError(f"checkpoint '{checkpoint}' is a BEV fine-tuning checkpoint; give a UnO (world "
                         f"model) checkpoint of `uno train`")
    _check_matches(cfg, state["config"], checkpoint, ("model.preset", "model.overrides"))
    return model_of(state)


def cached_dataset(cache: Optional[dict], section: DataSection, seed: int):
    """``build_dataset(section, seed)``, kept in ``cache`` (a dict, or None for no cache)."""
    if cache is None:
        return build_dataset(section, seed)
    key = json.dumps([dataclasses.asdict(section), seed], sort_keys=True)
    if key not in cache:
        cache[key] = build_dataset(section, seed)
    return cache[key]


def _validation_dataset(cfg: FinetuneConfig, cache: Optional[dict]):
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
        path = resolve(checkpoint)
        preset = (read_header(path)["preset"] if path.suffix == ".safetensors"
                  else load_checkpoint(path)["config"]["model"]["preset"])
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


def load_bev_model(checkpoint, device="cpu"):
    """(model with the best validation weights, in eval mode, config, class names) of a BEV checkpoint."""
    state = load_checkpoint(checkpoint)
    cfg = config_from_checkpoint(state, str(checkpoint))
    names = tuple(cfg.bev.classes)
    model = build_bev_model(cfg, len(cfg.bev.classes))
    best = (state.get("validator") or {}).get("best_model")
    model.load_state_dict(best if best is not None else state["model"])
    return model.to(device).eval(), cfg, names
