"""Non-finite losses and gradients: found on the device, acted on at the trainer's log boundaries.

A NaN or an infinity in a step's loss or global gradient norm must neither pass silently nor reach a
checkpoint. Checking it per step with ``.item()`` would make the host wait for the GPU every step, so:

- :meth:`NonFiniteGuard.observe` computes the step's flag on the device (``isfinite`` of the loss and
  of the gradient norm that ``clip_grad_norm_`` returns anyway; under DDP the flag is all-reduced so
  every process decides alike, asynchronously), counts it, and records the *first* bad step since
  the last report in a device tensor (``torch.where``, no host read).
- :meth:`NonFiniteGuard.step` applies the update. With ``optim.nonfinite=skip`` the update of a bad
  step must vanish without the host knowing: a fused optimizer (``AdamW(fused=True)``) takes the
  flag as its ``found_inf``, as under ``GradScaler``, and its kernel then leaves the weights, the
  moments and the step count untouched, all on the device. Another optimizer keeps its step count on
  the host, so there the flag is read (one sync per step, in skip mode only). With ``stop`` a fused
  optimizer is masked the same way (free, keeps the weights finite); another one steps as usual:
  the run stops at the next report anyway.
- :meth:`NonFiniteGuard.report` reads the count and the first bad step (one small copy), at the
  boundaries where the trainer already synchronises: logging and checkpoints. The trainer then stops
  (``stop``: :class:`NonFiniteError` naming the step and its windows, before any checkpoint is
  written) or warns and logs the count (``skip``).
"""

from typing import Tuple

import torch
import torch.distributed as dist

from uno.train.distributed import DistInfo


class NonFiniteError(RuntimeError):
    """A training step had a non-finite loss or gradient (``optim.nonfinite=stop``)."""


class NonFiniteGuard:
    """Device-side record of the steps whose loss or gradient norm was not finite.

    ``skip``: drop the update of such steps (``optim.nonfinite=skip``) rather than only record them.
    """

    def __init__(self, info: DistInfo, skip: bool):
        self.info = info
        self.skip = skip
        self.first_bad = torch.full((), -1, dtype=torch.int64, device=info.device)
        self.count = torch.zeros((), dtype=torch.int64, device=info.device)

    def observe(self, step: int, loss: torch.Tensor, grad_norm: torch.Tensor) -> torch.Tensor:
        """The step's flag (bool [] on the device, True = not finite), recorded; no host sync."""
        bad = ~(torch.isfinite(loss.detach()) & torch.isfinite(grad_norm.detach()))
        if self.info.enabled:  # one process's NaN loss is every process's skipped step
            flag = bad.to(torch.int32)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            bad = flag.bool()
        self.first_bad = torch.where(bad & (self.first_bad < 0), step, self.first_bad)
        self.count += bad
        return bad

    def step(self, optimizer: torch.optim.Optimizer, bad: torch.Tensor) -> None:
        """``optimizer.step()``, without the update when ``bad`` is set (and masking was asked for
        or is free; module docstring)."""
        if getattr(optimizer, "_step_supports_amp_scaling", False):  # fused: found_inf on the device
            optimizer.found_inf = bad.to(torch.float32)
            optimizer.step()
        elif not self.skip or not bool(bad):
            optimizer.step()

    def report(self) -> Tuple[int, int]:
        """(bad steps since the last report, the first of them or -1); resets the record."""
        count, first = torch.stack([self.count, self.first_bad]).tolist()
        self.count.zero_()
        self.first_bad.fill_(-1)
        return int(count), int(first)


def grad_norm(parameters, max_norm: float) -> torch.Tensor:
    """The global gradient norm (a device tensor), clipping to ``max_norm`` when it is > 0 (the norm
    ``clip_grad_norm_`` computes anyway; with clipping off, one foreach norm more per step)."""
    params = [p for p in parameters if p.grad is not None]
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    if not params:
        return torch.zeros(())
    return torch.nn.utils.get_total_norm([p.grad for p in params])
