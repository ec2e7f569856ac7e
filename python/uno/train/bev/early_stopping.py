"""Early stopping of the BEV stage on a labelled validation split, with the best weights kept."""

import math
import time
from typing import Dict, List, Optional

import torch

from uno.train.bev.batch import bev_inputs
from uno.train.distributed import all_reduce_sum
from uno.train.trainer import Trainer, regular_checkpoint


class EarlyStopping:
    """The trainer's validator: mean BCE on fixed labelled validation queries at every checkpoint step.

    State (saved in the checkpoint): ``best_loss``, ``best_step``, ``bad`` (checks since the best),
    ``stopped``, ``history`` [(step, loss)] and ``best_model`` (the weights at ``best_step``)."""

    def __init__(self, samples: List[Dict], patience: int, min_delta: float, chunk: int = 65_536):
        self.samples, self.patience, self.min_delta, self.chunk = samples, patience, min_delta, chunk
        self.best_loss, self.best_step, self.bad, self.stopped = math.inf, 0, 0, False
        self.history: List[list] = []
        self.best_model: Optional[dict] = None
        self.deadline: Optional[float] = None

    @torch.no_grad()
    def loss(self, trainer: Trainer) -> float:
        """Mean BCE over every validation query of every window (windows split over processes)."""
        model, device, info = trainer.model, trainer.device, trainer.dist
        was_training = model.training
        model.eval()
        sums = torch.zeros(2, dtype=torch.float64, device=device)
        for s in self.samples[info.rank::info.world_size]:
            inputs = bev_inputs([s], device, s["queries"].to(device)[None])
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=trainer.bf16):
                z = model.encode(inputs["points"], inputs["points_batch"], 1)
                logits = torch.cat([model.decode(z, q) for q in inputs["queries"].split(self.chunk, 1)], 1)
            y = s["labels"].to(device)[None].float()
            sums += torch.stack([torch.nn.functional.binary_cross_entropy_with_logits(
                logits.float(), y, reduction="sum").double(), torch.tensor(float(y.numel()), device=device,
                                                                           dtype=torch.float64)])
        model.train(was_training)
        total, count = all_reduce_sum(sums, info).tolist()
        return total / count

    def __call__(self, trainer: Trainer, writer) -> bool:
        if self.stopped or not regular_checkpoint(trainer.step, trainer.cfg):
            return self.stopped or self._past_deadline()
        loss = self.loss(trainer)
        self.history.append([trainer.step, loss])
        if loss < self.best_loss - self.min_delta:
            self.best_loss, self.best_step, self.bad = loss, trainer.step, 0
            self.best_model = {k: v.detach().cpu().clone() for k, v in trainer.model.state_dict().items()}
        else:
            self.bad += 1
        self.stopped = self.bad >= self.patience
        if writer is not None:
            writer.add_scalar("val/loss", loss, trainer.step - 1)
            writer.add_scalar("val/best_loss", self.best_loss, trainer.step - 1)
        return self.stopped or self._past_deadline()

    def _past_deadline(self) -> bool:
        """A wall-clock pause (``deadline``, time.time() seconds): ends this fit after the checkpoint
        without marking the run stopped, so a resume continues it exactly."""
        return self.deadline is not None and time.time() > self.deadline

    def state_dict(self) -> dict:
        """The tracker's state for a checkpoint (best loss and step, patience count, history, best model)."""
        return {"best_loss": self.best_loss, "best_step": self.best_step, "bad": self.bad, "stopped": self.stopped,
                "history": self.history, "best_model": self.best_model}

    def load_state_dict(self, state: dict) -> None:
        """Restores the state of :meth:`state_dict`."""
        for key in ("best_loss", "best_step", "bad", "stopped", "history", "best_model"):
            setattr(self, key, state[key])
