"""One UnO training step as the trainer takes it, timed and split into phases.

The config preset (``--preset``, default ``paper``: batch 1, 900k + 900k queries, bf16 autocast on
the GPU) gives the model (``uno.loading.build.build_model``), the optimizer
(``uno.train.schedule.make_optimizer``, the trainer's), the loss (``occupancy_bce``), gradient
clipping and the learning-rate schedule. Data: the first window of one synthetic log of the
config's rig, moved to the device once (the host-to-device copy is outside the step). Each step
draws its own pseudo-labels as the trainer's ``make_batch`` does (rays clipped to the ROI, then
``sample_ray_queries``).

Prints (1) the step table: median and min wall time of ``--steps`` synchronized steps after
warm-up, peak memory and the last loss; (2) the per-phase split of those steps, each phase timed
by CUDA events on the GPU (host clock on the CPU): pseudo-label sampling, encode, decode,
loss + backward, optimizer (clip, AdamW, schedule); an interval between two events also holds the
time the GPU waited for the host in that phase, so the phases add up to the step, and beside each phase
the operators it dispatches (one more step under a counting ``TorchDispatchMode``, eager only: every
one is host work, and on a GPU most are a kernel launch); (3) one step under torch.profiler: the top
``--kernels`` kernels by self CUDA time and the GPU-busy fraction (union of the kernel and copy
intervals / the step's span in the trace; on the CPU the top ops by self CPU time).
``--compile`` runs encode and decode through ``torch.compile`` (each on its own, so that the
phases stay apart; the first steps compile). ``--graph`` (CUDA) then times the network step (encode, decode,
loss, backward, clipping, AdamW; not the pseudo-labels or the schedule) captured as one CUDA graph and replayed
on the same window and pseudo-labels: what the step costs with no host work at all, the ceiling of capturing it.

    python bench/gpu_train_step.py [--steps 5] [--compile] [--graph] [--preset small --device cpu --n-pos 2000]
"""

import argparse
import statistics
import time
from dataclasses import replace

import torch
from torch.autograd import DeviceType
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode

import uno_ext
from uno.data import SyntheticConfig, SyntheticDataset, collate_windows, pseudo_labels
from uno.data.rays import clip_rays_to_roi
from uno.model import parameter_counts
from uno.loading.build import build_model
from uno.registry import replace_nested
from uno.loading.config import load_config
from uno.train.losses import occupancy_bce
from uno.train.schedule import make_optimizer, make_scheduler

from common import describe

PHASES = ("pseudo-labels", "encode", "decode", "loss + backward", "optimizer")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper", help="training config (uno.configs)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1, help="untimed steps first (+1 with --compile)")
    p.add_argument("--n-pos", type=int, default=None, help="default: the config's loss.n_pos")
    p.add_argument("--n-neg", type=int, default=None, help="default: the config's loss.n_neg")
    p.add_argument("--compile", action="store_true", help="torch.compile encode and decode")
    p.add_argument("--graph", action="store_true", help="also time the network step as one CUDA graph (CUDA)")
    p.add_argument("--backbone-input", choices=("channels-last", "contiguous"), default="channels-last",
                   help="a lever to measure: the backbone's input as the model gives it (the channels-last view of "
                        "the point encoder's [B, H, W, F] grid) or copied to contiguous NCHW first")
    p.add_argument("--kernels", type=int, default=15, help="rows of the kernel table")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    args = p.parse_args()
    if args.steps < 1 or args.warmup < 0:
        p.error(f"arguments --steps >= 1 and --warmup >= 0 expected, got {args.steps}, {args.warmup}")
    if args.threads:
        torch.set_num_threads(args.threads)
    return args


def first_window(cfg) -> dict:
    """The first window of one 8-second synthetic log of the config's rig and window."""
    options = dict(cfg.data.options)
    base = SyntheticConfig.preset(options.pop("preset", "paper"))
    base = replace(base, world=replace(base.world, duration_s=8.0))
    synth = replace_nested(base, {**options, "seed": cfg.run.seed, "logs": 1})
    return SyntheticDataset(synth)[0]


