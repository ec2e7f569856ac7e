"""Exact resume: the resumed loss curve equals the uninterrupted one, bit for bit on CPU, also after
the training process is killed (SIGKILL) once a checkpoint exists.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from uno.loading.checkpoint import load_checkpoint

from _train_standin import make_trainer, tiny_config

STANDIN = Path(__file__).with_name("_train_standin.py")
STEPS = 14


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """(out_dir, trainer, losses) of a run that was never stopped."""
    out = tmp_path_factory.mktemp("uninterrupted")
    trainer = make_trainer(tiny_config(out, STEPS))
    return out, trainer, trainer.fit()


def test_resume_in_process_continues_bit_for_bit(tmp_path, uninterrupted):
    _, full, full_losses = uninterrupted

    first = make_trainer(tiny_config(tmp_path / "cut", STEPS))
    head = first.fit(until_step=6)
    # A fresh model and fresh RNG: everything must come from the checkpoint.
    torch.manual_seed(12345)
    second = make_trainer(tiny_config(tmp_path / "cut", STEPS), resume=True)
    assert second.step == 6
    tail = second.fit()

    assert head + tail == full_losses
    for (name, a), (_, b) in zip(full.model.state_dict().items(), second.model.state_dict().items()):
        assert torch.equal(a, b), name


def _start_training(out_dir, sleep):
    # The child computes with this process's thread count, so that its steps round as the uninterrupted
    # run's did whatever the caller set (pytest-xdist workers run with one thread).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "OMP_NUM_THREADS": str(torch.get_num_threads())}
    cmd = [sys.executable, str(STANDIN), str(out_dir), "--steps", str(STEPS), "--sleep", str(sleep)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _logged_losses(out_dir):
    acc = EventAccumulator(str(out_dir / "tb"))  # drops events the resumed run purged
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars("train/loss")]


def test_resume_after_sigkill_matches_the_uninterrupted_run(tmp_path, uninterrupted):
    ref_dir, _, _ = uninterrupted
    victim = _start_training(tmp_path, sleep=0.1)  # slow reads: it is still running when killed
    checkpoint = tmp_path / "checkpoint.pt"
    deadline = time.time() + 120
    while not checkpoint.exists() and victim.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL, victim.stdout.read().decode()
    killed_at = load_checkpoint(checkpoint)["step"]
    assert 0 < killed_at < STEPS  # it died mid-run

    make_trainer(tiny_config(tmp_path, STEPS), resume=True).fit()

    ref_losses, got_losses = _logged_losses(ref_dir), _logged_losses(tmp_path)
    assert [s for s, _ in ref_losses] == list(range(STEPS))
    assert got_losses == ref_losses
    ref_state = load_checkpoint(ref_dir / "checkpoint.pt")
    got_state = load_checkpoint(checkpoint)
    assert got_state["step"] == ref_state["step"] == STEPS
    for name, value in ref_state["model"].items():
        assert torch.equal(value, got_state["model"][name]), name
    assert torch.equal(ref_state["rng"][0]["torch"], got_state["rng"][0]["torch"])


def test_resumed_event_file_sorts_after_a_same_second_predecessor(tmp_path):
    # TensorBoard reads a run's event files in name order (creation second, host, pid, counter). A
    # predecessor from another process that started in this very second, with a larger pid, would
    # sort after a file created now; the trainer waits past that second first.
    from torch.utils.tensorboard import SummaryWriter

    from uno.train.trainer import _wait_past_event_files

    before = SummaryWriter(str(tmp_path))
    before.add_scalar("train/loss", 1.0, 0)
    before.close()
    (old,) = tmp_path.glob("events.out.tfevents.*")
    parts = old.name.split(".")
    parts[-2] = "9" * 12  # a pid that sorts after any real one
    predecessor = old.rename(tmp_path / ".".join(parts))
    _wait_past_event_files(tmp_path)
    resumed = SummaryWriter(str(tmp_path))
    resumed.close()
    names = sorted(p.name for p in tmp_path.glob("events.out.tfevents.*"))
    assert len(names) == 2 and names[0] == predecessor.name
