"""Trainer faults: a corrupt newest checkpoint, non-finite losses and gradients, a disk
that fills up while a checkpoint is written. Each fails loudly or recovers, never silently."""

import errno
import io
import math
import re
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from uno.loading.checkpoint import load_checkpoint
from uno.loading.checkpoint import CheckpointError, CheckpointWriteError, previous_path, save_checkpoint
from uno.train.distributed import DistInfo
from uno.train.nonfinite import NonFiniteError, NonFiniteGuard
from uno.train.schedule import make_scheduler
from uno.train.trainer import Trainer, seed_everything

from _train_standin import TinyModel, TinyWindows, make_batch, make_trainer, tiny_config


class PoisonedWindows(TinyWindows):
    """TinyWindows whose windows in ``poison`` hold a NaN point; ``served`` records the indices read."""

    def __init__(self, poison=()):
        super().__init__()
        self.poison, self.served = set(poison), []

    def __getitem__(self, i):
        self.served.append(i)
        sample = super().__getitem__(i)
        if i in self.poison:
            sample["points"][0, 0] = float("nan")
        return sample


def _trainer(cfg, poison=(), fused=False, resume=False):
    seed_everything(cfg.run.seed)
    trainer = Trainer(cfg, TinyModel(), PoisonedWindows(poison), make_batch)
    # Both of the guard's paths (uno.train.nonfinite): the fused AdamW skips on the device, the per-tensor one
    # is skipped by the host reading the flag. The optimizer is chosen before a resume restores its state.
    trainer.optimizer = torch.optim.AdamW(trainer.model.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                          weight_decay=cfg.optim.weight_decay, fused=fused, foreach=not fused)
    trainer.scheduler = make_scheduler(trainer.optimizer, cfg.optim)
    if resume:
        trainer.resume_latest()
    return trainer


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    """(losses, windows served per step) of 8 clean steps, batch 2."""
    trainer = _trainer(tiny_config(tmp_path_factory.mktemp("clean"), 8))
    losses = trainer.fit()
    served = trainer.dataset.served
    return losses, [served[2 * s:2 * s + 2] for s in range(8)]


# --- 11: a corrupt newest checkpoint ----------------------------------------------------------

def test_corrupt_newest_checkpoint_resumes_from_the_previous_one(tmp_path, clean_run):
    losses, _ = clean_run
    _trainer(tiny_config(tmp_path, 8)).fit()  # checkpoints at steps 4 and 8
    newest, older = tmp_path / "checkpoint.pt", previous_path(tmp_path / "checkpoint.pt")
    assert load_checkpoint(newest)["step"] == 8 and load_checkpoint(older)["step"] == 4
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])

    with pytest.warns(UserWarning, match=rf"resuming from '{older}' \(step 4\): checkpoint '{newest}' "
                                         r"is truncated or corrupt"):
        resumed = _trainer(tiny_config(tmp_path, 8), resume=True)
    assert resumed.step == 4
    assert resumed.fit() == losses[4:]  # an exact resume from the older checkpoint


def test_resume_says_why_when_no_checkpoint_reads(tmp_path):
    _trainer(tiny_config(tmp_path, 8)).fit()
    newest, older = tmp_path / "checkpoint.pt", previous_path(tmp_path / "checkpoint.pt")
    newest.write_bytes(b"not a checkpoint")
    older.write_bytes(newest.read_bytes()[:5])
    with pytest.raises(CheckpointError, match=rf"no readable checkpoint to resume from: checkpoint "
                                              rf"'{newest}' is truncated .*; "
                                              rf"checkpoint '{older}' is truncated"):
        _trainer(tiny_config(tmp_path, 8), resume=True)
    # A save interrupted between its two renames leaves only the older file: it is used.
    newest.unlink()
    _trainer(tiny_config(tmp_path / "b", 4)).fit()
    (tmp_path / "b" / "checkpoint.pt").rename(older)
    with pytest.warns(UserWarning, match=r"\(step 4\): checkpoint .* does not exist \(a save stopped"):
        assert _trainer(tiny_config(tmp_path, 8), resume=True).step == 4