class Phases:
    """Marks between the phases of one step: CUDA events on a GPU, the host clock otherwise."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.marks = []

    def mark(self) -> None:
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            self.marks.append(event)
        else:
            self.marks.append(time.perf_counter())

    def seconds(self) -> list:
        """Seconds between consecutive marks (after the step has been synchronized)."""
        if self.cuda:
            return [a.elapsed_time(b) / 1e3 for a, b in zip(self.marks, self.marks[1:])]
        return [b - a for a, b in zip(self.marks, self.marks[1:])]


class CountedPhases(Phases, TorchDispatchMode):
    """Phases that also count the operators dispatched in each (``counts``, one entry per phase)."""

    def __init__(self, device: torch.device):
        Phases.__init__(self, device)
        TorchDispatchMode.__init__(self)
        self.counts = []

    def mark(self) -> None:
        super().mark()
        self.counts.append(0)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if self.counts:
            self.counts[-1] += 1
        return func(*args, **(kwargs or {}))


def busy_fraction(prof) -> tuple:
    """(busy seconds, span seconds) of a CUDA profile: the union of the device events' intervals,
    and the time from the first event (host or device) to the last."""
    events = [e for e in prof.events() if e.time_range.end > e.time_range.start]
    device = sorted((e.time_range.start, e.time_range.end) for e in events
                    if e.device_type == DeviceType.CUDA)
    busy, end = 0.0, float("-inf")
    for start, stop in device:
        if stop > end:
            busy += stop - max(start, end)
            end = stop
    span = max(e.time_range.end for e in events) - min(e.time_range.start for e in events)
    return busy / 1e6, span / 1e6


def kernel_table(prof, rows: int) -> str:
    """The ``rows`` device kernels (and copies) with the most self CUDA time, summed by name."""
    totals, calls = {}, {}
    for e in prof.events():
        if e.device_type == DeviceType.CUDA:
            totals[e.name] = totals.get(e.name, 0.0) + e.time_range.elapsed_us()
            calls[e.name] = calls.get(e.name, 0) + 1
    total = sum(totals.values())
    lines = ["| kernel | calls | self CUDA ms | % of kernel time |", "|---|---|---|---|"]
    for name in sorted(totals, key=totals.get, reverse=True)[:rows]:
        short = name if len(name) <= 90 else name[:87] + "..."
        lines.append(f"| `{short}` | {calls[name]} | {totals[name] / 1e3:.3f} | "
                     f"{100 * totals[name] / total:.1f}% |")
    lines.append(f"| all {len(totals)} kernels | {sum(calls.values())} | {total / 1e3:.3f} | 100% |")
    return "\n".join(lines)


def graph_step_ms(model, opt, batch, queries, labels, bf16: bool, grad_clip: float, replays: int = 50) -> float:
    """Median ms of one replay of the network step (forward, BCE, backward, clipping, AdamW) captured as one CUDA
    graph on fixed inputs, after three eager warm-up steps on a side stream (PyTorch's whole-network recipe). The
    learning rate stays what it was at capture; the value checks are off, as in the trainer."""
    for group in opt.param_groups:
        group["capturable"] = True

    def body() -> torch.Tensor:
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            logits = model(batch["points"], batch["points_batch"], batch["batch_size"], queries)
        loss = occupancy_bce(logits, labels)
        loss.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        opt.step()
        return loss

    with uno_ext.value_checks(False):
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                opt.zero_grad(set_to_none=True)
                body()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        opt.zero_grad(set_to_none=True)
        with torch.cuda.graph(graph):
            body()
    times = []
    for _ in range(replays):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        graph.replay()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def main() -> None:
    args = parse_args()
    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    cfg = load_config(args.preset)
    n_pos = cfg.loss.n_pos if args.n_pos is None else args.n_pos
    n_neg = cfg.loss.n_neg if args.n_neg is None else args.n_neg
    bf16 = cfg.run.precision == "bf16" or (cfg.run.precision == "auto" and cuda)

    t0 = time.perf_counter()
    window = first_window(cfg)
    print(f"window: {window['points'].shape[0]} history points, {window['rays_point'].shape[0]} "
          f"rays ({time.perf_counter() - t0:.1f} s to generate)")
    batch = {k: (v.to(dev) if torch.is_tensor(v) else v)
             for k, v in collate_windows([window]).items()}
    rays = {k: v.to(dev) for k, v in window.items() if k.startswith("rays_")}

    torch.manual_seed(cfg.run.seed)
    model = build_model(cfg.model).to(dev).train()
    print("parameters:", parameter_counts(model)["total"])
    if args.backbone_input == "contiguous":
        backbone_forward = model.backbone.forward
        model.backbone.forward = lambda grid: backbone_forward(grid.contiguous())
    opt = make_optimizer(model, cfg.optim)
    sched = make_scheduler(opt, cfg.optim)
    encode, decode = model.encode, model.decode
    if args.compile:
        encode, decode = torch.compile(encode), torch.compile(decode)

    roi = (model.cfg.x_range, model.cfg.y_range)

    def step(seed: int, phases: Phases) -> torch.Tensor:
        phases.mark()  # the trainer's make_batch: rays clipped to the ROI, then the sampler
        origin, point, pos = clip_rays_to_roi(rays["rays_origin"], rays["rays_point"],
                                              rays["rays_pos_mask"], roi)
        queries, labels = pseudo_labels({**rays, "rays_origin": origin, "rays_point": point,
                                         "rays_pos_mask": pos}, n_pos, n_neg,
                                        delta=cfg.loss.delta, seed=seed, mode=cfg.loss.mode)
        phases.mark()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            z = encode(batch["points"], batch["points_batch"], batch["batch_size"])
            phases.mark()
            logits = decode(z, queries)
        phases.mark()
        loss = occupancy_bce(logits, labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        phases.mark()
        if cfg.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        sched.step()
        phases.mark()
        return loss.detach()

    def synced_step(seed: int) -> tuple:
        phases = Phases(dev)
        t = time.perf_counter()
        loss = step(seed, phases)
        if cuda:
            torch.cuda.synchronize(dev)
        return time.perf_counter() - t, phases.seconds(), loss

    for i in range(args.warmup + (1 if args.compile else 0)):  # allocator, cuDNN, compilation
        synced_step(1000 + i)
    if cuda:
        torch.cuda.reset_peak_memory_stats(dev)
    runs = [synced_step(i) for i in range(args.steps)]
    walls = sorted(r[0] for r in runs)
    peak = f"{torch.cuda.max_memory_allocated(dev) / 2**30:.1f}" if cuda else "-"
    card = describe(dev)
    mode = ("bf16" if bf16 else "fp32") + (", compiled" if args.compile else "")
    print("\n| card | preset | queries | mode | step median s | step min s | peak GiB | loss |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {card} | {args.preset} | {n_pos} + {n_neg} | {mode} | "
          f"{walls[len(walls) // 2]:.3f} | {walls[0]:.3f} | {peak} | {runs[-1][2].item():.4f} |")

    clock = "CUDA events" if cuda else "host clock"
    print(f"\nPer phase ({clock}, median over the {args.steps} steps):\n")
    ops, total_ops = ["-"] * len(PHASES), "-"
    if not args.compile:  # a dispatch mode would change what the compiled graphs run
        counted = CountedPhases(dev)
        with counted:
            step(args.steps, counted)
        ops = counted.counts[:len(PHASES)]
        total_ops = sum(ops)
    print("| phase | ms | % of the step | operators dispatched |")
    print("|---|---|---|---|")
    medians = [statistics.median(r[1][i] for r in runs) for i in range(len(PHASES))]
    for name, s, n in zip(PHASES, medians, ops):
        print(f"| {name} | {s * 1e3:.2f} | {100 * s / sum(medians):.0f}% | {n} |")
    print(f"| sum | {sum(medians) * 1e3:.2f} | 100% | {total_ops} |")

    if args.graph and cuda:
        origin, point, pos = clip_rays_to_roi(rays["rays_origin"], rays["rays_point"], rays["rays_pos_mask"], roi)
        queries, labels = pseudo_labels({**rays, "rays_origin": origin, "rays_point": point, "rays_pos_mask": pos},
                                        n_pos, n_neg, delta=cfg.loss.delta, seed=0, mode=cfg.loss.mode)
        eager = sum(medians[1:])
        replay = graph_step_ms(model, opt, batch, queries, labels, bf16, cfg.optim.grad_clip)
        print(f"\nThe network step (encode to AdamW, no pseudo-labels): eager {eager * 1e3:.2f} ms (the phases "
              f"above), one CUDA graph replayed {replay:.2f} ms ({1e3 / replay:.0f} steps/s)\n")

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        synced_step(args.steps + 1)
    print()
    if cuda:
        busy, span = busy_fraction(prof)
        print(f"One profiled step: GPU busy {busy * 1e3:.1f} ms of {span * 1e3:.1f} ms "
              f"= {100 * busy / span:.0f}% (union of kernel and copy intervals / trace span)\n")
        print(kernel_table(prof, args.kernels))
    else:
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.kernels,
                                        max_name_column_width=60))


if __name__ == "__main__":
    main()
