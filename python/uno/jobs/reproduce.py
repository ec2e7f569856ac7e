"""``uno reproduce``: the whole study of the paper's findings on the synthetic world, in resumable stages.

    uno reproduce                       # the CPU study: docs/results/synthetic_cpu, work in runs/synthetic_cpu
    uno reproduce --preset medium --device cuda --minutes 8   # the same stages at the medium preset, in calls
    uno reproduce --list                # the stages, done or not, with their estimated minutes

Stages, in order (``STAGES``): render the logs; train each world model (UnO, Unbalanced UnO,
Free-Space-Rendering, Depth-Rendering, the 4D-Occ-style model) with its held-out objective at every checkpoint
and its learning curve; the learned renderers and the oracle floor; the point cloud benchmark (Tables 1/3/6);
recall at precision 0.7 (Fig. 4); the BEV fine-tunes (Fig. 3, Table 2's BEV columns); the report.

The study folder (``--out``, committed) holds what every later stage reads: the bf16 weights of every world
model (``weights/``), the renderers, the scores as JSON, the pictures and ``study.json`` (per stage: wall time,
machine, steps, held-out objective history, sha256 of each file written). A stage is done when its products are
there; a fresh clone of the repository therefore goes on from the committed weights. The work folder
(``--work``, not committed) holds training checkpoints, caches and per-window stores; a run stopped anywhere goes
on from its last checkpoint. ``--minutes`` pauses cleanly once that many minutes have passed (at the next
checkpoint of the stage running); run again to go on.

A study folder made by other code (``code_digest``: the package's sources and the study's configs) or for another
preset is refused with one error; so is a stage whose inputs are missing or corrupt, naming the file and the stage
that makes it.
"""

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import subprocess
import time
import zipfile
from pathlib import Path
from types import SimpleNamespace
from typing import Dict, List, Optional

import torch
from tqdm import tqdm

import uno_ext
from uno.eval.forecast import paired_bootstrap
from uno.eval.recall import RecallConfig
from uno.eval.visibility import EvalGrid
from uno.jobs.benchmark import file_digest, run_benchmark
from uno.jobs.bev_results import FINETUNE, PRETRAIN, _jobs, _stage_runs
from uno.jobs.bev_results import report as bev_report
from uno.jobs.common import HELD_OUT_SEED_OFFSET, LOSS_MODE, held_out_data
from uno.jobs.recall import run_recall
from uno.jobs.study_curves import plot_curve, score_snapshots
from uno.jobs.weights import export_weights, write_slim
from uno.loading.build import build_dataset, model_config
from uno.loading.checkpoint import load_checkpoint, save_checkpoint
from uno.loading.config import load_config
from uno.loading.device import usable_cores
from uno.loading.finetune_config import load_finetune_config
from uno.loading.models import frozen_base_weights
from uno.train.bev.loop import VAL_SEED_OFFSET as BEV_VALIDATION_SEED_OFFSET
from uno.train.build import build_trainer
from uno.train.held_out import VALIDATION_SEED_OFFSET, change_over_last_doubling, converged


@dataclasses.dataclass(frozen=True)
class Study:
    """One preset of the study: its configs (``uno/configs``), folders and per-stage minute estimates."""

    world: str  # UnO's training config; the baselines change only loss.mode
    occ4d: str  # the 4D-Occ-style model's training config
    bev: str  # the fine-tuning config (uno/configs/bev)
    renderer: str  # the RendererConfig preset of the learned renderers and the ray objectives
    recall_grid: EvalGrid  # the cells recall at precision 0.7 scores (a square inside the model's region)
    curve_windows: int  # held-out windows each learning-curve point is scored on
    minutes: Dict[str, float]  # estimated minutes per stage kind, for the ETA
    budgets: tuple = ("1", "10", "100", "1000", "all")  # labelled frames of the BEV fine-tunes (Fig. 3)
    renderer_steps: Optional[int] = None  # a cap on the renderers' steps (default: theirs; early stopping decides)
    windows: Optional[int] = None  # held-out windows scored (default: every non-overlapping one of the split)


