"""Timing and table printing shared by the bench_<op>.py scripts.

Every benchmark checks its op against the reference before timing, warms up, synchronizes and
reports the median of several runs. The reference column of a table is the fastest plain PyTorch a
user would write for the same result, timed in the same run (``fastest`` picks it among a few
plain variants, each checked first); ratios are quoted against it.
"""

import argparse
import statistics
import time
from typing import Callable, Dict, List, Optional, Tuple

import torch


# Also time uno_ext.reference, the readable reference the op is checked against, as an extra column.
UNO_REFERENCE = ("--uno-reference", "also time uno_ext.reference (extra column; slow on the CPU)")


def parse_args(description: str, switches: Tuple[Tuple[str, str], ...] = ()) -> argparse.Namespace:
    """The common flags, and ``switches``: a bench's own on/off flags, (flag, help) each (e.g.
    ``UNO_REFERENCE``)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scale", type=float, default=1.0, help="multiply the paper-scale sizes")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    for flag, help_text in switches:
        p.add_argument(flag, action="store_true", help=help_text)
    args = p.parse_args()
    if args.repeats < 1:
        p.error(f"argument --repeats must be >= 1, got {args.repeats}")
    if not args.scale > 0:
        p.error(f"argument --scale must be > 0, got {args.scale}")
    if args.threads:
        torch.set_num_threads(args.threads)
    return args


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def timeit(fn: Callable[[], object], device, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds (CUDA-synchronized)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def fastest(candidates: Dict[str, Callable[[], object]], device, repeats: int = 5,
            warmup: int = 1) -> Tuple[float, str]:
    """(median seconds, name) of the fastest of ``candidates`` (name -> callable)."""
    times = {name: timeit(fn, device, repeats, warmup) for name, fn in candidates.items()}
    name = min(times, key=times.get)
    return times[name], name


def copy_bandwidth(device, nbytes: Optional[int] = None) -> float:
    """Measured device-to-device copy bandwidth in bytes/s (read + write counted): 1 GiB copied on
    a GPU, 64 MiB (larger than the caches) on the CPU, unless ``nbytes`` says otherwise."""
    if nbytes is None:
        nbytes = (1 << 30) if torch.device(device).type == "cuda" else (64 << 20)
    src = torch.empty(nbytes // 4, dtype=torch.float32, device=device)
    dst = torch.empty_like(src)
    t = timeit(lambda: dst.copy_(src), device, repeats=10, warmup=2)
    return 2 * nbytes / t


class Table:
    """Rows of (op, size, ours, reference, ratio, GB/s, % of copy bandwidth[, uno_ext.reference],
    note). ``reference`` is the honest plain-PyTorch time the ratio is taken against; the
    ``uno_ext.reference`` column appears when some row has one."""

    def __init__(self, peak_bytes_per_s: Optional[float] = None):
        self.peak = peak_bytes_per_s
        self.rows: List[list] = []
        self.extra: List[Optional[float]] = []

    def add(self, op: str, size: str, ours_s: float, ref_s: Optional[float],
            bytes_moved: Optional[float] = None, note: str = "",
            uno_reference_s: Optional[float] = None) -> None:
        ratio = f"{ref_s / ours_s:.2f}x" if ref_s else "-"
        rate = bytes_moved / ours_s / 1e9 if bytes_moved else None
        gbs = "-" if rate is None else (f"{rate:.0f}" if rate >= 10 else f"{rate:.2f}")
        frac = f"{100 * bytes_moved / ours_s / self.peak:.0f}%" if bytes_moved and self.peak else "-"
        ref = f"{ref_s * 1e3:.3f}" if ref_s else "-"
        self.rows.append([op, size, f"{ours_s * 1e3:.3f}", ref, ratio, gbs, frac, note])
        self.extra.append(uno_reference_s)

    def print(self, markdown: bool = False) -> None:
        head = ["op", "size", "ours ms", "reference ms", "ratio", "GB/s", "% copy bw", "note"]
        rows = [list(r) for r in self.rows]
        if any(e is not None for e in self.extra):
            head.insert(7, "uno_ext.reference ms")
            for r, e in zip(rows, self.extra):
                r.insert(7, "-" if e is None else f"{e * 1e3:.3f}")
        if self.peak:
            print(f"copy bandwidth (read + write), measured in this run: {self.peak / 1e9:.0f} GB/s")
        if markdown:
            print("| " + " | ".join(head) + " |")
            print("|" + "---|" * len(head))
            for r in rows:
                print("| " + " | ".join(r) + " |")
            return
        rows = [head] + rows
        widths = [max(len(str(r[i])) for r in rows) for i in range(len(head))]
        for r in rows:
            print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def describe(device) -> str:
    d = torch.device(device)
    if d.type == "cuda":
        return torch.cuda.get_device_name(d)
    return f"CPU, {torch.get_num_threads()} threads"
