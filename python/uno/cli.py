"""The ``uno`` command: one verb per job (``VERBS``), each parsing its arguments and calling one function.

    uno train --config small --out runs/mine optim.total_steps=2000 loss.n_pos=8192
    torchrun --nproc_per_node 8 --no-python uno train --config paper --resume
    uno demo --out runs/demo
    uno eval --checkpoint runs/demo/checkpoint.pt
    uno finetune --checkpoint runs/demo/checkpoint.pt --labels 100 --out runs/bev
    uno eval-bev --checkpoint runs/bev/checkpoint.pt
    uno forecast --checkpoint runs/demo/checkpoint.pt [--data /path/to/av2/val] --out runs/forecast
    uno export --checkpoint runs/demo/checkpoint.pt --out model.pt2
    uno weights --checkpoint runs/demo/checkpoint.pt --out uno_small.safetensors
    uno info --preset paper

Bad input prints one line, ``uno <verb>: error: <what>``, on stderr and exits with status 2 for a usage
error (an unknown option, config key or preset, a path that does not exist) and 1 for a failure (a
corrupt checkpoint, a folder that is not a log, a window too short). ``--debug`` or ``UNO_DEBUG=1`` prints
the traceback first. To add a verb, add an entry to ``VERBS``.
"""

import argparse
import dataclasses
import os
import sys
import traceback
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence

from uno.loading.registries import BEV_HEADS
from uno.model.config import PRESETS as MODEL_PRESETS
from uno.model.renderer import PRESETS as RENDERER_PRESETS


class UsageError(ValueError):
    """The command line asks for something that cannot be: exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (``uno <verb>: error: ...``), status 2."""

    def error(self, message: str):
        raise UsageError(message)


def _existing(path: str, what: str) -> Path:
    if not Path(path).exists():
        raise UsageError(f"argument '--{what}': '{path}' does not exist")
    return Path(path)


def _checkpoint(name_or_path: str) -> Path:
    """A checkpoint path, or the name of weights shipped with the package."""
    from uno.model.weights import resolve

    try:
        return resolve(name_or_path)
    except FileNotFoundError as e:
        raise UsageError(f"argument '--checkpoint': {e}") from e


def _config(name_or_path: str, overrides: Sequence[str]):
    """The training config, any problem with it a usage error."""
    from uno.loading.config import load_config

    try:
        return load_config(name_or_path, overrides)
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e)) from e


# ----------------------------------------------------------------------------------------------- verbs
# Each verb imports its job inside its function: the jobs are heavy (matplotlib, TensorBoard, SciPy, the
# evaluation code) and one run needs one of them.

def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="small", help="a shipped config name (paper, small) or a YAML path")
    p.add_argument("--out", help="output folder (sets run.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt if it exists")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="config overrides")


def train(args: argparse.Namespace) -> None:
    """Trains a config on this process, or on every process torchrun started."""
    from uno.train.build import build_trainer
    from uno.train.distributed import init_distributed, shutdown_distributed

    cfg = _config(args.config, list(args.overrides) + ([f"run.out_dir={args.out}"] if args.out else []))
    info = init_distributed(cfg.run.device)
    try:
        trainer = build_trainer(cfg, dist_info=info, resume=args.resume)
        if info.is_main:
            print(f"training '{args.config}' from step {trainer.step} to {cfg.optim.total_steps} on "
                  f"{info.world_size} x {info.device}; outputs in {cfg.run.out_dir}")
        trainer.fit()
    finally:
        shutdown_distributed(info)


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--steps", type=int, default=None, help="training steps of the CPU run (default: "
                                                            "uno.jobs.demo.DEMO_STEPS, 300)")
    p.add_argument("--reference", help="weights to score and draw beside this run (.safetensors or shipped name; "
                                       "default: the shipped GPU-trained uno_small)")
    p.add_argument("--no-reference", action="store_true", help="score and draw this run's CPU model alone")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="small-config overrides")


def demo(args: argparse.Namespace) -> None:
    """The main job: synthetic logs -> train the small preset -> checkpoint, logs, pictures, score."""
    from uno.jobs.demo import run_demo

    extra = [f"optim.total_steps={args.steps}"] if args.steps else []
    _config("small", [f"run.out_dir={args.out}", *extra, *args.overrides])  # a bad override is a usage error
    from uno.jobs.demo import default_reference

    if args.reference and args.no_reference:
        raise UsageError("arguments '--reference' and '--no-reference' exclude each other")
    reference = None if args.no_reference else args.reference or default_reference()
    if reference:
        _checkpoint(reference)
    run_demo(args.out, steps=args.steps, overrides=args.overrides, reference=reference)


