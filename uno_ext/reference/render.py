"""Pure-PyTorch reference of ``render_depth`` (what the tests and the benchmark compare against)."""

import torch


def render_depth(occ: torch.Tensor, step: float, mode: str, tau: float = 0.5) -> torch.Tensor:
    """Same contract as :func:`uno_ext.render_depth`: ``occ [R, S]``, sample ``i`` at ``step * i`` m."""
    samples = occ.shape[1]
    depth = torch.arange(samples, dtype=occ.dtype, device=occ.device) * step
    if mode == "threshold":
        above = occ > tau
        first = above.to(torch.uint8).argmax(1)  # argmax returns the first maximal index
        last = torch.full_like(first, samples - 1)
        return depth[torch.where(above.any(1), first, last)]
    if mode == "expected":
        transmittance = torch.cumprod(1 - occ, 1)
        transmittance = torch.cat([torch.ones_like(occ[:, :1]), transmittance[:, :-1]], 1)
        return (depth * transmittance * occ).sum(1)
    if mode == "free_space":
        return 1 - torch.cummax(occ, 1).values
    raise ValueError(f"render_depth: argument 'mode' unknown, got {mode!r}")
