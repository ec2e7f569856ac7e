"""One-off diagnostics behind the README's analysis of results.md (not part of ``uno eval``).

Re-predicts the same held-out windows and rays as ``uno eval`` with the models that run saved (UnO from
runs/demo, the baselines and renderer heads from runs/eval) and prints: where the ground-truth returns lie
(inside the small model's ROI or not), each method's per-ray L1 split by that, and paired per-frame
differences UnO minus each method (``evalkit`` metrics) with their standard error over the 48 frames.

    PYTHONPATH=python:. python docs/results/synthetic_small/diagnostics.py
"""

import json

import numpy as np
import torch

from uno.eval import baselines

from uno.jobs.common import HELD_OUT_SEED_OFFSET, RAYTRACING_VOXEL, eval_config
from uno.eval.pointcloud_metrics import METRICS, frame_metrics_evalkit
from uno.eval.ray_training import future_rays
from uno.model.renderer import RendererConfig, RenderHead
from uno.loading.build import build_dataset
from uno.loading.models import load_model

RUN, UNO = "runs/eval", "runs/demo/checkpoint.pt"
RAY_STRIDE = 5  # as uno eval's default


def main():
    cfg = eval_config(UNO)
    rcfg = RendererConfig.preset(cfg.model.preset)
    held_out = build_dataset(cfg.data, cfg.run.seed + HELD_OUT_SEED_OFFSET)
    windows = json.load(open(f"{RUN}/results.json"))["windows"]
    uno = load_model(UNO, "cpu")

    def learned(model, name):
        head = RenderHead(rcfg)
        head.load_state_dict(torch.load(f"{RUN}/renderer_{name}.pt"))
        return baselines.LearnedRendering(model, head.eval())

    roi = (uno.cfg.x_range, uno.cfg.y_range, uno.cfg.z_range)
    methods = {"RayTracing": baselines.RayTracing(roi, RAYTRACING_VOXEL, rcfg.max_depth),
               "Depth-Rendering": baselines.ExpectedDepthRendering(load_model(f"{RUN}/depth_rendering.pt"), rcfg),
               "Free-Space-Rendering": learned(load_model(f"{RUN}/free_space_rendering.pt"),
                                               "free-space-rendering"),
               "Unbalanced UnO": learned(load_model(f"{RUN}/unbalanced_uno/checkpoint.pt"), "unbalanced_uno"),
               "UnO, threshold 0.5": baselines.ThresholdRendering(uno, rcfg, 0.5),
               "UnO": learned(uno, "uno")}
    gt, inside, errors, frames = [], [], {n: [] for n in methods}, []
    for w in windows:
        sample = held_out[w]
        rays = future_rays(sample, "cpu")
        rays = {k: v[::RAY_STRIDE] for k, v in rays.items()}
        preds = {n: m(sample, rays) for n, m in methods.items()}
        end = rays["origins"] + rays["directions"] * rays["depth"][:, None]
        gt.append(rays["depth"].double())
        inside.append((end[:, 0] >= roi[0][0]) & (end[:, 0] < roi[0][1])
                      & (end[:, 1] >= roi[1][0]) & (end[:, 1] < roi[1][1]))
        for n, p in preds.items():
            errors[n].append((p.double() - rays["depth"].double()).abs())
        for sweep in torch.unique(rays["sweep"]):
            sel = rays["sweep"] == sweep
            frames.append({n: frame_metrics_evalkit(rays["origins"][sel], rays["directions"][sel],
                                                    rays["depth"][sel], p[sel]) for n, p in preds.items()})
    d, inside = torch.cat(gt), torch.cat(inside)
    q = torch.quantile(d, torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9, 0.99], dtype=d.dtype))
    print(f"{d.numel()} rays, {len(frames)} frames; GT depth quantiles 10/25/50/75/90/99 %: "
          f"{', '.join(f'{float(v):.1f}' for v in q)} m")
    print(f"returns inside the model's ROI: {float(inside.double().mean()):.1%}; beyond the renderer's last "
          f"sample ({rcfg.max_depth:.1f} m): {float((d > rcfg.max_depth).double().mean()):.1%}; beyond 70 m: "
          f"{float((d > 70).double().mean()):.1%}")
    print("\nper-ray L1 (m): all rays | return inside ROI | outside | share of the error from outside-ROI rays"
          " | AbsRel (%) inside ROI")
    for n in methods:
        e = torch.cat(errors[n])
        print(f"  {n:22s} {float(e.mean()):6.2f} {float(e[inside].mean()):6.2f} {float(e[~inside].mean()):6.2f}"
              f" {float(e[~inside].sum() / e.sum()):6.0%} {100 * float((e / d)[inside].mean()):7.1f}")
    print("\npaired per frame (evalkit), UnO minus method: mean, standard error, frames where UnO is lower")
    for n in methods:
        if n == "UnO":
            continue
        for k in METRICS:
            diff = np.array([f["UnO"][k] - f[n][k] for f in frames])
            print(f"  vs {n:22s} {k:6s} {diff.mean():9.3f} +- {diff.std(ddof=1) / np.sqrt(len(diff)):7.3f}"
                  f"  {int((diff < 0).sum())}/{len(diff)}")


if __name__ == "__main__":
    main()