BASELINE_FLAGS = {"unbalanced": "Unbalanced UnO", "free-space": "Free-Space-Rendering",
                  "depth-rendering": "Depth-Rendering"}


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="the UnO to score: a training checkpoint, a .safetensors "
                                                       "weights file or the name of shipped weights (uno_small)")
    p.add_argument("--out", default="runs/eval", help="output folder; a run into the same folder reuses its "
                   "saved oracle depths, renderers and scored windows")
    p.add_argument("--renderer", choices=sorted(RENDERER_PRESETS), help="renderer preset (default: the model's)")
    p.add_argument("--renderer-steps", type=int, help="most renderer steps (default: the preset's; early "
                                                       "stopping on held-out training windows picks the step)")
    p.add_argument("--renderer-minutes", type=float, help="stop the renderers' training after this many minutes "
                                                          "with their best weights so far (named in the results)")
    p.add_argument("--windows", type=int, help="quick option: this many of the non-overlapping held-out "
                                               "windows (default: all of them)")
    p.add_argument("--ray-stride", type=int, default=1, help="quick option: score every n-th ray of each sweep "
                                                              "(default: all)")
    p.add_argument("--rays", choices=("all", "challenge"), default="all",
                   help="rays scored: all of each horizon's sweep, or the AV2 challenge's 20%% subset of each "
                        "sweep (every 5th return, as its evalkit takes it)")
    p.add_argument("--horizons", help="comma-separated horizons in s (default: the dataset's, e.g. AV2 "
                                      "0.6,1.2,1.8,2.4,3.0)")
    p.add_argument("--held-out-seed", type=int, help="synthetic: seed of the first held-out log (default: "
                                                     "the training seed + 10000)")
    p.add_argument("--mode", default="both", choices=("both", "4d-occ", "evalkit"),
                   help="scoring protocol: 4d-occ (Table 1 shape), evalkit (Table 3 shape) or both")
    p.add_argument("--eval-root", help="AV2/KITTI/nuScenes split folder to evaluate (real data)")
    p.add_argument("--unbalanced", help="checkpoint of an Unbalanced UnO (loss.mode=unbalanced)")
    p.add_argument("--free-space", help="checkpoint of a Free-Space-Rendering world model")
    p.add_argument("--depth-rendering", help="checkpoint of a Depth-Rendering world model")
    p.add_argument("--train-baselines", action="store_true", help="train the baselines not given")
    p.add_argument("--train-only", action="append", default=[], choices=sorted(BASELINE_FLAGS),
                   help="train this baseline into --out, then stop (repeatable; a run in parts)")
    p.add_argument("--only", choices=("oracle", "renderers"),
                   help="do this part into --out, then stop; a later run reuses it: oracle = march the synthetic "
                        "world's floor (CPU), renderers = train the learned renderers")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="checkpoint config overrides")


def evaluate(args: argparse.Namespace) -> None:
    """Point cloud forecasting benchmark: renderer, baselines, paper-shaped tables (uno.jobs.benchmark)."""
    from uno.eval.forecast import CHALLENGE_RAY_STRIDE
    from uno.eval.pointcloud_metrics import MODES
    from uno.jobs.world_models import run_eval

    _checkpoint(args.checkpoint)
    for flag in ("unbalanced", "free_space", "depth_rendering", "eval_root"):
        if getattr(args, flag):
            _existing(getattr(args, flag), flag.replace("_", "-"))
    given = {"Unbalanced UnO": args.unbalanced, "Free-Space-Rendering": args.free_space,
             "Depth-Rendering": args.depth_rendering}
    horizons = [float(h) for h in args.horizons.split(",")] if args.horizons else None
    if args.rays == "challenge" and args.ray_stride != 1:
        raise UsageError(f"argument '--rays': 'challenge' already scores every {CHALLENGE_RAY_STRIDE}th ray of "
                         "each sweep; drop --ray-stride")
    ray_stride = CHALLENGE_RAY_STRIDE if args.rays == "challenge" else args.ray_stride
    run_eval(args.checkpoint, args.out, args.overrides, baseline_checkpoints=given,
             train_baselines=args.train_baselines, train_only=[BASELINE_FLAGS[n] for n in args.train_only],
             renderer=args.renderer, renderer_steps=args.renderer_steps, windows=args.windows, ray_stride=ray_stride,
             modes=MODES if args.mode == "both" else (args.mode,), eval_root=args.eval_root,
             held_out_seed=args.held_out_seed, horizons=horizons, only=args.only,
             renderer_minutes=args.renderer_minutes)


