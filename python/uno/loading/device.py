"""Which device a run or an evaluation computes on, and how many CPU threads it computes with."""

import os

import torch


def pick_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """``auto`` is this process's GPU when CUDA is available, else the CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("run.device is 'cuda' but torch sees no CUDA device")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, else every core of the host)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def size_threads(processes: int = 1) -> int:
    """Sets torch's intra-op threads for a run of ``processes`` processes on this host (torchrun's local
    world) and returns the count: every usable core, shared evenly among the processes.

    Data-loader workers are not subtracted: a worker (one thread, torch's default in workers) reads
    cached sweeps and is mostly idle, while a core left to it idles with it. ``OMP_NUM_THREADS``, when set,
    wins: whoever set it shares the cores with others (pytest-xdist, a benchmark, torchrun).
    """
    given = os.environ.get("OMP_NUM_THREADS", "").strip()
    threads = int(given) if given.isdigit() and int(given) > 0 else max(1, usable_cores() // max(1, processes))
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads
