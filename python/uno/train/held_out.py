"""A world model's own training objective on fixed held-out windows, measured at every checkpoint step, and the
convergence rule read from it: the objective changes by less than a tolerance over the last doubling of steps.

``run.validation_windows=N`` turns it on in ``uno train``: N windows spread over ``run.validation_logs``
synthetic logs of seeds no training or test log uses (or over the folder ``run.validation_root`` of real
data), each with its own fixed seed, scored with the run's ``make_batch`` and objective (UnO's BCE on its
pseudo-labels, a ray objective's loss, the 4D-Occ-style model's rendering loss). TensorBoard gets
``val/objective``; the checkpoint keeps the history.
"""

import math
from typing import Dict, List, Optional, Sequence

import torch

from uno.train.distributed import all_reduce_sum
from uno.train.trainer import regular_checkpoint

VALIDATION_SEED_OFFSET = 30_000  # validation logs: seeds no training (+0), test (+10 000) or BEV (+20 000) log uses


class HeldOutObjective:
    """The trainer's validator (``Trainer(validator=...)``): the mean objective over ``samples`` (window dicts)
    at every regular checkpoint step, window i with seed ``seed + i``; it never stops a run.

    State (saved in the checkpoint): ``history`` [[step, value], ...]."""

    def __init__(self, samples: Sequence[Dict], seed: int):
        if not samples:
            raise ValueError("HeldOutObjective: argument 'samples' is empty: give at least one held-out window")
        self.samples, self.seed = list(samples), seed
        self.history: List[list] = []

    @torch.no_grad()
    def value(self, trainer) -> float:
        """Mean objective over the windows (split over processes), in eval mode, as the training step computes
        it (same precision)."""
        model, device, info = trainer.model, trainer.device, trainer.dist
        was_training = model.training
        model.eval()
        sums = torch.zeros(2, dtype=torch.float64, device=device)
        for i in range(info.rank, len(self.samples), info.world_size):
            inputs, labels = trainer.make_batch([self.samples[i]], [self.seed + i], device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=trainer.bf16):
                logits = model(inputs["points"], inputs["points_batch"], inputs["batch_size"], inputs["queries"])
            loss, _ = trainer.objective(logits, labels)
            sums += torch.stack([loss.detach().double(), torch.ones((), dtype=torch.float64, device=device)])
        model.train(was_training)
        total, count = all_reduce_sum(sums, info).tolist()
        return total / count

    def __call__(self, trainer, writer) -> bool:
        if regular_checkpoint(trainer.step, trainer.cfg) and not (self.history and self.history[-1][0] == trainer.step):
            value = self.value(trainer)
            self.history.append([trainer.step, value])
            if writer is not None:
                writer.add_scalar("val/objective", value, trainer.step - 1)
        return False

    def state_dict(self) -> dict:
        """What a resume needs: the history so far."""
        return {"history": self.history}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`'s history."""
        self.history = [list(h) for h in state["history"]]


def change_over_last_doubling(history: Sequence[Sequence[float]]) -> Optional[float]:
    """|v(S) - v(S')| / |v(S)| between the last entry (step S) and the entry at the largest recorded step
    S' <= S / 2 of ``history`` [[step, value], ...]; None when no entry is that early."""
    if not history:
        return None
    last_step, last = history[-1]
    earlier = [v for s, v in history if s <= last_step / 2]
    if not earlier or last == 0 or not math.isfinite(last):
        return None
    return abs(last - earlier[-1]) / abs(last)


def converged(history: Sequence[Sequence[float]], tolerance: float = 0.03) -> bool:
    """Whether the objective changed by less than ``tolerance`` (relative) over the last doubling of steps."""
    change = change_over_last_doubling(history)
    return change is not None and change < tolerance