STUDIES = {
    "cpu": Study("cpu", "4docc_cpu", "cpu", "cpu", recall_grid=EvalGrid(extent=32.0, voxel=0.25), curve_windows=4,
                 # measured on a 2-core AMD EPYC (docs/results/synthetic_cpu/study.json; bev: the mean of the five,
                 # 3 to 14 min); reason-schedule: an estimate (twice UnO's steps)
                 minutes={"data": 2, "pretrain": 15, "renderers": 4, "pointcloud": 23, "recall": 1,
                          "reason-delta": 22, "reason-schedule": 33, "bev": 6, "report": 1}),
    "medium": Study("medium", "4docc_medium", "medium", "medium", recall_grid=EvalGrid(extent=80.0), curve_windows=2,
                    # data, pretrain: measured on one H100 (docs/results/synthetic_medium/
                    # reproduce_h100_first_stages.json); the rest estimates
                    minutes={"data": 1, "pretrain": 3, "renderers": 5, "pointcloud": 8, "recall": 4,
                             "reason-delta": 8, "reason-schedule": 11, "bev": 6, "report": 1}),
}
WORLD_MODELS = {**PRETRAIN, "4docc": "4D-Occ"}
TOLERANCE = 0.03  # converged: the held-out objective changes by less than this over the last doubling of steps


@dataclasses.dataclass
class Context:
    """What every stage reads: the study, its folders, the device and the deadline (time.time(), or None)."""

    preset: str
    study: Study
    out: Path
    work: Path
    device: str
    deadline: Optional[float]
    record: Dict

    @property
    def minutes_left(self) -> Optional[float]:
        """Minutes to the deadline (at least 1: a renderer's training needs some), or None without one."""
        return None if self.deadline is None else max(1.0, (self.deadline - time.time()) / 60)

    @property
    def paused(self) -> bool:
        """Whether the deadline has passed."""
        return self.deadline is not None and time.time() > self.deadline


# ------------------------------------------------------------------------------------------------ identity

PACKAGE = Path(__file__).resolve().parents[1]  # the uno package
CODE_EXCLUDED = ("checkpoints", "viz", "cli.py", "jobs/reproduce.py", "jobs/study_curves.py")


def code_digest(study: Study) -> str:
    """sha256 over what a study folder is made by: the sources that train and score (the ``uno`` and ``uno_ext``
    packages' .py files, less the shipped weights, the pictures, the CLI and this orchestration) and the study's
    three configs as read (other presets' configs do not count)."""
    digest = hashlib.sha256()
    for package in (PACKAGE, Path(uno_ext.__file__).parent):
        for path in sorted(package.rglob("*.py")):
            rel = path.relative_to(package).as_posix()
            if package.name == "uno" and any(rel == e or rel.startswith(e + "/") for e in CODE_EXCLUDED):
                continue
            digest.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    configs = {"world": load_config(study.world).to_dict(), "occ4d": load_config(study.occ4d).to_dict(),
               "bev": load_finetune_config(study.bev).to_dict()}
    digest.update(json.dumps(configs, sort_keys=True).encode())
    return digest.hexdigest()[:16]


def git_commit() -> str:
    """The checkout's commit (with "+changes" when its package sources differ from it), or "unknown"."""
    root = PACKAGE.parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "python", "csrc", "uno_ext"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+changes" if dirty else "")


def machine() -> str:
    """The machine in words: CPU model and usable cores, or the GPU."""
    if torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda})"
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {usable_cores()} cores"


