"""Where a training run's time goes: torch.profiler over a window of steps, reporting the fraction of
the wall time the GPU was busy (the union of its kernels' intervals) and the top kernels."""

import json
import time
from pathlib import Path
from typing import Optional, Sequence

import torch


def busy_time_us(intervals: Sequence[tuple]) -> float:
    """Length of the union of ``(start, end)`` intervals (microseconds)."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


class StepProfiler:
    """Profiles steps ``[first, stop)`` of a run (``run.profile_steps``) and writes
    ``<out_dir>/profile.txt`` (the kernel table) and ``profile.json`` (wall time, busy fraction).
    Synchronises the device only at the window's two ends."""

    def __init__(self, steps: Sequence[int], out_dir: Path, device: torch.device):
        steps = list(steps)
        if steps and not (len(steps) == 2 and all(isinstance(s, int) for s in steps)
                          and 0 <= steps[0] < steps[1]):
            raise ValueError(f"config key 'run.profile_steps' must be [] or [first, stop) with "
                             f"0 <= first < stop, got {steps}")
        self.first, self.stop = (steps[0], steps[1]) if steps else (-1, -1)
        self.out_dir, self.device = Path(out_dir), device
        self.profiler: Optional[torch.profiler.profile] = None
        self.summary: Optional[dict] = None

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def before(self, step: int) -> None:
        """Called before each step: starts the profiler at step ``first``."""
        if step != self.first:
            return
        # On CUDA only the GPU's activity: host-side tracing would slow the very launches measured.
        activities = [torch.profiler.ProfilerActivity.CUDA if self.device.type == "cuda"
                      else torch.profiler.ProfilerActivity.CPU]
        self._sync()
        self.profiler = torch.profiler.profile(activities=activities)
        self.profiler.__enter__()
        self.start = time.perf_counter()

    def after(self, step: int) -> None:
        """Called after each step: after step ``stop - 1`` stops the profiler and writes the two files."""
        if self.profiler is None or step != self.stop - 1:
            return
        self._sync()
        wall_s = time.perf_counter() - self.start
        self.profiler.__exit__(None, None, None)
        kernels = [(e.time_range.start, e.time_range.end) for e in self.profiler.events()
                   if e.device_type == torch.autograd.DeviceType.CUDA]
        busy_s = busy_time_us(kernels) / 1e6
        sort = "self_cuda_time_total" if self.device.type == "cuda" else "self_cpu_time_total"
        table = self.profiler.key_averages().table(sort_by=sort, row_limit=20)
        self.summary = {"steps": [self.first, self.stop], "wall_s": wall_s,
                        "step_s": wall_s / (self.stop - self.first),
                        "gpu_busy_s": busy_s, "gpu_busy_fraction": busy_s / wall_s if kernels else None,
                        "device": torch.cuda.get_device_name(self.device) if self.device.type == "cuda"
                        else "cpu"}
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "profile.json").write_text(json.dumps(self.summary, indent=1))
        (self.out_dir / "profile.txt").write_text(json.dumps(self.summary) + "\n\n" + table)
        self.profiler = None