def _finetune_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="the UnO to fine-tune: a uno train checkpoint, a .safetensors weights file "
                                        "or the name of shipped weights (uno_small); not for --head implicito/mp3")
    p.add_argument("--labels", required=True, help="label budget: number of labelled frames, or 'all'")
    p.add_argument("--out", required=True, help="output folder (sets run.out_dir)")
    p.add_argument("--frozen", action="store_true", help="freeze the LiDAR encoder (the paper's 'UnO frozen')")
    p.add_argument("--head", choices=BEV_HEADS.names(), help="bev (UnO + psi, default), implicito, mp3")
    p.add_argument("--config", help="fine-tuning config name (small, paper) or YAML path (default: the "
                                    "checkpoint's model preset)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt if it exists")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="config overrides")


def finetune(args: argparse.Namespace) -> None:
    """BEV semantic occupancy: fine-tunes UnO (or trains ImplicitO / MP3) on a label budget."""
    from uno.train.bev import finetune_overrides, run_finetune
    from uno.train.distributed import init_distributed, shutdown_distributed

    if args.checkpoint:
        _checkpoint(args.checkpoint)
    try:
        overrides = finetune_overrides(args.out, args.labels, args.frozen, args.head) + list(args.overrides)
    except ValueError as e:
        raise UsageError(str(e)) from e
    info = init_distributed("auto")
    try:
        run_finetune(args.checkpoint, args.config, overrides, resume=args.resume, dist_info=info)
    finally:
        shutdown_distributed(info)


def _eval_bev_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="<out>/checkpoint.pt of uno finetune")
    p.add_argument("--out", help="output folder (default: the checkpoint's folder)")
    p.add_argument("--grid", choices=("main", "supplementary", "small"), help="evaluation grid (default: the "
                                                                             "config's bev.eval_grid)")
    p.add_argument("--windows", type=int, help="evaluate this many held-out windows, spread evenly")
    p.add_argument("--window-stride", type=int, default=10, help="evaluate every n-th held-out window")
    p.add_argument("--eval-root", help="labelled AV2 split to evaluate (real data)")
    p.add_argument("--held-out-seed", type=int, help="synthetic: seed of the first held-out log (default: "
                                                     "the training seed + 10000)")


def eval_bev(args: argparse.Namespace) -> None:
    """BEV semantic occupancy of a `uno finetune` checkpoint: mAP and Soft-IoU, tables and pictures."""
    from uno.jobs.eval_bev import run_eval_bev

    _existing(args.checkpoint, "checkpoint")
    if args.eval_root:
        _existing(args.eval_root, "eval-root")
    run_eval_bev(args.checkpoint, args.out, grid=args.grid, windows=args.windows,
                 window_stride=args.window_stride, eval_root=args.eval_root, held_out_seed=args.held_out_seed)


