"""The training loop: AdamW + warm-up/cosine, bf16 autocast on GPU, gradient clipping, DDP,
TensorBoard scalars, tqdm progress, atomic checkpoints and exact resume; non-finite steps stop the
run or are skipped (``optim.nonfinite``, :mod:`uno.train.nonfinite`).
"""

import contextlib
import os
import random
import time
import warnings
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import uno_ext
from uno.loading.checkpoint import (
    CheckpointError,
    CheckpointWriteError,
    load_latest_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from uno.loading.config import TrainConfig
from uno.loading.device import pick_device, size_threads
from uno.train.distributed import DistInfo, all_reduce_sum
from uno.train.losses import class_hits, occupancy_bce
from uno.train.nonfinite import NonFiniteError, NonFiniteGuard, grad_norm
from uno.train.packing import pack_windows, unpack_windows
from uno.train.profiling import StepProfiler
from uno.train.sampler import StepBatchSampler
from uno.train.schedule import lr_at, make_optimizer, make_scheduler

# make_batch(samples, seeds, device) -> (inputs, labels): turns a list of window dicts into the model's
# inputs {"points", "points_batch", "batch_size", "queries" [B, Q, 4]} and bool labels [B, Q] (any
# labels of the logits' shape: the BCE is elementwise).
MakeBatch = Callable[[list, List[int], torch.device], tuple]
# validator(trainer, writer) -> stop: called at every checkpoint step before the checkpoint is written
# (writer: the TensorBoard SummaryWriter on rank 0, else None); it must not draw from the global RNG and
# must return the same answer on every process. Its state_dict() is saved in the checkpoint and given
# back to load_state_dict() on resume. True ends training after that checkpoint (early stopping).
Validator = Callable[["Trainer", Optional[SummaryWriter]], bool]


def _wait_past_event_files(tb_dir: Path) -> None:
    """Waits (at most a second) until the clock is past the creation second of every TensorBoard
    event file in ``tb_dir``. TensorBoard reads a run's files in name order, which starts with that
    second: a resumed run's file created in its predecessor's second could sort first and make the
    reader purge the resumed steps as out of order."""
    stamps = [f.name.split(".")[3] for f in tb_dir.glob("events.out.tfevents.*")]
    seconds = [int(t) for t in stamps if t.isdigit()]
    if seconds:
        time.sleep(max(0.0, max(seconds) + 1 - time.time()))


def mix_seed(*parts: int) -> int:
    """A well-mixed 63-bit seed from integers (run seed, step, slot, ...)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0] >> 1)


def seed_everything(seed: int) -> None:
    """Seeds torch (CPU and CUDA), NumPy and Python's ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def regular_checkpoint(step: int, cfg: TrainConfig) -> bool:
    """Whether ``step`` is one of the schedule's checkpoint steps (every ``run.checkpoint_every`` and the last): a
    validator measures there only, so that a run cut short by ``fit(until_step)`` and resumed makes the same
    checks as an uninterrupted one."""
    return step % cfg.run.checkpoint_every == 0 or step == cfg.optim.total_steps


def bce_objective(logits: torch.Tensor, labels: torch.Tensor) -> tuple:
    """UnO's objective: (mean BCE, class hits [2, 2])."""
    return occupancy_bce(logits, labels), class_hits(logits.detach(), labels)


class Trainer:
    """Trains ``model`` (``model(points, points_batch, batch_size, queries) -> logits [B, Q]``).

    The loss is ``objective(output, labels) -> (loss, hits [2, 2])``: the one given (e.g. a ray objective,
    ``uno.train.ray_batch``), else ``model.training_objective`` where the model defines one (a model trained
    on another signal, e.g. rendered depth), else :func:`bce_objective`.

    Seed (:func:`seed_everything`) before building the model so its initialisation is reproducible.
    With ``resume``, the newest readable of ``<run.out_dir>/checkpoint.pt`` and the checkpoint before
    it is loaded (with a warning naming the file and why, when it is the older one) and training
    continues exactly where that one stopped; without either, training starts at step 0.
    """

    def __init__(self, cfg: TrainConfig, model: torch.nn.Module, dataset: Dataset,
                 make_batch: MakeBatch, dist_info: Optional[DistInfo] = None, resume: bool = False,
                 validator: Optional[Validator] = None, objective: Optional[Callable] = None):
        self.cfg = cfg
        self.dist = dist_info or DistInfo(device=pick_device(cfg.run.device))
        self.device = self.dist.device
        if self.device.type == "cpu":  # every core computes, shared by this host's processes
            size_threads(int(os.environ.get("LOCAL_WORLD_SIZE", self.dist.world_size)) if self.dist.enabled else 1)
        self.model = model.to(self.device)
        self.net = (DistributedDataParallel(self.model, device_ids=[self.device.index]
                                            if self.device.type == "cuda" else None)
                    if self.dist.enabled else self.model)
        self.dataset = dataset
        self.make_batch = make_batch
        self.validator = validator
        self.objective = objective or getattr(model, "training_objective", bce_objective)
        self.optimizer = make_optimizer(self.model, cfg.optim)
        self.scheduler = make_scheduler(self.optimizer, cfg.optim)
        self.bf16 = cfg.run.precision == "bf16" or (cfg.run.precision == "auto"
                                                    and self.device.type == "cuda")
        self.out_dir = Path(cfg.run.out_dir)
        self.checkpoint_path = self.out_dir / "checkpoint.pt"
        self.step = 0
        self.guard = NonFiniteGuard(self.dist, skip=cfg.optim.nonfinite == "skip")
        self.skipped_steps = 0  # steps skipped for non-finite values, over the whole run
        compile_on = cfg.run.compile == "compiled" or (cfg.run.compile == "auto" and self.device.type == "cuda")
        self.compiled = torch.compile(self.net) if compile_on else None
        # Where the next step's batch is made while the current step runs (CUDA only).
        self.side_stream = torch.cuda.Stream(self.device) if self.device.type == "cuda" else None
        # Processes draw different dropout masks; the model's initialisation came before this.
        seed_everything(mix_seed(cfg.run.seed, 1, self.dist.rank))
        if resume:
            self.resume_latest()

    @property
    def windows_per_step(self) -> int:
        """Windows this process trains on per update: batch size x accumulation micro-batches."""
        return self.cfg.data.batch_size * self.cfg.optim.accumulation

    # --- one step ---------------------------------------------------------------------------

    def prepare(self, samples: list, step: int) -> list:
        """The micro-batches of one update, each ``(inputs, labels)`` on the device, made by
        ``make_batch`` from this process's windows with the step's seeds.

        On CUDA this runs on a side stream, so the host-to-device copies and the pseudo-label
        sampling of the next step overlap the current step's kernels; :meth:`train_step` makes the
        compute stream wait for it.
        """
        per_rank, parts = len(samples), self.cfg.optim.accumulation
        # Seeds by global slot: process r's j-th window has the slot a single process would give it.
        seeds = [mix_seed(self.cfg.run.seed, step, j * self.dist.world_size + self.dist.rank)
                 for j in range(per_rank)]
        size = -(-per_rank // parts)
        stream = self.side_stream
        with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
            batches = [(self.make_batch(samples[i:i + size], seeds[i:i + size], self.device),
                        min(i + size, per_rank) - i) for i in range(0, per_rank, size)]
        return _Prepared(batches, per_rank, stream)

    def train_step(self, samples, step: int) -> tuple:
        """One update on this process's windows (a list of window dicts, or the result of
        :meth:`prepare`); returns (loss, class hits [2, 2]), detached, on the device.

        The windows are processed in ``optim.accumulation`` micro-batches whose gradients add up to
        the gradient of the mean loss over all of them (DDP synchronises only the last).
        """
        prepared = samples if isinstance(samples, _Prepared) else self.prepare(samples, step)
        prepared.wait(self.device)
        self.optimizer.zero_grad(set_to_none=True)
        loss_sum, hits = 0.0, 0
        for k, ((inputs, labels), count) in enumerate(prepared.batches):
            last = k == len(prepared.batches) - 1
            with contextlib.ExitStack() as stack:
                if self.dist.enabled and not last:
                    stack.enter_context(self.net.no_sync())
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                    logits = self.forward(inputs)
                loss, batch_hits = self.objective(logits, labels)
                loss = loss * (count / prepared.windows)
                loss.backward()
            loss_sum = loss_sum + loss.detach()
            hits = hits + batch_hits
        norm = grad_norm(self.model.parameters(), self.cfg.optim.grad_clip)
        self.last_bad = self.guard.observe(step, loss_sum, norm)
        self.guard.step(self.optimizer, self.last_bad)
        self.scheduler.step()
        return loss_sum, hits

    def forward(self, inputs: dict) -> torch.Tensor:
        """Logits [B, Q] of the (compiled, when ``run.compile`` asks) network on a micro-batch."""
        if self.compiled is not None:
            torch._dynamo.mark_dynamic(inputs["points"], 0)  # the point count changes every step
            torch._dynamo.mark_dynamic(inputs["points_batch"], 0)
            return self.compiled(inputs["points"], inputs["points_batch"], inputs["batch_size"],
                                 inputs["queries"])
        return self.net(inputs["points"], inputs["points_batch"], inputs["batch_size"], inputs["queries"])

    # --- the loop ---------------------------------------------------------------------------

    def fit(self, until_step: Optional[int] = None) -> List[float]:
        """Trains from ``self.step`` to ``until_step`` (default: ``optim.total_steps``), or until the
        validator (if any) asks to stop at a checkpoint step.

        Returns this process's loss at each step it ran. The next step's batch is prepared while
        the current step runs, and nothing in a step waits for the GPU (value checks are off; the
        logged scalars are read every ``run.log_every`` steps).
        """
        run, end = self.cfg.run, min(until_step or self.cfg.optim.total_steps, self.cfg.optim.total_steps)
        sampler = StepBatchSampler(len(self.dataset), self.windows_per_step, self.dist.rank,
                                   self.dist.world_size, run.seed, start_step=self.step)
        # A private generator: creating the loader must not draw from the global RNG being resumed.
        workers = self.cfg.data.num_workers
        loader = DataLoader(self.dataset, batch_sampler=sampler, collate_fn=pack_windows if workers else list,
                            num_workers=workers, generator=torch.Generator().manual_seed(run.seed),
                            pin_memory=self.device.type == "cuda")
        writer = None
        if self.dist.is_main:
            _wait_past_event_files(self.out_dir / "tb")
            writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=self.step)
        bar = tqdm(total=end, initial=self.step, desc="train", unit="step",
                   disable=not (self.dist.is_main and run.progress))
        self.model.train()
        losses, window = [], _Window(self.device)
        profiler = StepProfiler(run.profile_steps, self.out_dir, self.device)
        batches = map(unpack_windows, loader)
        with uno_ext.value_checks(False):
            upcoming = self.prepare(next(batches), self.step) if self.step < end else None
            for step in range(self.step, end):
                current = upcoming
                profiler.before(step)
                loss, hits = self.train_step(current, step)
                upcoming = self.prepare(next(batches), step + 1) if step + 1 < end else None
                profiler.after(step)
                losses.append(loss)
                window.add(loss, hits, current.windows, ok=~self.last_bad)
                self.step = step + 1
                bar.update(1)
                if self.step % run.log_every == 0 or self.step % run.checkpoint_every == 0 or self.step == end:
                    self._check_nonfinite(writer)  # before any checkpoint of these steps is written
                if self.step % run.log_every == 0 or self.step == end:
                    scalars = window.flush(self.dist)
                    if writer is not None:
                        scalars["lr"] = lr_at(step, self.cfg.optim)
                        scalars["skipped_steps"] = self.skipped_steps
                        for name, value in scalars.items():
                            writer.add_scalar(f"train/{name}", value, step)
                        bar.set_postfix(loss=f"{scalars['loss']:.4f}")
                if self.step % run.checkpoint_every == 0 or self.step == end:
                    stop = self.validator is not None and self.validator(self, writer)
                    if writer is not None:
                        writer.flush()  # the logs of every checkpointed step survive a crash
                    self.save(self.checkpoint_path)
                    if stop:
                        break
        bar.close()
        if writer is not None:
            writer.close()
        return [float(x) for x in losses]

    def _check_nonfinite(self, writer) -> None:
        """Acts on the steps with a non-finite loss or gradient since the last check: stops the run
        (``optim.nonfinite=stop``) or counts and warns (``skip``). One small device-to-host copy."""
        count, first = self.guard.report()
        if count == 0:
            return
        where = (f"step {first} (windows {self.windows_of_step(first)} of the dataset)"
                 + (f" and {count - 1} later steps" if count > 1 else ""))
        if not self.guard.skip:
            if writer is not None:
                writer.flush()
            kept = (f"'{self.checkpoint_path}' holds an earlier step" if self.checkpoint_path.exists()
                    else "no checkpoint was written")
            raise NonFiniteError(
                f"non-finite loss or gradient at {where}; stopped before writing a checkpoint of "
                f"them ({kept}). Set optim.nonfinite=skip to skip such steps instead")
        self.skipped_steps += count
        warnings.warn(f"skipped the update of {where}: non-finite loss or gradient; "
                      f"{self.skipped_steps} steps skipped in this run", stacklevel=2)

    def windows_of_step(self, step: int) -> List[int]:
        """Dataset indices of the windows that all processes train on at ``step``."""
        return [i for rank in range(self.dist.world_size)
                for i in next(iter(StepBatchSampler(len(self.dataset), self.windows_per_step, rank,
                                                    self.dist.world_size, self.cfg.run.seed,
                                                    start_step=step)))]

    # --- checkpoints ------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """Collects every process's RNG state, then rank 0 writes the checkpoint atomically (the one
        it replaces kept as the previous); a failed write stops every process with rank 0's error."""
        rngs = [None] * self.dist.world_size
        if self.dist.enabled:
            dist.all_gather_object(rngs, rng_state(self.device))
        else:
            rngs = [rng_state(self.device)]
        error = None
        if self.dist.is_main:
            try:
                self._write(path, rngs)
            except (CheckpointWriteError, ValueError) as e:
                error = e
        if self.dist.enabled:  # the others would wait for rank 0 in their next collective forever
            message = [None if error is None else str(error)]
            dist.broadcast_object_list(message, src=0)
            if error is None and message[0] is not None:
                raise CheckpointWriteError(f"rank 0: {message[0]}")
        if error is not None:
            raise error

    def _write(self, path: Path, rngs: list) -> None:
        save_checkpoint(path, {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "sampler": {"world_size": self.dist.world_size, "batch_size": self.windows_per_step,
                        "seed": self.cfg.run.seed, "next_step": self.step},
            "rng": rngs,
            "config": self.cfg.to_dict(),
            "skipped_steps": self.skipped_steps,
            "validator": self.validator.state_dict() if self.validator is not None else None,
        }, keep_previous=True)

    def resume_latest(self) -> None:
        """Restores the newest readable checkpoint of this run, if there is one (class docstring)."""
        found = load_latest_checkpoint(self.checkpoint_path)
        if found is None:
            return
        state, path, notes = found
        self._restore(state, path)
        if notes and self.dist.is_main:
            warnings.warn(f"resuming from '{path}' (step {self.step}): " + "; ".join(notes),
                          stacklevel=2)

    def _restore(self, state: dict, path: Path) -> None:
        """Restores a checkpoint written by :meth:`save` with the same processes and batch."""
        expected = {"world_size": self.dist.world_size, "batch_size": self.windows_per_step,
                    "seed": self.cfg.run.seed}
        found = {k: state["sampler"].get(k) for k in expected}
        if found != expected:
            raise CheckpointError(f"checkpoint '{path}' was written by a run with {found}; this run has "
                                  f"{expected}, so its data order would not continue exactly")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.skipped_steps = int(state.get("skipped_steps", 0))
        if self.validator is not None and state.get("validator") is not None:
            self.validator.load_state_dict(state["validator"])
        set_rng_state(state["rng"][self.dist.rank], self.device)


