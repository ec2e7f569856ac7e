"""Which device a run or an evaluation computes on."""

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
