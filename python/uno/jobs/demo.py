"""``uno demo``, the main job: synthetic logs -> train the ``small`` preset on the CPU -> held-out
forecasts scored against the exact oracle (occupancy AP, beside persistence) and against RayTracing (point
cloud L1 / AbsRel at 1, 2, 3 s) -> pictures: an animated BEV forecast beside the oracle (GIF) and a point
cloud forecast picture. The reference model, the GPU-trained weights shipped as ``uno_small``
(``docs/reference/train.sh``), is scored and drawn beside the CPU run; ``--reference NAME`` names other weights
(a ``.safetensors`` file or weights shipped in ``uno/checkpoints/``).
"""

import json
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from uno.data.windows import spread_indices
from uno.eval.baselines import RayTracing
from uno.eval.occupancy import OccupancyEvalConfig, evaluate, format_results
from uno.eval.pointcloud_metrics import depth_errors
from uno.forecaster import Forecaster
from uno.jobs.common import HELD_OUT_SEED_OFFSET, RAYTRACING_VOXEL
from uno.jobs.forecast import ForecastOptions, nearest_sweeps, run_forecast
from uno.loading.build import build_dataset
from uno.loading.config import load_config
from uno.loading.device import size_threads
from uno.model.renderer import RendererConfig
from uno.model.weights import preset_of, shipped_names
from uno.train.build import build_trainer
from uno.viz.pointcloud import plot_pointcloud_forecast

HELD_OUT_WINDOWS = 8
PICTURES = 2
POINT_TIMES = (1.0, 2.0, 3.0)  # s: the point cloud forecasts scored and drawn
REFERENCE = "uno_small"  # the shipped GPU-trained weights of the small preset
# The CPU run's length, shorter than the small preset's (optim.total_steps, what `uno train --config small`
# runs): enough for the CPU run to beat persistence on moving objects, and the whole job within 6 minutes on
# 2 cores after set-up (bench/RESULTS.md, "uno demo").
DEMO_STEPS = 300
WARMUP_FRACTION = 1000 / 50_000  # the paper's, as the small preset keeps it


def demo_steps(steps: Optional[int]) -> tuple:
    """(total steps, warm-up steps) of the demo's training: ``steps`` or ``DEMO_STEPS``, warm-up the paper's
    fraction of it (at least one step, and shorter than the run)."""
    total = steps or DEMO_STEPS
    return total, min(max(1, round(total * WARMUP_FRACTION)), total - 1)


def default_reference() -> Optional[str]:
    """The shipped reference weights' name, or None where this install ships none."""
    return REFERENCE if REFERENCE in shipped_names() else None


def run_demo(out_dir, steps: Optional[int] = None, overrides: Sequence[str] = (),
             reference: Optional[str] = None) -> dict:
    """Runs the main job into ``out_dir`` (``steps``: training steps, default ``DEMO_STEPS``); returns the
    scores (also in ``score.json``): ``model`` and ``persistence`` (occupancy AP of the CPU run),
    ``pointclouds``, and with ``reference`` the same for it."""
    start = time.perf_counter()
    out = Path(out_dir)
    total, warmup = demo_steps(steps)
    cfg = load_config("small", [f"run.out_dir={out}", f"optim.total_steps={total}",
                                f"optim.warmup_steps={warmup}", *overrides])
    size_threads()  # every core for the model: the loader worker reading cached sweeps is mostly idle
    models = {}
    if reference:
        models["reference"] = Forecaster.from_checkpoint(reference)
        if preset_of(models["reference"].cfg) != "small":
            raise ValueError(f"uno demo: the reference weights '{reference}' are of the "
                             f"'{preset_of(models['reference'].cfg)}' preset; the demo's data is the small preset's")

    print(f"[1/5] generating synthetic training logs (seed {cfg.run.seed})", flush=True)
    trainer = build_trainer(cfg, resume=True)
    print(f"      {len(trainer.dataset)} training windows", flush=True)
    print(f"[2/5] training the small preset for {cfg.optim.total_steps} steps on {trainer.device} "
          f"(TensorBoard: {out / 'tb'})", flush=True)
    trainer.fit()
    models["model"] = Forecaster.from_checkpoint(out / "checkpoint.pt", trainer.device)

    print("[3/5] occupancy on held-out synthetic logs against the exact oracle", flush=True)
    held_out = build_dataset(cfg.data, cfg.run.seed + HELD_OUT_SEED_OFFSET)
    indices = spread_indices(len(held_out), HELD_OUT_WINDOWS)
    eval_cfg = OccupancyEvalConfig()
    scores = {}
    for name, forecaster in models.items():
        result = evaluate(forecaster.model, held_out, indices, forecaster.roi[:2], eval_cfg,
                          device=forecaster.device, seed=cfg.run.seed)
        scores[name], scores["persistence"] = result["model"], result["persistence"]

    print(f"[4/5] point cloud forecasts at t = {', '.join(f'{t:g}' for t in POINT_TIMES)} s against "
          f"RayTracing", flush=True)
    scores["pointclouds"] = {name: _pointcloud_scores(forecaster, held_out, indices)
                             for name, forecaster in models.items()}
    (out / "score.json").write_text(json.dumps(scores, indent=2))

    print("[5/5] pictures of the forecasts", flush=True)
    for name in models:
        source = reference if name == "reference" else out / "checkpoint.pt"
        folders = run_forecast(source, None, out / f"forecast_{name}",
                               ForecastOptions(windows=PICTURES, times=POINT_TIMES, seed=cfg.run.seed,
                                               ray_stride=2, progress=False))
        for folder in folders:
            with np.load(folder / "points.npz") as clouds:
                plot_pointcloud_forecast(folder / "points.png", dict(clouds), POINT_TIMES,
                                         title=f"{name}: point cloud forecast, {folder.name}")

    print(_protocol(eval_cfg, len(indices), cfg.data.options.get("logs")))
    for name in models:
        print(f"\n{name}:" if name == "reference" else "\nthis run's model:")
        print(format_results({"model": scores[name], "persistence": scores["persistence"]}))
        print(_verdict(scores[name], scores["persistence"], eval_cfg.times))
        print(_pointcloud_table(scores["pointclouds"][name]))
    print(f"\noutputs in {out}: checkpoint.pt, tb/, score.json, "
          f"{', '.join(f'forecast_{n}/' for n in models)} (window_*/bev.gif, bev.png, points.png, .npz) "
          f"({time.perf_counter() - start:.0f} s)")
    return scores


