"""`uno train` itself, timed: steps/s of the real trainer (data loading, pseudo-labels, step) for
the paper and small presets, eager and compiled, with the GPU-busy fraction of a profiled window.

    python bench/train_throughput.py --out runs/throughput [--steps 200] [--workers 14]

Each run is a subprocess `uno train ... run.profile_steps=[a, b]`; steps/s is read from the run's
TensorBoard `train/step_time_s` (every log window after the first, which holds compilation and
warm-up) and the busy fraction from its profile.json. Prints a Markdown table with the card named.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def run(name, config, steps, out, overrides, log_every):
    run_dir = out / name
    args = [str(Path(sys.executable).with_name("uno")), "train", "--config", config, "--out", str(run_dir),
            f"optim.total_steps={steps}", f"optim.warmup_steps={steps // 10}", f"run.log_every={log_every}", f"run.checkpoint_every={steps}",
            f"run.profile_steps=[{steps - 2 * log_every}, {steps - log_every}]", "run.progress=false",
            *overrides]
    t0 = time.perf_counter()
    done = subprocess.run(args, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (out / f"{name}.log").write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        return {"name": name, "error": (done.stdout + done.stderr)[-1500:]}
    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    step_times = [e.value for e in acc.Scalars("train/step_time_s")][1:]
    peak = [e.value for e in acc.Scalars("train/peak_memory_gib")] if "train/peak_memory_gib" in \
        acc.Tags()["scalars"] else [float("nan")]
    profile = json.loads((run_dir / "profile.json").read_text())
    step_s = sum(step_times) / len(step_times)
    return {"name": name, "steps": steps, "wall_s": wall, "step_ms": 1e3 * step_s, "steps_per_s": 1 / step_s,
            "profiled_step_ms": 1e3 * profile["step_s"], "gpu_busy": profile["gpu_busy_fraction"],
            "peak_gib": max(peak)}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/throughput")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--small-steps", type=int, default=600)
    p.add_argument("--workers", type=int, default=14)
    p.add_argument("--modes", nargs="+", default=["eager", "compiled"])
    p.add_argument("--presets", nargs="+", default=["paper", "small"])
    p.add_argument("--extra", nargs="*", default=[], help="more overrides for every run")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in a.presets:
        for mode in a.modes:
            steps = a.steps if preset == "paper" else a.small_steps
            log_every = max(10, steps // 8)
            overrides = [f"run.compile={mode}", f"data.num_workers={a.workers}", *a.extra]
            row = run(f"{preset}-{mode}", preset, steps, out, overrides, log_every)
            rows.append(row)
            print(json.dumps(row), flush=True)
    (out / "throughput.json").write_text(json.dumps(rows, indent=1))
    card = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    print(f"\n`uno train` throughput on {card}, torch {torch.__version__}")
    print("| run | steps | steps/s | step ms | profiled step ms | GPU busy | peak GiB | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['name']} | failed: {r['error'][-200:]!r} |")
            continue
        busy = "-" if r["gpu_busy"] is None else f"{100 * r['gpu_busy']:.0f}%"
        print(f"| {r['name']} | {r['steps']} | {r['steps_per_s']:.1f} | {r['step_ms']:.1f} | "
              f"{r['profiled_step_ms']:.1f} | {busy} | {r['peak_gib']:.1f} | {r['wall_s']:.0f} |")


if __name__ == "__main__":
    main()