# --- 13: the disk fills up during a checkpoint ------------------------------------------------

def test_disk_full_during_a_checkpoint_keeps_the_previous_ones_and_stops_clearly(tmp_path, monkeypatch):
    _trainer(tiny_config(tmp_path, 8)).fit(until_step=8)  # checkpoints of steps 4 and 8
    newest, older = tmp_path / "checkpoint.pt", previous_path(tmp_path / "checkpoint.pt")
    before = {p: p.read_bytes() for p in (newest, older)}
    real_save = torch.save

    def fills_the_disk(obj, f):  # writes half the bytes, then the disk is full
        buf = io.BytesIO()
        real_save(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", fills_the_disk)
    trainer = _trainer(tiny_config(tmp_path, 12), resume=True)
    with pytest.raises(CheckpointWriteError, match=rf"could not write the checkpoint of step 12 to "
                                                   rf"'{newest}' \(\[Errno 28\] No space left on device\); "
                                                   r"the checkpoints already in .* are unchanged"):
        trainer.fit()
    monkeypatch.undo()
    assert {p: p.read_bytes() for p in (newest, older)} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.previous.pt", "checkpoint.pt", "tb"]
    assert load_checkpoint(newest)["step"] == 8


def _rank_with_a_full_disk(rank, port, out_dir):
    import os

    from uno.train import init_distributed, shutdown_distributed

    os.environ.update(RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    info = init_distributed("cpu")
    if rank == 0:
        real_save = torch.save

        def full(obj, f, *args, **kwargs):  # checkpoint files only: pickling tensors saves too
            if ".tmp" in str(getattr(f, "name", "")):
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_save(obj, f, *args, **kwargs)
        torch.save = full
    try:
        make_trainer(tiny_config(out_dir, 4, "data.batch_size=1"), dist_info=info).fit()
    except CheckpointWriteError as e:
        (Path(out_dir) / f"rank{rank}.txt").write_text(str(e))
    finally:
        shutdown_distributed(info)


def test_disk_full_under_ddp_stops_every_process(tmp_path):
    import socket
    import time

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.start_processes(_rank_with_a_full_disk, args=(port, str(tmp_path)), nprocs=2, join=False,
                             start_method="spawn")
    deadline = time.time() + 120
    while not ctx.join(timeout=1):
        if time.time() > deadline:  # rank 1 waiting for rank 0 in a collective: the bug
            for p in ctx.processes:
                p.kill()
            pytest.fail("a process hung after rank 0 failed to write the checkpoint")
    assert "could not write the checkpoint of step 4" in (tmp_path / "rank0.txt").read_text()
    assert (tmp_path / "rank1.txt").read_text().startswith("rank 0: could not write the checkpoint")


# --- 12: non-finite losses and gradients -------------------------------------------------------

def test_guard_flags_on_the_device_and_reports_the_first_bad_step():
    guard = NonFiniteGuard(DistInfo(), skip=True)
    one, nan, inf = torch.tensor(1.0), torch.tensor(math.nan), torch.tensor(math.inf)
    flags = [guard.observe(s, loss, norm).item()
             for s, (loss, norm) in enumerate([(one, one), (one, inf), (nan, one), (one, one), (inf, nan)])]
    assert flags == [False, True, True, False, True]
    assert guard.report() == (3, 1)
    assert guard.report() == (0, -1)  # reset
    guard.observe(7, one, nan)
    assert guard.report() == (1, 7)


def test_fused_adamw_update_is_skipped_on_the_device_without_a_host_sync(device):
    from uno.train.nonfinite import grad_norm

    torch.manual_seed(0)
    model = torch.nn.Linear(8, 4).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.1, fused=True)
    guard = NonFiniteGuard(DistInfo(device=torch.device(device)), skip=True)
    x = torch.randn(16, 8, device=device)

    def one_step(step, poison):
        opt.zero_grad(set_to_none=True)
        loss = model(x).pow(2).mean() * (math.nan if poison else 1.0)
        loss.backward()
        guard.step(opt, guard.observe(step, loss, grad_norm(model.parameters(), 1.0)))

    one_step(0, poison=False)  # the optimizer's state exists from here on
    before = [t.clone() for t in [*model.parameters(), *(v for s in opt.state.values() for v in s.values())]]
    if device == "cuda":  # any host read of a device value raises
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
    try:
        one_step(1, poison=True)
    finally:
        if device == "cuda":
            torch.cuda.set_sync_debug_mode(0)
    after = [*model.parameters(), *(v for s in opt.state.values() for v in s.values())]
    assert all(torch.equal(a, b) for a, b in zip(before, after))  # weights, moments, step count
    one_step(2, poison=False)
    assert not torch.equal(next(model.parameters()), before[0])
    assert guard.report() == (1, 1)


@pytest.mark.parametrize("clip", ["1.0", "0"], ids=["clipped", "unclipped"])
def test_nonfinite_step_stops_the_run_naming_step_and_windows(tmp_path, clean_run, clip):
    _, windows = clean_run
    bad = windows[5][0]  # first read at step 5 (12 windows, 6 steps per epoch)
    assert all(bad not in w for w in windows[:5])
    # Checked at steps 4 (checkpoint) and 7 (log): the device-side record names step 5 at step 7.
    cfg = tiny_config(tmp_path, 12, "run.log_every=7", f"optim.grad_clip={clip}")
    with pytest.raises(NonFiniteError, match=rf"non-finite loss or gradient at step 5 \(windows "
                                             rf"{re.escape(str(windows[5]))} of the dataset\)"
                                             r"( and \d later steps)?; stopped before writing a checkpoint"):
        _trainer(cfg, poison=[bad]).fit()
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["step"] == 4  # steps 8 and 12 were never checkpointed
    assert all(torch.isfinite(v).all() for v in state["model"].values())


@pytest.mark.parametrize("fused", [False, True], ids=["foreach", "fused"])
def test_nonfinite_step_is_skipped_counted_and_logged_when_asked(tmp_path, clean_run, fused):
    _, windows = clean_run
    bad = windows[5][0]
    cfg = tiny_config(tmp_path, 8, "optim.nonfinite=skip")
    trainer = _trainer(cfg, poison=[bad], fused=fused)
    trainer.fit(until_step=5)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    opt_before = {i: {k: v.clone() for k, v in s.items()}
                  for i, s in trainer.optimizer.state_dict()["state"].items()}
    with pytest.warns(UserWarning, match=rf"skipped the update of step 5 \(windows "
                                         rf"{re.escape(str(windows[5]))} of the "
                                         r"dataset\): non-finite loss or gradient; 1 steps skipped"):
        losses = trainer.fit(until_step=6)
    assert math.isnan(losses[0])
    for k, v in trainer.model.state_dict().items():  # the update of step 5 did not happen
        assert torch.equal(v, before[k]), k
    for i, s in trainer.optimizer.state_dict()["state"].items():
        for k, v in s.items():
            assert torch.equal(v, opt_before[i][k]), (i, k)
    assert all(math.isfinite(x) for x in trainer.fit())  # steps 6, 7: training goes on
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["step"] == 8 and state["skipped_steps"] == 1
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    logged = [(e.step, e.value) for e in acc.Scalars("train/skipped_steps")]
    assert logged == [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (5, 1), (6, 1), (7, 1)]
    assert _trainer(cfg, resume=True).skipped_steps == 1  # the count survives a resume


def test_a_checkpoint_with_nonfinite_weights_is_never_written(tmp_path):
    model = TinyModel()
    with torch.no_grad():
        model.head[0].weight[0, 0] = float("inf")
    state = {"model": model.state_dict(), "optimizer": {}, "scheduler": {}, "step": 3, "sampler": {},
             "rng": [], "config": {}}
    with pytest.raises(ValueError, match=r"step 3's model has non-finite weights in \['head.0.weight'\]"):
        save_checkpoint(tmp_path / "c.pt", state)
    assert not (tmp_path / "c.pt").exists()