def open_study(preset: str, out: Path, work: Path, device: str, deadline: Optional[float]) -> Context:
    """The study's context; ValueError when ``out`` or ``work`` holds a study of another preset or other code."""
    if preset not in STUDIES:
        raise ValueError(f"argument 'preset' must be one of {sorted(STUDIES)}, got {preset!r}")
    identity = {"preset": preset, "code_digest": code_digest(STUDIES[preset])}
    records = {}
    for folder in (out, work):
        path = folder / "study.json"
        if not path.exists():
            continue
        try:
            records[folder] = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is corrupt ({e}); remove the folder {folder} to make the study anew") from None
        theirs = {k: records[folder].get(k) for k in identity}
        if theirs != identity:
            raise ValueError(f"{folder} holds the study of preset {theirs['preset']!r} made by code "
                             f"{theirs['code_digest']} (commit {records[folder].get('commit')}); this is preset "
                             f"{preset!r} with code {identity['code_digest']}: give another --out/--work, or remove "
                             f"{folder} and run `uno reproduce --preset {preset}` to make it anew")
    record = records.get(out) or {**identity, "commit": git_commit(), "stages": {}}
    ctx = Context(preset, STUDIES[preset], out, work, device, deadline, record)
    save_record(ctx)
    return ctx


def save_record(ctx: Context) -> None:
    """Writes ``study.json`` into the study and work folders (atomically)."""
    for folder in (ctx.out, ctx.work):
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / "study.json.tmp"
        tmp.write_text(json.dumps(ctx.record, indent=2, sort_keys=True))
        tmp.replace(folder / "study.json")


def sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    return file_digest(path).split(":", 1)[1]


def _require(path: Path, stage: str, ctx: Context) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: stage '{stage}' makes it (`uno reproduce --preset "
                                f"{ctx.preset} --out {ctx.out} --stage {stage}`)")
    recorded = ctx.record["stages"].get(stage, {}).get("files", {}).get(path.relative_to(ctx.out).as_posix())
    if recorded is not None and recorded != sha256(path):
        raise ValueError(f"{path} is not the file stage '{stage}' wrote (sha256 differs from study.json): restore "
                         f"it (git checkout) or remove it and run `uno reproduce --stage {stage}` again")
    return path


def _add_wall(ctx: Context, stage: str, started: float, **facts) -> None:
    entry = ctx.record["stages"].setdefault(stage, {})
    entry.update(facts)
    entry["wall_s"] = round(entry.get("wall_s", 0.0) + time.time() - started, 1)
    save_record(ctx)


def _finish(ctx: Context, stage: str, started: float, files: List[Path], **facts) -> None:
    _add_wall(ctx, stage, started, **facts, machine=machine(), commit=git_commit(), done=True,
              files={p.relative_to(ctx.out).as_posix(): sha256(p) for p in files})


# ------------------------------------------------------------------------------------------------ configs

def world_config(ctx: Context, method: str, extra=()):
    """The training config of world model ``method`` (a key of ``WORLD_MODELS``) in the work folder."""
    overrides = [f"run.out_dir={ctx.work / 'pretrain' / method}", f"run.device={ctx.device}", *extra]
    if method == "4docc":
        return load_config(ctx.study.occ4d, overrides)
    return load_config(ctx.study.world, [f"loss.mode={LOSS_MODE[PRETRAIN[method]]}", *overrides])


def weights_path(ctx: Context, method: str) -> Path:
    """The committed bf16 weights of world model ``method``."""
    return ctx.out / "weights" / (f"{method}.pt" if method == "4docc" else f"{method}.safetensors")


# ------------------------------------------------------------------------------------------------ stages

def stage_data(ctx: Context) -> None:
    """Renders every synthetic log of the study into the sweep cache with all cores."""
    started = time.time()
    cfg = load_config(ctx.study.world, [])
    bev = load_finetune_config(ctx.study.bev, [])
    seed = cfg.run.seed
    logs = [(seed, int(cfg.data.options.get("logs", 1))),                                      # training
            (seed + VALIDATION_SEED_OFFSET, cfg.run.validation_logs),                        # world-model validation
            (seed + HELD_OUT_SEED_OFFSET, max(held_out_data(cfg).options.get("logs", 1), bev.bev.eval_logs)),
            (seed + BEV_VALIDATION_SEED_OFFSET, bev.bev.val_logs)]                           # BEV validation
    for first, count in logs:
        section = dataclasses.replace(cfg.data, options={**cfg.data.options, "logs": count},
                                      num_workers=usable_cores())
        build_dataset(section, first)
    _finish(ctx, "data", started, [])