def _bev_study_arguments(p: argparse.ArgumentParser) -> None:
    from uno.jobs.bev_results import BUDGETS

    p.add_argument("stage", choices=("next", "pretrain", "finetune", "ablation", "report"))
    p.add_argument("method", nargs="?", help="pretrain: uno | unbalanced | fsr | dr; finetune: uno | "
                                             "uno_frozen | implicito | mp3; ablation (optional): one "
                                             "pre-training procedure")
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--pretrain-config", default="small", help="world-model config of `uno train` (pretrain)")
    p.add_argument("--pretrain-override", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--config", default=None, help="fine-tuning config (default: the world model's preset)")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE", help="fine-tuning override")
    p.add_argument("--budgets", default=",".join(BUDGETS), help="comma-separated label budgets (finetune)")
    p.add_argument("--grid", default=None, help="evaluation grid (default: the config's bev.eval_grid)")
    p.add_argument("--windows", type=int, default=None, help="held-out windows evaluated (default: all at stride)")
    p.add_argument("--window-stride", type=int, default=5, help="evaluate every n-th held-out window")
    p.add_argument("--minutes", type=float, default=None, help="pause cleanly after this many minutes")


def bev_study(args: argparse.Namespace) -> None:
    """Fig. 3 and Table 2's BEV columns in resumable stages (uno.jobs.bev_results)."""
    from uno.jobs.bev_results import FINETUNE, PRETRAIN, run_bev_study

    choices = {"pretrain": PRETRAIN, "finetune": FINETUNE}.get(args.stage)
    if choices is not None and args.method not in choices:
        raise UsageError(f"{args.stage} needs a method: one of {sorted(choices)}")
    if args.stage == "ablation" and args.method is not None and args.method not in PRETRAIN:
        raise UsageError(f"ablation's method must be one of {sorted(PRETRAIN)}, got {args.method!r}")
    run_bev_study(args)


def _eval_recall_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", action="append", required=True, metavar="NAME=PATH",
                   help="a named world model (UnO, Unbalanced UnO, ..., 4D-Occ): a training checkpoint, a "
                        ".safetensors weights file or a shipped name; repeat")
    p.add_argument("--out", default="runs/eval_recall", help="output folder")
    p.add_argument("--windows", type=int, help="quick option: this many of the non-overlapping held-out windows "
                                               "(default: all of them)")
    p.add_argument("--eval-root", help="AV2/KITTI/nuScenes split folder to evaluate (real data)")
    p.add_argument("--times", type=float, nargs="+", default=[0.6, 1.2, 1.8, 2.4, 3.0],
                   help="evaluation times, s after the newest history sweep")
    p.add_argument("--extent", type=float, default=80.0, help="side of the evaluated square, m")
    p.add_argument("--voxel", type=float, default=0.2, help="point grid spacing, m")
    p.add_argument("--z-range", type=float, nargs=2, default=[0.0, 3.0], help="z range, m")
    p.add_argument("--precision", type=float, default=0.7, help="precision the threshold must reach")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--held-out-seed", type=int, help="synthetic: seed of the first held-out log (default: "
                                                     "the training seed + 10000)")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="checkpoint config overrides")


def eval_recall(args: argparse.Namespace) -> None:
    """Geometric 4D occupancy: recall at precision 0.7 per class (uno.jobs.recall)."""
    from uno.eval.recall import RecallConfig
    from uno.eval.visibility import EvalGrid
    from uno.jobs.recall import run_recall

    named = {}
    for item in args.checkpoint:
        name, sep, path = item.rpartition("=")
        if not sep or not name:
            raise UsageError(f"argument '--checkpoint' must be NAME=PATH, got {item!r}")
        _checkpoint(path)
        named[name] = path
    if args.eval_root:
        _existing(args.eval_root, "eval-root")
    grid = EvalGrid(extent=args.extent, voxel=args.voxel, z_range=tuple(args.z_range))
    cfg = RecallConfig(times=tuple(args.times), grid=grid, precision=args.precision)
    run_recall(named, args.out, cfg, windows=args.windows, eval_root=args.eval_root,
               overrides=args.overrides, device=args.device, held_out_seed=args.held_out_seed)


def _forecast_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="a training checkpoint, a .safetensors weights file or the name of shipped weights")
    p.add_argument("--data", help="an AV2, KITTI or nuScenes root, split or log folder (default: held-out "
                                  "synthetic logs)")
    p.add_argument("--out", default="runs/forecast", help="output folder")
    p.add_argument("--windows", type=int, default=4, help="windows forecast (spread evenly over the data)")
    p.add_argument("--times", type=_floats, help="forecast times in seconds, comma-separated (default: the "
                                                 "dataset's horizons: AV2 and KITTI 0.6 ... 3.0 s, nuScenes and "
                                                 "synthetic 0.5 ... 3.0 s)")
    p.add_argument("--resolution", type=float,
                   help="BEV cell side in metres (default: two voxels of the model's BEV grid)")
    p.add_argument("--height", type=_floats, default=(0.25, 2.0), help="BEV height band low,high in metres")
    p.add_argument("--renderer", help="a learned renderer's state dict (uno eval's renderer_uno.pt); "
                                      "default: the depth where occupancy first exceeds --tau")
    p.add_argument("--tau", type=float, default=0.5, help="threshold of the default depth read-out")
    p.add_argument("--ray-stride", type=int, default=10, help="forecast every n-th ray of a recorded sweep")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--seed", type=int, default=0, help="held-out synthetic log seed (offset)")


