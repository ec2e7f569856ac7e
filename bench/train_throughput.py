"""`uno train` itself, timed: steps/s of the real trainer (data loading, pseudo-labels, step) for
the paper and small presets, eager and compiled, with the GPU-busy fraction of a profiled window (CUDA) or
the CPU utilisation of the training phase (CPU), each beside a plain-PyTorch anchor step timed in the same run.

    python bench/train_throughput.py --out runs/throughput [--steps 200] [--workers 14]
    python bench/train_throughput.py --device cpu --out runs/throughput_cpu [--threads 1 2] [--workers 0 1]
    python bench/train_throughput.py --device cpu --presets cpu --processes 2 --threads 1 --extra data.batch_size=1

Each run is a subprocess `uno train ... run.profile_steps=[a, b]` (no profiled window on the CPU, where the
profiler's overhead would enter the step time); steps/s is read from the run's TensorBoard
`train/step_time_s` (every log window after the first, which holds compilation and warm-up) and the busy
fraction from its profile.json. On the CPU each run gets `OMP_NUM_THREADS` = its thread count (which
`uno.loading.device.size_threads` takes), and the bench samples the CPU time of the run's process tree (the
trainer and its loader workers, from /proc) to give the utilisation over the log windows timed:
CPU seconds / (wall seconds x usable cores). The anchor (6 convolutions 3x3 of 32 channels, forward, backward
and AdamW on a 2 x 32 x 160 x 160 map, the median of its steps) is timed just before and just after each
run on as many threads (all processes' threads with ``--processes``), and the run's step time is also given in
anchors (their mean): the ratio is what carries across machines and loads. ``--processes N`` (CPU) runs each
configuration as ``torchrun --standalone --nproc_per_node N`` (data parallel over gloo, ``--threads`` per process,
``data.batch_size`` windows per process per step). `--python` runs another checkout's `uno` package (e.g. an
older commit in a git worktree) against this checkout's compiled ops. Prints a Markdown table with the device named.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from uno.loading.device import usable_cores

ANCHOR_SHAPE = (2, 32, 160, 160)  # batch, channels, height, width
ANCHOR_LAYERS = 6
# `uno.cli.main` of the checkout at sys.argv[1] on this checkout's uno_ext: uno_ext is imported first, then the
# editable install's redirect of `uno` to this checkout is dropped.
OTHER_CHECKOUT = ("import sys, uno_ext; sys.meta_path[:] = [f for f in sys.meta_path if 'ScikitBuild' not in "
                  "type(f).__name__]; sys.path.insert(0, sys.argv.pop(1)); "
                  "from uno.cli import main; sys.exit(main(sys.argv[1:]))")


def anchor_step_ms(threads: int, steps: int = 12, warmup: int = 3) -> float:
    """Median ms of one plain-PyTorch training step (the anchor) on ``threads`` CPU threads."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        layers = []
        for i in range(ANCHOR_LAYERS):
            layers.append(torch.nn.Conv2d(ANCHOR_SHAPE[1], ANCHOR_SHAPE[1], 3, padding=1))
            if i < ANCHOR_LAYERS - 1:
                layers.append(torch.nn.ReLU())
        net = torch.nn.Sequential(*layers)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        x = torch.randn(ANCHOR_SHAPE, generator=gen)
        times = []
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            net(x).square().mean().backward()
            opt.step()
            if i >= warmup:
                times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)
    finally:
        torch.set_num_threads(before)


def _tree_cpu_s(root: int) -> float:
    """User + system CPU seconds of ``root`` and its living descendants (from /proc)."""
    total, todo, tick = 0.0, [root], os.sysconf("SC_CLK_TCK")
    while todo:
        pid = todo.pop()
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except OSError:  # gone meanwhile
            continue
    return total


class CpuSampler:
    """Samples (wall time.time(), CPU seconds) of a process tree every ``period`` s on a thread."""

    def __init__(self, pid: int, period: float = 0.5):
        self.pid, self.period, self.samples = pid, period, []
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.done.is_set():
            self.samples.append((time.time(), _tree_cpu_s(self.pid)))
            self.done.wait(self.period)

    def stop(self):
        self.done.set()
        self.thread.join()

    def utilisation(self, start: float, end: float, cores: int) -> float:
        """CPU seconds / (wall seconds x cores) between the samples nearest ``start`` and ``end``."""
        inside = [s for s in self.samples if start <= s[0] <= end]
        if len(inside) < 2:
            return float("nan")
        (t0, c0), (t1, c1) = inside[0], inside[-1]
        return (c1 - c0) / ((t1 - t0) * cores)