def _snapshot(trainer, folder: Path) -> None:
    """A bf16 weights-only checkpoint of the trainer's model at its step (for the learning curve)."""
    write_slim(folder / f"step_{trainer.step:06d}.pt", trainer.model.state_dict(), trainer.step,
               trainer.cfg.to_dict(), bf16=True)


class StudyValidator:
    """Wraps the held-out objective: measures at each checkpoint step, keeps a bf16 snapshot at each doubling of
    steps, and stops the fit (after that checkpoint) once the study's deadline has passed."""

    def __init__(self, inner, snapshots: Path, ctx: Context):
        self.inner, self.snapshots, self.ctx = inner, snapshots, ctx

    def __call__(self, trainer, writer) -> bool:
        self.inner(trainer, writer)
        every = trainer.cfg.run.checkpoint_every
        multiple = trainer.step / every
        if trainer.step % every == 0 and multiple >= 1 and (int(multiple) & (int(multiple) - 1)) == 0 \
                or trainer.step >= trainer.cfg.optim.total_steps:
            _snapshot(trainer, self.snapshots)
        return self.ctx.paused

    def state_dict(self) -> dict:
        """The held-out objective's state (its history), saved in the training checkpoint."""
        return self.inner.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restores the held-out objective's state on resume."""
        self.inner.load_state_dict(state)


def slim(checkpoint: Path, out: Path, base: Optional[Path] = None) -> None:
    """``out``: the bf16 weights a training checkpoint (world model or BEV run) is evaluated with (a BEV run's best
    validation step), its config and step, the zip's entries deflated. With ``base`` (the world model weights file
    a frozen-encoder BEV run started from) only the tensors that differ from ``base``'s, and the base's file
    (relative to ``out``'s folder) and sha256: ``uno.loading.models.load_bev_model`` reads the two together."""
    state = load_checkpoint(checkpoint)
    best = (state.get("validator") or {}).get("best_model")
    model = best if best is not None else state["model"]
    if base is None:
        write_slim(out, model, state["step"], state["config"], bf16=True)
    else:
        model = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in model.items()}
        shared = frozen_base_weights(base)
        model = {k: v for k, v in model.items() if k not in shared or not torch.equal(v, shared[k].to(v.dtype))}
        save_checkpoint(out, {"model": model, "optimizer": {}, "scheduler": {}, "step": state["step"], "sampler": {},
                              "rng": {}, "config": state["config"],
                              "base": {"file": os.path.relpath(base, out.parent), "sha256": sha256(base)}})
    _deflate(out)