class _Prepared:
    """One update's micro-batches ``[((inputs, labels), windows)]``, made on ``stream`` (or None)."""

    def __init__(self, batches: list, windows: int, stream):
        self.batches, self.windows, self.stream = batches, windows, stream

    def wait(self, device: torch.device) -> None:
        """Makes the current stream wait for the side stream that made the batches, and tells the
        allocator that their memory is now used on the current stream."""
        if self.stream is None:
            return
        current = torch.cuda.current_stream(device)
        current.wait_stream(self.stream)
        for (inputs, labels), _ in self.batches:
            for t in [labels, *inputs.values()]:
                if torch.is_tensor(t) and t.is_cuda:
                    t.record_stream(current)
        self.stream = None


class _Window:
    """Sums of the logged quantities since the last flush; skipped steps count only as time."""

    def __init__(self, device: torch.device):
        # loss, updated steps, hits [2, 2], all steps
        self.sums = torch.zeros(7, dtype=torch.float64, device=device)
        self.samples = 0
        self.start = time.perf_counter()

    def add(self, loss: torch.Tensor, hits: torch.Tensor, samples: int, ok: torch.Tensor) -> None:
        """``ok``: bool [] on the device, False for a step whose values are left out (not finite)."""
        one = torch.ones_like(loss, dtype=torch.float64).view(1)
        kept = torch.cat([loss.double().view(1), one, hits.double().flatten()])
        self.sums += torch.cat([torch.where(ok, kept, 0.0), one])
        self.samples += samples

    def flush(self, info: DistInfo) -> dict:
        """Averages over the window and the processes; resets the window."""
        loss, steps, pos_right, pos_total, neg_right, neg_total, all_steps = \
            all_reduce_sum(self.sums, info).tolist()
        elapsed = time.perf_counter() - self.start
        scalars = {
            "loss": loss / steps if steps else float("nan"),
            "accuracy_positive": pos_right / max(pos_total, 1.0),
            "accuracy_negative": neg_right / max(neg_total, 1.0),
            "samples_per_s": self.samples * info.world_size / elapsed,
            "step_time_s": elapsed / max(all_steps / info.world_size, 1.0),
        }
        if info.device.type == "cuda":  # this process's peak, GiB
            scalars["peak_memory_gib"] = torch.cuda.max_memory_allocated(info.device) / 2**30
        self.sums.zero_()
        self.samples, self.start = 0, time.perf_counter()
        return scalars