def forecast(args: argparse.Namespace) -> None:
    """Forecasts of a trained model on a user's logs: BEV occupancy (PNG, GIF, .npz) and point clouds
    (AV2 challenge JSON, .npz) per window (uno.jobs.forecast)."""
    from uno.jobs.forecast import ForecastOptions, run_forecast

    _checkpoint(args.checkpoint)
    if args.data:
        _existing(args.data, "data")
    if len(args.height) != 2 or not args.height[0] <= args.height[1]:
        raise UsageError(f"argument '--height' must be low,high in metres, got {args.height}")
    if args.times is not None and not all(t > 0 for t in args.times):
        raise UsageError(f"argument '--times' must be seconds after the newest sweep (> 0), got {args.times}")
    for flag in ("windows", "ray_stride"):
        if getattr(args, flag) < 1:
            raise UsageError(f"argument '--{flag.replace('_', '-')}' must be >= 1, got {getattr(args, flag)}")
    options = ForecastOptions(windows=args.windows, times=args.times, resolution=args.resolution,
                              height=tuple(args.height), renderer=args.renderer, tau=args.tau,
                              device=args.device, seed=args.seed, ray_stride=args.ray_stride)
    run_forecast(args.checkpoint, args.data, args.out, options)


def _export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="a training checkpoint, a .safetensors weights file or the name of shipped weights")
    p.add_argument("--out", default="model.pt2", help="output .pt2 file")
    p.add_argument("--device", default="cpu", help="device the program is traced for (cpu or cuda)")
    p.add_argument("--aoti", action="store_true", help="also compile an AOTInductor package (<out>.aoti.pt2) "
                                                       "that a C++ host loads")


def export(args: argparse.Namespace) -> None:
    """torch.export of encode + decode, the torch.ops.uno ops inside (uno.jobs.export)."""
    from uno.jobs.export import run_export

    _checkpoint(args.checkpoint)
    run_export(args.checkpoint, args.out, device=args.device, aoti=args.aoti)


def _weights_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a training checkpoint, a .safetensors weights file or the "
                                                       "name of shipped weights")
    p.add_argument("--out", required=True, help="output .safetensors file (a .txt with its provenance beside it), or "
                                                ".pt: an evaluation checkpoint (weights, config, no optimizer)")
    p.add_argument("--bf16", action="store_true", help="store floating-point weights in bfloat16 (half the size)")
    p.add_argument("--note", action="append", default=[], metavar="key=value",
                   help="provenance to record (command, commit, card, wall time...); repeatable")


def weights(args: argparse.Namespace) -> None:
    """A training checkpoint -> a weights-only safetensors file and its provenance text (uno.jobs.weights)."""
    from uno.jobs.weights import export_weights, slim_checkpoint

    _checkpoint(args.checkpoint)
    if args.out.endswith(".pt"):
        if args.note:
            raise UsageError("argument '--note' is for .safetensors weights; an evaluation checkpoint (.pt) has none")
        slim_checkpoint(args.checkpoint, args.out, bf16=args.bf16)
        return
    if not args.out.endswith(".safetensors"):
        raise UsageError(f"argument '--out' must end in .safetensors or .pt, got '{args.out}'")
    notes = {}
    for item in args.note:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"argument '--note' must look like key=value, got '{item}'")
        notes[key] = value
    export_weights(args.checkpoint, args.out, notes, bf16=args.bf16)


def _reproduce_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="the study's preset: cpu (two CPU cores; each stage's minutes in "
                                                   "docs/results/synthetic_cpu) or medium (one GPU)")
    p.add_argument("--out", help="study folder (default: docs/results/synthetic_<preset>)")
    p.add_argument("--work", help="work folder: checkpoints and caches (default: runs/synthetic_<preset>)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--stage", help="run this stage only (see --list)")
    p.add_argument("--minutes", type=float, help="pause cleanly after this many minutes; run again to go on")
    p.add_argument("--list", action="store_true", help="list the stages, done or not, and stop")


def reproduce(args: argparse.Namespace) -> None:
    """The whole study on the synthetic world, stage by stage, resumable (uno.jobs.reproduce)."""
    from uno.jobs.reproduce import run_reproduce

    run_reproduce(args.preset, args.out or f"docs/results/synthetic_{args.preset}",
                  args.work or f"runs/synthetic_{args.preset}", device=args.device, minutes=args.minutes,
                  stage=args.stage, list_only=args.list)