def _pointcloud_scores(forecaster: Forecaster, dataset, indices) -> dict:
    """L1 (m) and AbsRel of the model's thresholded depths (``model``) and of RayTracing on every ray of the
    held-out sweep nearest each of ``POINT_TIMES`` (rays inside the model's region up to the renderer's
    range), pooled over the windows."""
    cfg = forecaster.model.cfg
    raytracing = RayTracing((cfg.x_range, cfg.y_range, cfg.z_range), RAYTRACING_VOXEL,
                            RendererConfig.preset("small").max_depth)
    errors = {t: {"model": [], "RayTracing": [], "gt": []} for t in POINT_TIMES}
    for index in indices:
        sample = dataset[index]
        scene = forecaster.encode(sample["points"])
        sweeps = nearest_sweeps(sample["rays_sweep"], sample["rays_time"], POINT_TIMES, f"window {index}")
        for t, sweep in zip(POINT_TIMES, sweeps):
            sel = torch.nonzero(sample["rays_sweep"] == sweep).flatten()
            o, p = sample["rays_origin"][sel].double(), sample["rays_point"][sel].double()
            depth = (p - o).norm(dim=1)
            inside = _in_region(p, cfg) & (depth > 0) & (depth < raytracing.max_depth)
            o, p, depth, times = o[inside], p[inside], depth[inside], sample["rays_time"][sel][inside]
            u = (p - o) / depth[:, None]
            errors[t]["model"].append(forecaster.ray_depths(scene, o, u, times))
            rays = {"origins": o.float(), "directions": u.float(), "times": times}
            errors[t]["RayTracing"].append(raytracing(sample, rays).cpu())
            errors[t]["gt"].append(depth.float())
    table = {}
    for t, parts in errors.items():
        gt = torch.cat(parts["gt"])
        table[f"{t:g}"] = {name: dict(zip(("l1_m", "absrel"), depth_errors(gt, torch.cat(parts[name]))))
                           for name in ("model", "RayTracing")} | {"rays": int(gt.numel())}
    return table


def _in_region(points: torch.Tensor, cfg) -> torch.Tensor:
    x, y = points[:, 0], points[:, 1]
    return (x >= cfg.x_range[0]) & (x < cfg.x_range[1]) & (y >= cfg.y_range[0]) & (y < cfg.y_range[1])


def _pointcloud_table(table: dict) -> str:
    lines = ["point cloud forecast, rays of the held-out sweeps inside the model's region (L1 m / AbsRel %):",
             "| t | rays | model | RayTracing |", "|---|---|---|---|"]
    for t, row in table.items():
        cells = [f"{row[n]['l1_m']:.2f} / {100 * row[n]['absrel']:.1f}" for n in ("model", "RayTracing")]
        lines.append(f"| {t} s | {row['rays']} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def _protocol(eval_cfg: OccupancyEvalConfig, windows: int, logs) -> str:
    """The evaluation protocol in words (see ``uno.eval.occupancy``)."""
    times = ", ".join(format(t, "g") for t in eval_cfg.times)
    return (f"held-out protocol: {windows} windows of {logs} synthetic logs no training log uses; at "
            f"t = {times} s,\n  {eval_cfg.queries_per_time} queries per window uniformly along the rays of "
            f"the held-out sweep at t\n  (sensor to {eval_cfg.behind_return:g} m behind the return, inside the "
            f"ROI), labelled by the exact oracle;\n  'moving': inside a moving agent's box at one of those "
            f"times; 'AP t>0': pooled over the forecasts;\n  persistence: the {eval_cfg.voxel:g} m voxels of "
            f"the newest sweep stay occupied")


def _verdict(model: dict, persistence: dict, times) -> str:
    """Model against persistence on moving objects: the forecasts pooled, then each time."""
    model, persistence = model["moving"], persistence["moving"]
    wins = model["ap_forecast"] > persistence["ap_forecast"]
    per_time = ", ".join(f"t={t:g}s {model['ap_at'][t]:.3f} vs {persistence['ap_at'][t]:.3f}" for t in times)
    return (f"on moving objects the model {'beats' if wins else 'does NOT beat'} persistence: forecast AP "
            f"{model['ap_forecast']:.3f} vs {persistence['ap_forecast']:.3f} ({per_time})")
