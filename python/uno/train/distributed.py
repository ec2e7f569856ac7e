"""torch.distributed set-up from torchrun's environment: NCCL on GPUs, gloo on CPUs."""

import os
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist

from uno.loading.device import pick_device


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the run: rank, world size, local rank and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0 alone writes logs and checkpoints."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """Whether the run has more than one process."""
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistInfo:
    """Joins the process group torchrun describes (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
    ``MASTER_ADDR``, ``MASTER_PORT``); without those variables, a single process.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = pick_device(device, local_rank)
    if world_size > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo",
                                rank=rank, world_size=world_size)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=dev)


def all_reduce_sum(t: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Sum of ``t`` over processes (``t`` itself when there is one)."""
    if info.enabled:
        t = t.clone()
        dist.all_reduce(t)
    return t


def shutdown_distributed(info: DistInfo) -> None:
    """Leaves the process group. After a run that ended normally it first waits for every process (one
    that tears its connections down while another still writes its last checkpoint can abort in gloo's
    threads); called while an exception propagates (from a ``finally``), it leaves at once, since the
    other processes may never arrive."""
    if info.enabled and dist.is_initialized():
        if sys.exc_info()[0] is None:
            dist.barrier()
        dist.destroy_process_group()