def _info_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", choices=sorted(MODEL_PRESETS),
                   help="model preset whose parameters to count")


def info(args: argparse.Namespace) -> None:
    """Versions, the native ops and the devices they were built for, and a preset's parameter counts."""
    import torch

    import uno_ext
    from uno.model import summary

    build = uno_ext.build_info()
    print(f"uno {uno_ext.__version__}  torch {torch.__version__} (native library built against torch "
          f"{build['torch']}, CUDA kernels: {'yes' if build['with_cuda'] else 'no'})")
    print("devices visible now: cpu" + "".join(f", cuda:{i} ({torch.cuda.get_device_name(i)})"
                                               for i in range(torch.cuda.device_count())))
    print("native ops (torch.ops.uno) and the devices they have kernels for:")
    for op, devices in build["ops"].items():
        print(f"  {op:28s} {', '.join(devices) or '-'}")
    summary.print_summary(args.preset)


def _floats(text: str):
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got '{text}'") from None


@dataclasses.dataclass(frozen=True)
class Verb:
    """One ``uno`` verb: its help line, what adds its arguments, and what runs it."""

    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], None]


VERBS: Dict[str, Verb] = {
    "train": Verb("train a world model (torchrun-aware)", _train_arguments, train),
    "demo": Verb("synthetic logs -> train the small preset -> pictures and a score", _demo_arguments, demo),
    "eval": Verb("point cloud forecasting: UnO and the baselines -> results.md/json", _eval_arguments, evaluate),
    "finetune": Verb("BEV semantic occupancy: fine-tune UnO / train ImplicitO, MP3 on labels", _finetune_arguments,
                     finetune),
    "eval-bev": Verb("BEV semantic occupancy mAP / Soft-IoU of a uno finetune checkpoint", _eval_bev_arguments,
                     eval_bev),
    "bev-study": Verb("Fig. 3 and Table 2's BEV columns: pre-train, fine-tune, report (resumable stages)",
                      _bev_study_arguments, bev_study),
    "eval-recall": Verb("geometric 4D occupancy: recall at precision 0.7 per class", _eval_recall_arguments,
                        eval_recall),
    "forecast": Verb("BEV occupancy and point cloud forecasts of a trained model on your logs",
                     _forecast_arguments, forecast),
    "export": Verb("torch.export program (.pt2) of encode + decode with the uno ops", _export_arguments, export),
    "weights": Verb("training checkpoint -> weights-only .safetensors + provenance .txt", _weights_arguments,
                    weights),
    "reproduce": Verb("the whole study: every finding of the paper on the synthetic world (resumable stages)",
                      _reproduce_arguments, reproduce),
    "info": Verb("versions, native ops and devices, parameter counts", _info_arguments, info),
}


# ------------------------------------------------------------------------------------------------ face

def parser() -> argparse.ArgumentParser:
    """The ``uno`` argument parser: one subcommand per entry of ``VERBS``, its ``func`` the verb's run."""
    p = _Parser(prog="uno", description="UnO: unsupervised 4D occupancy world model")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error (or UNO_DEBUG=1)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="{" + ",".join(VERBS) + "}")
    for name, verb in VERBS.items():
        v = sub.add_parser(name, help=verb.help, description=verb.help)
        v.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        verb.arguments(v)
        v.set_defaults(func=verb.run)
    return p


def _verb_of(argv: Sequence[str]) -> Optional[str]:
    return next((a for a in argv if a in VERBS), None)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """Runs one verb. On bad input prints ``uno <verb>: error: ...`` and raises SystemExit(2) for a usage
    error, SystemExit(1) for a failure."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("UNO_DEBUG", "") not in ("", "0")
    prog = "uno" + (f" {_verb_of(argv)}" if _verb_of(argv) else "")
    try:
        args = parser().parse_args(argv)
        args.func(args)
    except SystemExit:
        raise  # --help
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:  # noqa: BLE001 - the face of the program: every error becomes one line
        if debug:
            traceback.print_exc()
        message = " ".join(str(e).split()) or type(e).__name__
        hint = "" if debug or isinstance(e, UsageError) else " (--debug shows the traceback)"
        print(f"{prog}: error: {message}{hint}", file=sys.stderr)
        raise SystemExit(2 if isinstance(e, UsageError) else 1) from None
