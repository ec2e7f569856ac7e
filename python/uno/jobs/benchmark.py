"""``uno eval``: the point cloud forecasting benchmark of a trained UnO and the paper's baselines.

From a trained UnO (a training checkpoint or a weights file): trains the learned renderer on the training
windows (UnO frozen; early stopping on held-out training windows), takes the baseline world models given
(``uno eval --train-baselines`` trains them first on the same data and schedule: ``uno.jobs.world_models``),
predicts every held-out window once per method, scores those depths at the dataset's horizons in each protocol
(by default both: ``4d-occ`` for the Table 1 shape, ``evalkit`` for the Table 3 shape), with paired bootstrap
intervals against UnO, and writes ``results.md`` / ``results.json``.

Split: by default every non-overlapping window of the held-out logs and every ray of each horizon's sweep;
``ray_stride=CHALLENGE_RAY_STRIDE`` (``uno eval --rays challenge``) scores the AV2 challenge's 20% subset of
each sweep instead; ``windows`` / ``ray_stride`` are quick options, named in the tables' header when used.
The synthetic world's held-out logs use seeds ``held_out_seed``, ``held_out_seed + 1``, ... (default: the
training seed + 10 000, which no training log uses); for AV2, KITTI or nuScenes, ``eval_root`` names the split
folder evaluated (the checkpoint's ``data.root`` stays the training windows the renderer learns from).
"""

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch
from tqdm import tqdm

from uno.data.rays import horizon_rays, sweep_period_s
from uno.data.windows import EVAL_HORIZONS_S
from uno.eval import baselines
from uno.eval.av2_challenge import ChallengeFrame
from uno.eval.forecast import (
    CHALLENGE_RAY_STRIDE,
    WindowStore,
    evaluate_forecasts,
    frame_rays,
    held_out_windows,
    paired_bootstrap,
    write_results,
)
from uno.eval.pointcloud_metrics import MODES
from uno.eval.ray_training import fit_renderers
from uno.jobs.common import BASELINES, RAYTRACING_VOXEL, held_out_data, with_overrides
from uno.jobs.common import held_out_seed as held_out_seed_of
from uno.loading.build import build_dataset
from uno.loading.config import TrainConfig
from uno.loading.device import pick_device
from uno.loading.models import load_world_model
from uno.model.renderer import RendererConfig, RenderHead

THRESHOLDS = (0.5, 0.8, 0.9, 0.95)
ONLY = ("oracle", "renderers")  # the parts run_benchmark(only=...) can do alone


def check_same_setup(name: str, checkpoint, cfg: TrainConfig, other: TrainConfig) -> None:
    """Raises ValueError naming ``checkpoint`` when its config ``other`` has another model preset or data than
    ``cfg`` (a world model of another preset, or trained on other data, cannot be compared on this benchmark)."""
    for section, key in (("model", "preset"), ("model", "overrides"), ("data", "dataset"), ("data", "options")):
        mine, theirs = getattr(getattr(cfg, section), key), getattr(getattr(other, section), key)
        if mine != theirs:
            raise ValueError(f"{name} checkpoint {checkpoint}: its {section}.{key} is {theirs!r}, the UnO "
                             f"checkpoint's is {mine!r}; evaluate world models of one preset and data")


def file_digest(path) -> str:
    """"sha256:<hex>" of a file's bytes: what a saved renderer records of its world model's checkpoint."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return f"sha256:{digest.hexdigest()}"


def module_digest(module: torch.nn.Module) -> str:
    """"sha256:<hex>" of a module's parameters and buffers (names, dtypes, shapes, bytes): the identity of
    the weights a method scores with, wherever they were loaded from."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return f"sha256:{digest.hexdigest()}"


def _renderers(models: Dict[str, tuple], rcfg: RendererConfig, cfg: TrainConfig, out: Path, device, train_set,
               horizons, steps: Optional[int], progress: bool, minutes: Optional[float] = None) -> Dict[str, tuple]:
    """The learned renderer of each {name: (world model, its checkpoint path)}: {name: (head, fit record)}.

    A head is read back from ``renderer_<name>.pt`` + ``.json`` in ``out`` when a previous run saved it for
    the same checkpoint (its bytes' digest: a copy elsewhere counts as the same), renderer config and step cap
    (so a run cut short, or run in parts on other machines, goes on with its renderers); the others are
    trained together (``fit_renderers``: early stopping, each window loaded once for all; with ``minutes``,
    stopped with their best weights so far once that long has passed, "deadline" in their record) and saved
    there."""
    config = json.loads(json.dumps(dataclasses.asdict(rcfg)))  # as a JSON record reads back (lists)
    done, pending = {}, {}
    for name, (model, source) in models.items():
        slug = name.replace(" ", "_").replace("-", "_").lower()
        weights, record = out / f"renderer_{slug}.pt", out / f"renderer_{slug}.json"
        source = file_digest(source)
        head = RenderHead(rcfg)
        if weights.exists() and record.exists():
            fit = json.loads(record.read_text())
            if (fit.get("renderer"), fit.get("steps_cap"), fit.get("world_model")) == (config, steps, source):
                head.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
                print(f"renderer of {name}: reusing {weights} (step {fit['chosen_step']})", flush=True)
                done[name] = (head.to(device).eval(), fit)
                continue
        pending[name] = (model, head, weights, record, source)
    if pending:
        torch.manual_seed(cfg.run.seed)
        for _, head, *_ in pending.values():  # initialised in the seeded order
            head.load_state_dict(RenderHead(rcfg).state_dict())
        fits = fit_renderers({n: (m, h) for n, (m, h, *_) in pending.items()}, train_set, device, steps=steps,
                             seed=cfg.run.seed, horizons=horizons, period_s=sweep_period_s(train_set),
                             workers=cfg.data.num_workers, progress=progress,
                             deadline=None if minutes is None else time.time() + 60 * minutes)
        for name, (model, head, weights, record, source) in pending.items():
            fit = {**{k: v for k, v in fits[name].items() if k != "losses"}, "renderer": config, "steps_cap": steps,
                   "world_model": source}
            print(f"renderer of {name}: step {fit['chosen_step']} of {fit['steps']} chosen (held-out L1 "
                  f"{fit['best_val']:.3f} m, stopped by {fit['stopped']})", flush=True)
            torch.save(head.state_dict(), weights)
            record.write_text(json.dumps(fit, indent=2))
            done[name] = (head, fit)
    return done


def _held_out(cfg: TrainConfig, eval_root: Optional[str], held_out_seed: Optional[int]):
    seed = held_out_seed_of(cfg, held_out_seed)
    if cfg.data.dataset == "synthetic":
        held_out = build_dataset(held_out_data(cfg), seed)
        return held_out, f"synthetic held-out logs (seeds {seed}-{seed + len(held_out.logs) - 1})"
    if not eval_root:
        raise ValueError(f"argument 'eval_root' must name the {cfg.data.dataset} split to evaluate")
    return build_dataset(dataclasses.replace(cfg.data, root=eval_root), cfg.run.seed), \
        f"{cfg.data.dataset} at {eval_root}"


