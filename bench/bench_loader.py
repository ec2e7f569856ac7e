"""Input pipeline rate: training windows per second that one data-loader worker assembles (one thread, as the
trainer's workers run), for the synthetic world read back from its disk cache and for the same logs written
in the Argoverse 2 layout and read from disk, and the workers each needs to feed the trainer's throughput goals: the paper
preset at 15 steps/s of batch 1, the small preset at 60 steps/s of batch 2.

The logs are rendered once into a temporary folder (not timed in the rate), then ``--windows`` windows spread
over the dataset are assembled ``--repeats`` times; the median per window is reported. Before timing, the AV2
copy's first window must hold the synthetic one's sweeps (same point count per sweep).

    python bench/bench_loader.py [--preset paper] [--logs 1] [--duration 12] [--windows 12] [--markdown]
"""

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from uno.data.av2 import Av2Dataset
from uno.data.synthetic import SyntheticConfig, SyntheticDataset, SyntheticWorld
from uno.data.synthetic.export import write_av2_log
from uno.data.windows import spread_indices

GOALS = {"paper": 15 * 1, "small": 60 * 2}  # windows/s: steps/s x windows per step (the trainer's goals)


def window_ms(dataset, indices, repeats: int) -> float:
    """Median milliseconds to assemble one window of ``dataset`` (after one untimed pass)."""
    for i in indices:
        dataset[i]
    times = []
    for _ in range(repeats):
        for i in indices:
            t0 = time.perf_counter()
            dataset[i]
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(GOALS), default="paper")
    p.add_argument("--logs", type=int, default=1)
    p.add_argument("--duration", type=float, default=12.0, help="seconds of each synthetic log")
    p.add_argument("--windows", type=int, default=12, help="windows timed, spread over the dataset")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--markdown", action="store_true", help="accepted: the table is Markdown")
    a = p.parse_args()
    for name in ("logs", "windows", "repeats"):
        if getattr(a, name) < 1:
            p.error(f"argument --{name} must be >= 1, got {getattr(a, name)}")
    torch.set_num_threads(1)
    base = SyntheticConfig.preset(a.preset)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = replace(base, logs=a.logs, cache_dir=str(Path(tmp) / "cache"),
                      world=replace(base.world, duration_s=a.duration))
        t0 = time.perf_counter()
        synthetic = SyntheticDataset(cfg)
        synthetic.fill_cache(workers=1, progress=False)
        render_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(a.logs):
            write_av2_log(SyntheticWorld(cfg.seed + i, cfg), Path(tmp) / "av2")
        write_s = time.perf_counter() - t0
        av2 = Av2Dataset(Path(tmp) / "av2", cfg.window)
        if len(av2) != len(synthetic) or len(av2[0]["points"]) != len(synthetic[0]["points"]):
            raise RuntimeError(f"the AV2 copy does not hold the synthetic windows: {len(av2)} windows of "
                               f"{len(av2[0]['points'])} points, against {len(synthetic)} of "
                               f"{len(synthetic[0]['points'])}")
        indices = spread_indices(len(synthetic), min(a.windows, len(synthetic)))
        rows = [("synthetic, disk cache", window_ms(synthetic, indices, a.repeats)),
                ("AV2 layout (feather files)", window_ms(av2, indices, a.repeats))]
        points = len(synthetic[indices[0]]["points"])
    goal = GOALS[a.preset]
    print(f"{a.preset} preset, {a.logs} log(s) of {a.duration:g} s ({len(synthetic)} windows, {points} history "
          f"points in the first timed one); rendered and cached in {render_s:.1f} s, written as AV2 in "
          f"{write_s:.1f} s; one worker = one process, one thread; goal {goal} windows/s")
    print("| source | ms per window | windows/s per worker | workers for the goal |")
    print("|---|---:|---:|---:|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} | {1e3 / ms:.1f} | {goal * ms / 1e3:.1f} |")


if __name__ == "__main__":
    main()