def _deflate(path: Path) -> None:
    """Rewrites the zip ``path`` (a ``torch.save`` file, its entries stored) with its entries deflated, which
    ``torch.load`` reads as before (bf16 weights shrink by about a quarter)."""
    deflated = path.with_name(path.name + ".deflating")
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(deflated, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        for info in source.infolist():
            z.writestr(zipfile.ZipInfo(info.filename, info.date_time), source.read(info.filename),
                       compress_type=zipfile.ZIP_DEFLATED)
    deflated.replace(path)


def stage_pretrain(ctx: Context, method: str) -> None:
    """Trains world model ``method`` (resumable), exports its bf16 weights into the study folder and draws its
    learning curve (held-out objective and a forecasting metric of each snapshot against steps)."""
    started = time.time()
    entry = _train_world(ctx, f"pretrain-{method}", method, world_config(ctx, method), weights_path(ctx, method),
                         WORLD_MODELS[method], started)
    if entry is not None:
        _finish(ctx, f"pretrain-{method}", started, entry.pop("files"), **entry)


def _train_world(ctx: Context, stage: str, method: str, cfg, out: Path, label: str, started: float):
    """Trains ``cfg`` (resumable) into ``out`` (bf16) with its curve in ``curves/``; returns the stage's record
    entry ({"files", steps, history, convergence, curve, config}), or None when paused by the deadline."""
    if cfg.run.validation_windows <= 0:
        raise ValueError(f"config {ctx.study.world}: run.validation_windows must be > 0 (the held-out objective)")
    trainer = build_trainer(cfg, resume=True)
    folder = Path(cfg.run.out_dir)
    trainer.validator = StudyValidator(trainer.validator, folder / "snapshots", ctx)
    if trainer.step < cfg.optim.total_steps:
        trainer.fit()
    if trainer.step < cfg.optim.total_steps:
        _add_wall(ctx, stage, started)
        print(f"paused at step {trainer.step} of {cfg.optim.total_steps} (--minutes); run again to go on")
        return None
    history = trainer.validator.inner.history
    out.parent.mkdir(parents=True, exist_ok=True)
    notes = {"study": f"uno reproduce --preset {ctx.preset}", "commit": git_commit(), "machine": machine()}
    if method == "4docc":
        slim(folder / "checkpoint.pt", out)
    else:
        export_weights(folder / "checkpoint.pt", out, notes, bf16=True)
    files = [out] + ([out.with_suffix(".txt")] if out.with_suffix(".txt").exists() else [])
    metric = score_snapshots(method, sorted((folder / "snapshots").glob("step_*.pt")), ctx.study.curve_windows,
                             ctx.device)
    curve = ctx.out / "curves" / f"{out.stem}.png"
    curve.parent.mkdir(parents=True, exist_ok=True)
    plot_curve(curve, label, history, metric, TOLERANCE)
    return {"files": files + [curve], "steps": trainer.step, "history": history,
            "change_over_last_doubling": change_over_last_doubling(history),
            "converged": converged(history, TOLERANCE), "tolerance": TOLERANCE, "curve_metric": metric,
            "config": cfg.to_dict()}


def _benchmark(ctx: Context, only: Optional[str]) -> Dict:
    baselines = {label: str(_require(weights_path(ctx, key), f"pretrain-{key}", ctx))
                 for key, label in PRETRAIN.items() if key != "uno"}
    uno_weights = _require(weights_path(ctx, "uno"), "pretrain-uno", ctx)
    work = ctx.work / "pointcloud"
    work.mkdir(parents=True, exist_ok=True)
    for committed in (ctx.out / "pointcloud").glob("renderer_*"):  # a fresh clone goes on with the committed heads
        if not (work / committed.name).exists():
            shutil.copy2(committed, work / committed.name)
    return run_benchmark(uno_weights, work, renderer=ctx.study.renderer,
                         renderer_steps=ctx.study.renderer_steps,
                         windows=ctx.study.windows, baseline_checkpoints=baselines, only=only,
                         renderer_minutes=ctx.minutes_left)


def stage_renderers(ctx: Context) -> None:
    """The learned renderers of UnO, Unbalanced UnO and Free-Space-Rendering, and the oracle floor's depths."""
    started = time.time()
    _benchmark(ctx, "renderers")
    _benchmark(ctx, "oracle")
    folder = ctx.out / "pointcloud"
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for path in sorted((ctx.work / "pointcloud").glob("renderer_*")):
        shutil.copy2(path, folder / path.name)
        files.append(folder / path.name)
    deadlines = [json.loads(p.read_text()).get("stopped") for p in folder.glob("renderer_*.json")]
    if "deadline" in deadlines:
        raise RuntimeError("a renderer stopped at the --minutes deadline, not by early stopping: give more minutes")
    _finish(ctx, "renderers", started, files)


def stage_pointcloud(ctx: Context) -> None:
    """Tables 1/3/6: every method on every ray of the held-out split, both protocols, paired intervals."""
    started = time.time()
    _benchmark(ctx, None)
    folder = ctx.out / "pointcloud"
    for name in ("results.json", "results.md"):
        shutil.copy2(ctx.work / "pointcloud" / name, folder / name)
    _finish(ctx, "pointcloud", started, [folder / "results.json", folder / "results.md"])


def stage_recall(ctx: Context) -> None:
    """Fig. 4: recall at precision 0.7 per class of every world model, 4D-Occ included."""
    started = time.time()
    named = {label: str(_require(weights_path(ctx, key), f"pretrain-{key}", ctx))
             for key, label in WORLD_MODELS.items()}
    cfg = RecallConfig(grid=ctx.study.recall_grid)
    run_recall(named, ctx.work / "recall", cfg, windows=ctx.study.windows, device=ctx.device)
    folder = ctx.out / "recall"
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for name in ("recall.json", "recall.md", "recall_per_class.png"):
        shutil.copy2(ctx.work / "recall" / name, folder / name)
        files.append(folder / name)
    _finish(ctx, "recall", started, files)


# The paper's delta (0.1 m) in voxels of its grid (0.15625 m): the occupied buffer behind each return spans 0.64
# of a BEV cell there, 0.13 of one at the cpu preset's 0.75 m.
PAPER_DELTA_PER_VOXEL = 0.1 / 0.15625


def _delta_variant(cfg) -> tuple:
    voxel = model_config(cfg.model).voxel_size
    delta = round(PAPER_DELTA_PER_VOXEL * voxel, 3)
    return ([f"loss.delta={delta}"], f"loss.delta={delta} (paper delta/voxel {PAPER_DELTA_PER_VOXEL:.2f} x voxel "
                                     f"{voxel:g} m), everything else as UnO's")


def _schedule_variant(cfg) -> tuple:
    steps, warmup = 2 * cfg.optim.total_steps, 2 * cfg.optim.warmup_steps
    return ([f"optim.total_steps={steps}", f"optim.warmup_steps={warmup}"],
            f"optim.total_steps={steps}, optim.warmup_steps={warmup} (twice UnO's schedule), everything else as UnO's")


# name: (variant label, the reason it tests, its config changes from UnO's config)
REASONS = {
    "delta": ("UnO, delta at the paper's delta/voxel",
              "delta is 0.1 m (the paper's value) but a far smaller part of a voxel than in the paper", _delta_variant),
    "schedule": ("UnO, twice the steps", "the training budget: every world model is still improving",
                 _schedule_variant),
}


def stage_reason(ctx: Context, name: str) -> None:
    """Tests one reason (``REASONS``) why a finding does not hold at this scale: UnO retrained with one change
    (everything else the same), its learned renderer, then scored on the same held-out windows and paired with the
    committed UnO, Free-Space-Rendering and Depth-Rendering (Tables 1/3) and with every committed world model in
    recall at precision 0.7 (Fig. 4)."""
    started = time.time()
    label, reason, variant_of = REASONS[name]
    committed = json.loads((ctx.out / "pointcloud" / "results.json").read_text())
    overrides, change = variant_of(world_config(ctx, "uno"))
    work = ctx.work / "reason" / name
    cfg = world_config(ctx, "uno", [*overrides, f"run.out_dir={work / 'pretrain'}"])
    weights = ctx.out / "weights" / f"uno_{name}.safetensors"
    entry = _train_world(ctx, f"reason-{name}", "uno", cfg, weights, label, started)
    if entry is None:
        return
    if (ctx.work / "pointcloud" / "oracle").exists() and not (work / "pointcloud" / "oracle").exists():
        shutil.copytree(ctx.work / "pointcloud" / "oracle", work / "pointcloud" / "oracle")  # the same split's floor
    run_benchmark(weights, work / "pointcloud", renderer=ctx.study.renderer, renderer_steps=ctx.study.renderer_steps,
                  windows=ctx.study.windows, renderer_minutes=ctx.minutes_left)
    scored = json.loads((work / "pointcloud" / "results.json").read_text())
    if scored["windows"] != committed["windows"]:
        raise RuntimeError(f"the variant was scored on windows {scored['windows']}, the committed tables on "
                           f"{committed['windows']}: the split differs")
    rows = {mode: {label: scored["protocols"][mode]["methods"]["UnO"],
                   **{m: committed["protocols"][mode]["methods"][m] for m in
                      ("UnO", "Free-Space-Rendering", "Depth-Rendering")}} for mode in scored["protocols"]}
    recall = run_recall({label: str(weights), **{model: str(weights_path(ctx, key))
                                                 for key, model in WORLD_MODELS.items()}},
                        work / "recall", RecallConfig(grid=ctx.study.recall_grid), windows=ctx.study.windows,
                        device=ctx.device)
    folder = ctx.out / "reasons" / name
    folder.mkdir(parents=True, exist_ok=True)
    for path in [work / "pointcloud" / "results.json", *(work / "pointcloud").glob("renderer_*"),
                 work / "recall" / "recall.json"]:
        shutil.copy2(path, folder / path.name)
        entry["files"].append(folder / path.name)
    record = {"reason": reason, "change": change, "variant": label, "split": committed["split"],
              "windows": committed["windows"],
              "averages": {mode: {m: r["average"] for m, r in methods.items()} for mode, methods in rows.items()},
              "bootstrap": paired_bootstrap(rows, reference=label),
              "recall": {model: recall["methods"][model]["recall"] for model in recall["methods"]},
              "recall_bootstrap": recall["bootstrap"]}
    path = folder / "summary.json"
    path.write_text(json.dumps(record, indent=2))
    entry["files"].append(path)
    _finish(ctx, f"reason-{name}", started, entry.pop("files"), **entry)


def _bev_work(ctx: Context) -> Path:
    """The BEV runs' folder, its ``pretrain/<method>/checkpoint.safetensors`` the committed world models."""
    work = ctx.work / "bev"
    for key in PRETRAIN:
        source = _require(weights_path(ctx, key), f"pretrain-{key}", ctx)
        target = work / "pretrain" / key / "checkpoint.safetensors"
        if not target.exists() or sha256(target) != sha256(source):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return work


def stage_bev(ctx: Context, method: str) -> None:
    """The BEV fine-tunes of ``method`` (a key of ``FINETUNE``, or "ablation") at every budget, to early stopping;
    their bf16 weights, training records and evaluations into the study folder."""
    started = time.time()
    work = _bev_work(ctx)
    args = SimpleNamespace(config=ctx.study.bev, override=[f"run.device={ctx.device}"], grid=None, windows=None,
                           window_stride=5)
    stage = "ablation" if method == "ablation" else "finetune"
    jobs = _jobs(stage, None if method == "ablation" else method, work, ctx.study.budgets)
    _stage_runs(jobs, args, {}, ctx.deadline)
    runs = [job[0] for job in jobs]
    if not all(any(r.glob("bev_eval_*.json")) for r in runs):
        _add_wall(ctx, f"bev-{method}", started)
        return
    files = []
    for run, pretrained, _, frozen, _ in jobs:
        summary = json.loads((run / "finetune.json").read_text())
        if not summary["early_stopped"]:
            raise RuntimeError(f"{run} ended at its step cap ({summary['last_step']}), not by early stopping: raise "
                               f"optim.total_steps in configs/bev/{ctx.study.bev}.yaml")
        target = ctx.out / "bev" / run.relative_to(work)
        target.mkdir(parents=True, exist_ok=True)
        for path in [run / "finetune.json", *run.glob("bev_eval_*.json")]:
            shutil.copy2(path, target / path.name)
            files.append(target / path.name)
        base = weights_path(ctx, pretrained.parent.name) if frozen else None  # the committed world model
        slim(run / "checkpoint.pt", target / "weights.pt", base)
        files.append(target / "weights.pt")
    _finish(ctx, f"bev-{method}", started, files)


def stage_report(ctx: Context) -> None:
    """The BEV tables from the committed runs, and the study's summary of every committed file."""
    started = time.time()
    bev_report(ctx.out / "bev")
    files = [ctx.out / "bev" / n for n in ("bev_results.json", "bev_results.md", "fig3_bev_map.png")]
    _finish(ctx, "report", started, files)


STAGES: List[tuple] = ([("data", stage_data, "data")]
                       + [(f"pretrain-{m}", lambda c, m=m: stage_pretrain(c, m), "pretrain") for m in WORLD_MODELS]
                       + [("renderers", stage_renderers, "renderers"), ("pointcloud", stage_pointcloud, "pointcloud"),
                          ("recall", stage_recall, "recall")]
                       + [(f"reason-{n}", lambda c, n=n: stage_reason(c, n), f"reason-{n}") for n in REASONS]
                       + [(f"bev-{m}", lambda c, m=m: stage_bev(c, m), "bev") for m in (*FINETUNE, "ablation")]
                       + [("report", stage_report, "report")])
STAGE_NAMES = [name for name, _, _ in STAGES]


def inputs(ctx: Context, stage: str) -> List[tuple]:
    """[(path, stage that writes it)] of the committed files ``stage`` reads."""
    world = [(weights_path(ctx, key), f"pretrain-{key}") for key in WORLD_MODELS]
    if stage in ("renderers", "pointcloud") or stage.startswith("bev-"):
        world = world[:len(PRETRAIN)]
    elif stage != "recall" and not stage.startswith("reason-"):
        world = []
    renderers = [(p, "renderers") for p in sorted((ctx.out / "pointcloud").glob("renderer_*.pt"))]
    tables = [(ctx.out / "pointcloud" / "results.json", "pointcloud")] if stage.startswith("reason-") else []
    return world + (renderers if stage == "pointcloud" else []) + tables


def _check_inputs(ctx: Context, stage: str) -> None:
    for path, maker in inputs(ctx, stage):
        _require(path, maker, ctx)


def done(ctx: Context, stage: str) -> bool:
    """Whether ``stage`` finished (its record says so and every file it wrote is there)."""
    entry = ctx.record["stages"].get(stage, {})
    return bool(entry.get("done")) and all((ctx.out / f).exists() for f in entry.get("files", {}))


def run_reproduce(preset: str, out, work, device: str = "auto", minutes: Optional[float] = None,
                  stage: Optional[str] = None, list_only: bool = False) -> Dict:
    """``uno reproduce``: every stage not done, in order (or the one named), with an overall progress bar and the
    estimated time left; returns ``study.json``'s record."""
    deadline = time.time() + 60 * minutes if minutes else None
    ctx = open_study(preset, Path(out), Path(work), device, deadline)
    if stage is not None and stage not in STAGE_NAMES:
        raise ValueError(f"argument 'stage' must be one of {STAGE_NAMES}, got {stage!r}")
    plan = [(name, run, kind) for name, run, kind in STAGES if (stage is None or name == stage)]
    if list_only:
        for name, _, kind in STAGES:
            print(f"{'done' if done(ctx, name) else '    '}  {name:<22} ~{ctx.study.minutes[kind]:g} min")
        return ctx.record
    todo = [(name, run, kind) for name, run, kind in plan if stage is not None or not done(ctx, name)]
    if todo:  # the first stage's inputs, before any work or progress bar; the later ones' as each starts
        _check_inputs(ctx, todo[0][0])
    total = sum(ctx.study.minutes[kind] for _, _, kind in todo)
    bar = tqdm(total=total, desc=f"study {preset}", unit="min", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} min "
               "estimated [{elapsed} elapsed]")
    for i, (name, run, kind) in enumerate(todo):
        left = sum(ctx.study.minutes[k] for _, _, k in todo[i:])
        tqdm.write(f"== stage {name} (about {ctx.study.minutes[kind]:g} min; about {left:g} min left in the study)")
        _check_inputs(ctx, name)
        run(ctx)
        if not done(ctx, name):
            tqdm.write(f"paused in stage {name}: run `uno reproduce --preset {preset}` again to go on")
            break
        bar.update(ctx.study.minutes[kind])
        if ctx.paused and i < len(todo) - 1:
            tqdm.write(f"paused after stage {name} (--minutes): run again to go on")
            break
    bar.close()
    return ctx.record
