"""Multi-GPU scaling of paper-preset training with torchrun (one process per GPU, NCCL).

For each GPU count N (up to the GPUs present), trains ``uno train --config paper`` for ``--steps``
steps with batch 1 per GPU and reads rank 0's TensorBoard scalars: step time, samples/s and peak
memory (the first logging window, warm-up, is left out). Scaling efficiency is
samples/s(N) / (N x samples/s(1)). With ``--curves``, also trains the global batch of the largest N
on one GPU with N accumulated micro-batches and tabulates both loss curves (and a PNG).

Usage (on the GPU machine, package installed):
    python bench/scaling.py --out runs/scaling [--gpus 1 2 4 8] [--steps 60] [--curves 300]
"""

import argparse
import statistics
import subprocess
import sys
from pathlib import Path

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

LOG_EVERY = 10
# Overlapping windows share sweeps: caching them keeps the synthetic world from bounding the step.
DATA = ("data.num_workers=4", "data.options.cache_sweeps=true")


def train(out: Path, gpus: int, steps: int, *overrides: str) -> Path:
    """Runs ``uno train --config paper`` on ``gpus`` processes; returns its TensorBoard folder."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={gpus}",
           "--no-python", str(Path(sys.executable).with_name("uno")), "train", "--config", "paper", "--out", str(out),
           f"optim.total_steps={steps}", f"run.log_every={LOG_EVERY}", f"run.checkpoint_every={steps}",
           "run.progress=false", *DATA, *overrides]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return out / "tb"


def scalars(tb: Path) -> dict:
    """Rank 0's logged values, by tag without the ``train/`` prefix."""
    acc = EventAccumulator(str(tb))
    acc.Reload()
    return {tag[len("train/"):]: [e.value for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"] if tag.startswith("train/")}


def scaling_table(out: Path, counts: list, steps: int) -> list:
    rows = []
    for n in counts:
        logged = scalars(train(out / f"gpus_{n}", n, steps, "data.batch_size=1"))
        step_s = statistics.median(logged["step_time_s"][1:])
        rate = statistics.median(logged["samples_per_s"][1:])
        rows.append((n, step_s, rate, max(logged["peak_memory_gib"])))
    base = rows[0][2] / rows[0][0]
    lines = ["| GPUs | global batch | step time (s) | samples/s | scaling efficiency | peak memory / GPU (GiB) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {n} | {s:.3f} | {r:.2f} | {r / (n * base):.0%} | {m:.1f} |" for n, s, r, m in rows]
    return lines


def curves_table(out: Path, n: int, steps: int) -> list:
    many = scalars(train(out / f"curve_{n}gpus", n, steps, "data.batch_size=1"))["loss"]
    one = scalars(train(out / f"curve_1gpu_accum{n}", 1, steps, "data.batch_size=1",
                        f"optim.accumulation={n}"))["loss"]
    lines = [f"| step | loss, {n} GPUs x batch 1 | loss, 1 GPU x {n} accumulated | difference |",
             "|---|---|---|---|"]
    lines += [f"| {(i + 1) * LOG_EVERY} | {a:.4f} | {b:.4f} | {a - b:+.4f} |"
              for i, (a, b) in enumerate(zip(many, one))]
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 3.5))
        x = [(i + 1) * LOG_EVERY for i in range(len(many))]
        ax.plot(x, many, label=f"{n} GPUs x batch 1")
        ax.plot(x[:len(one)], one, "--", label=f"1 GPU x {n} accumulated")
        ax.set(xlabel="step", ylabel="training loss (BCE)", title="same global batch")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "loss_curves.png", dpi=120)
    except ImportError:
        print("matplotlib missing: no loss_curves.png")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/scaling"))
    p.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--steps", type=int, default=60, help="training steps per GPU count")
    p.add_argument("--curves", type=int, default=0, help="steps of the loss-curve comparison (0: none)")
    args = p.parse_args()
    present = torch.cuda.device_count()
    counts = [n for n in args.gpus if n <= present]
    if not counts:
        raise SystemExit(f"--gpus {args.gpus}: this machine has {present} CUDA devices")
    args.out.mkdir(parents=True, exist_ok=True)
    report = [f"{torch.cuda.get_device_name(0)} x {present}, torch {torch.__version__}", ""]
    report += scaling_table(args.out, counts, args.steps)
    if args.curves and counts[-1] > 1:
        report += [""] + curves_table(args.out, counts[-1], args.curves)
    text = "\n".join(report)
    (args.out / "scaling.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