def run_benchmark(checkpoint, out_dir, overrides: Sequence[str] = (), renderer: Optional[str] = None,
                  renderer_steps: Optional[int] = None, windows: Optional[int] = None, ray_stride: int = 1,
                  modes: Sequence[str] = MODES, baseline_checkpoints: Optional[Dict[str, str]] = None,
                  eval_root: Optional[str] = None,
                  held_out_seed: Optional[int] = None, horizons: Optional[Sequence[float]] = None,
                  only: Optional[str] = None, renderer_minutes: Optional[float] = None,
                  progress: bool = True) -> Dict:
    """Runs the benchmark; returns {mode: {method: summary}} (see ``forecast.evaluate_forecasts``).

    ``renderer`` is a ``RendererConfig`` preset name, by default the checkpoint's model preset;
    ``renderer_steps`` caps the renderer's steps (default: its ``max_steps``; early stopping picks the step),
    ``renderer_minutes`` their training time (a run that must end by then; the record says "deadline").
    ``horizons`` (s) default to the dataset's (``EVAL_HORIZONS_S``); ``baseline_checkpoints`` {name: path}
    names the baselines' world models (``uno.jobs.world_models`` trains them). ``only`` (one of ``ONLY``)
    does one part into ``out_dir`` and stops: "oracle" marches the oracle floor of the split into
    ``out_dir/oracle`` (no GPU needed), "renderers" trains the learned renderers; a later full run reuses both.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = load_world_model(checkpoint)  # each world model file is read once, here
    cfg = with_overrides(world.config, overrides, checkpoint)
    given = {k: v for k, v in (baseline_checkpoints or {}).items() if v}
    baseline_worlds = {name: load_world_model(path) for name, path in given.items()}
    for name, path in given.items():
        check_same_setup(name, path, cfg, baseline_worlds[name].config)
    if only is not None and only not in ONLY:
        raise ValueError(f"argument 'only' must be one of {ONLY} or None, got {only!r}")
    device = pick_device(cfg.run.device)
    rcfg = RendererConfig.preset(renderer or cfg.model.preset)
    horizons = tuple(horizons or EVAL_HORIZONS_S[cfg.data.dataset])
    train_set = build_dataset(cfg.data, cfg.run.seed)
    held_out, split = _held_out(cfg, eval_root, held_out_seed)
    data_key = json.dumps([cfg.data.dataset, cfg.data.root, cfg.data.options, split], sort_keys=True, default=str)
    period = sweep_period_s(held_out)
    for name, data in (("held-out", held_out), ("training", train_set)):  # fail before any training
        if len(data) == 0:
            raise ValueError(f"the {name} data has no complete window")
        horizon_rays(data[0], "cpu", horizons, period, f"{name} window 0")

    indices, how = held_out_windows(held_out, windows)
    rays = {1: "every ray of each horizon's sweep",
            CHALLENGE_RAY_STRIDE: f"the AV2 challenge's 20% subset of each horizon's sweep (every "
                                  f"{CHALLENGE_RAY_STRIDE}th return in the sweep's order, as the challenge's "
                                  f"evalkit takes it)"}.get(
        ray_stride, f"every {ray_stride}th ray of each horizon's sweep (quick option --ray-stride)")
    split += (f"; {how}: {len(indices)} of {len(held_out)} windows; {rays}; horizons "
              f"{', '.join(f'{h:g}' for h in horizons)} s ({len(horizons)} per window, "
              f"{len(indices) * len(horizons)} frames), sweep nearest each within {period / 2:.3f} s")
    print(f"evaluating on {split}; protocols: {', '.join(modes)}", flush=True)

    oracle = (baselines.OracleOccupancy(held_out.occupancy, rcfg, cache_dir=out / "oracle", data_key=data_key)
              if hasattr(held_out, "occupancy") else None)
    if only == "oracle":
        if oracle is None:
            raise ValueError(f"argument 'only': the oracle needs data with an exact occupancy (the synthetic "
                             f"world), not {cfg.data.dataset}")
        for index in tqdm(indices, desc="oracle windows", unit="window", disable=not progress):
            sample = held_out[index]
            oracle(sample, frame_rays(sample, device, horizons, period, ray_stride, f"window {index}")[0])
        print(f"oracle depths of {len(indices)} windows in {out / 'oracle'} ({oracle.reused} of them there already)")
        return {}
    uno = world.model.to(device)
    world_models = {"UnO": uno, **{name: baseline_worlds[name].model.to(device) for name in BASELINES
                                   if name in given}}

    methods, renderer_fits = {}, {}
    if oracle is not None:
        methods["Oracle occupancy"] = oracle
    roi = (uno.cfg.x_range, uno.cfg.y_range)
    methods["RayTracing"] = baselines.RayTracing((*roi, uno.cfg.z_range), RAYTRACING_VOXEL, rcfg.max_depth)
    learned = {name: (model, str(world.path) if name == "UnO" else str(given[name]))
               for name, model in world_models.items() if name != "Depth-Rendering"}
    heads = _renderers(learned, rcfg, cfg, out, device, train_set, horizons, renderer_steps, progress,
                       renderer_minutes)
    if only == "renderers":
        print(f"renderers of {', '.join(heads)} in {out}")
        return {}
    split += "; learned renderers: " + ", ".join(f"{name} step {fit['chosen_step']} of {fit['steps']} (stopped "
                                                 f"by {fit['stopped']})" for name, (_, fit) in heads.items())
    for name, model in world_models.items():
        if name == "Depth-Rendering":
            methods[name] = baselines.ExpectedDepthRendering(model, rcfg)
            continue
        head, renderer_fits[name] = heads[name]
        methods[name] = (baselines.UnOReadouts(model, head, THRESHOLDS) if name == "UnO"
                         else baselines.LearnedRendering(model, head))

    moving = None
    if hasattr(held_out, "moving_mask"):
        def moving(sample, points, times):
            return held_out.moving_mask(sample["meta"]["index"], torch.cat([points, times[:, None]], 1))

    weights = {name: [module_digest(model), repr(model.cfg)] for name, model in world_models.items()}
    weights.update({f"{name} renderer": module_digest(head) for name, (head, _) in heads.items()})
    rays_rule = ("per sweep", ray_stride)  # windows scored under the older stride over all horizons' rays differ
    store = WindowStore(out / "windows", [data_key, rays_rule, horizons, list(modes), dataclasses.asdict(rcfg),
                                          THRESHOLDS, RAYTRACING_VOXEL, list(methods), weights, roi, device.type])
    results = evaluate_forecasts(methods, held_out, indices, device, horizons, period, modes=modes,
                                 ray_stride=ray_stride, roi=roi, moving_fn=moving, progress=progress,
                                 ray_frame=ChallengeFrame(held_out) if cfg.data.dataset == "av2" else None,
                                 store=store)
    if store.reused:
        print(f"scored windows: {store.reused} of {len(indices)} read from {store.directory} (an earlier run "
              f"with the same data, rays, methods, weights and device type)", flush=True)
    if oracle is not None:
        print(f"oracle depths: {oracle.reused} of {len(indices)} windows read from {out / 'oracle'}", flush=True)
    missing = [n for n in BASELINES if n not in world_models]
    md = write_results(out, results, split, bootstrap=paired_bootstrap(results, seed=cfg.run.seed), extra={
        "checkpoint": str(checkpoint), "renderer": dataclasses.asdict(rcfg), "renderer_fit": renderer_fits,
        "baseline_checkpoints": {k: str(v) for k, v in given.items()},
        "missing_baselines": missing, "windows": indices, "horizons_s": list(horizons), "ray_stride": ray_stride,
        "windows_reused": store.reused})
    print(md)
    if missing:
        print(f"not evaluated (give --baseline checkpoints or --train-baselines): {', '.join(missing)}")
    return results