def run(name, config, steps, out, overrides, log_every, device="cuda", threads=None, python=None, processes=1):
    run_dir = out / name
    profile = device != "cpu"
    args = [f"optim.total_steps={steps}", f"optim.warmup_steps={steps // 10}", f"run.log_every={log_every}",
            f"run.checkpoint_every={steps}", "run.progress=false", *overrides]
    if profile:
        args.append(f"run.profile_steps=[{steps - 2 * log_every}, {steps - log_every}]")
    args = ["train", "--config", config, "--out", str(run_dir), *args]
    if python:
        args = [sys.executable, "-c", OTHER_CHECKOUT, str(Path(python).resolve()), *args]
    else:
        args = [str(Path(sys.executable).with_name("uno")), *args]
    if processes > 1:
        args = [str(Path(sys.executable).with_name("torchrun")), "--standalone", f"--nproc_per_node={processes}",
                "--no-python", *args]
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    log = open(out / f"{name}.log", "w")
    t0 = time.perf_counter()
    child = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, text=True, env=env)
    sampler = CpuSampler(child.pid) if device == "cpu" else None
    returncode = child.wait()
    wall = time.perf_counter() - t0
    if sampler:
        sampler.stop()
    log.close()
    if returncode != 0:
        return {"name": name, "error": (out / f"{name}.log").read_text()[-1500:]}
    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    events = acc.Scalars("train/step_time_s")
    step_times = [e.value for e in events][1:]
    peak = [e.value for e in acc.Scalars("train/peak_memory_gib")] if "train/peak_memory_gib" in \
        acc.Tags()["scalars"] else [float("nan")]
    step_s = sum(step_times) / len(step_times)
    row = {"name": name, "steps": steps, "wall_s": wall, "step_ms": 1e3 * step_s, "steps_per_s": 1 / step_s,
           "peak_gib": max(peak)}
    if profile:
        summary = json.loads((run_dir / "profile.json").read_text())
        row |= {"profiled_step_ms": 1e3 * summary["step_s"], "gpu_busy": summary["gpu_busy_fraction"]}
    else:  # the log windows timed: from the end of the first to the end of the last
        row |= {"threads": threads, "cpu_util": sampler.utilisation(events[0].wall_time, events[-1].wall_time,
                                                                    usable_cores())}
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/throughput")
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--small-steps", type=int, default=None, help="default: 600 on CUDA, 60 on the CPU")
    p.add_argument("--workers", type=int, nargs="+", default=None,
                   help="data.num_workers values to run (default: 14 on CUDA, the config's on the CPU)")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="CPU threads per run (CPU only; default: every usable core)")
    p.add_argument("--processes", type=int, default=1, help="CPU: torchrun processes per run (data parallel)")
    p.add_argument("--modes", nargs="+", default=["eager", "compiled"])
    p.add_argument("--presets", nargs="+", default=None, help="default: paper and small on CUDA, small on the CPU")
    p.add_argument("--python", default=None, help="another checkout's python/ folder to run `uno train` from")
    p.add_argument("--tag", default="", help="prefix of the run names (e.g. the commit of --python)")
    p.add_argument("--extra", nargs="*", default=[], help="more overrides for every run")
    a = p.parse_args()
    cpu = a.device == "cpu"
    presets = a.presets or (["small"] if cpu else ["paper", "small"])
    small_steps = a.small_steps or (60 if cpu else 600)
    workers = a.workers or ([None] if cpu else [14])
    threads = (a.threads or [usable_cores()]) if cpu else [None]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in presets:
        for mode in a.modes:
            for w in workers:
                for t in threads:
                    steps = a.steps if preset == "paper" else small_steps
                    log_every = max(10, steps // 8) if not cpu else max(5, steps // 6)
                    overrides = [f"run.compile={mode}", *([f"data.num_workers={w}"] if w is not None else []),
                                 *(["run.device=cpu"] if cpu else []), *a.extra]
                    name = "-".join(str(x) for x in (a.tag, preset, mode, f"w{w}" if w is not None else "",
                                                     f"t{t}" if t else "",
                                                     f"p{a.processes}" if a.processes > 1 else "") if x)
                    before = anchor_step_ms(t * a.processes) if cpu else None
                    row = run(name, preset, steps, out, overrides, log_every, a.device, t, a.python, a.processes)
                    if cpu and "error" not in row:
                        row["processes"] = a.processes
                        row["anchor_ms"] = (before + anchor_step_ms(t * a.processes)) / 2
                        row["anchors"] = row["step_ms"] / row["anchor_ms"]
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    (out / "throughput.json").write_text(json.dumps(rows, indent=1))
    if cpu:
        print(f"\n`uno train` throughput on the CPU ({usable_cores()} cores, torch {torch.__version__}, load "
              f"average {os.getloadavg()[0]:.1f} at the end); anchor: {ANCHOR_LAYERS} conv 3x3 "
              f"{ANCHOR_SHAPE[1]} ch, fwd + bwd + AdamW on {' x '.join(map(str, ANCHOR_SHAPE))}, same threads")
        print("| run | steps | threads | steps/s | step ms | anchor ms | step / anchor | CPU util | wall s |")
        print("|---|---|---|---|---|---|---|---|---|")
    else:
        card = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
        print(f"\n`uno train` throughput on {card}, torch {torch.__version__}")
        print("| run | steps | steps/s | step ms | profiled step ms | GPU busy | peak GiB | wall s |")
        print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['name']} | failed: {r['error'][-200:]!r} |")
        elif cpu:
            print(f"| {r['name']} | {r['steps']} | {r['threads']} | {r['steps_per_s']:.2f} | {r['step_ms']:.0f} | "
                  f"{r['anchor_ms']:.0f} | {r['anchors']:.2f} | {100 * r['cpu_util']:.0f}% | {r['wall_s']:.0f} |")
        else:
            busy = "-" if r["gpu_busy"] is None else f"{100 * r['gpu_busy']:.0f}%"
            print(f"| {r['name']} | {r['steps']} | {r['steps_per_s']:.1f} | {r['step_ms']:.1f} | "
                  f"{r['profiled_step_ms']:.1f} | {busy} | {r['peak_gib']:.1f} | {r['wall_s']:.0f} |")


if __name__ == "__main__":
    main()
