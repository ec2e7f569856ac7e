"""DDP on CPU (gloo): two processes with one window each train exactly like one process with two,
only rank 0 writes logs and checkpoints, and gradient accumulation gives the same updates as a
larger batch, alone or under DDP.
"""

import os
import socket

import torch
import torch.multiprocessing as mp

from uno.loading.checkpoint import load_checkpoint
from uno.train import init_distributed, shutdown_distributed
from uno.train import trainer as trainer_module

from _train_standin import make_trainer, tiny_config

STEPS = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank, world_size, port, out_dir, overrides=("data.batch_size=1",)):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    info = init_distributed("cpu")
    if not info.is_main:
        def refuse(*args, **kwargs):
            raise AssertionError(f"rank {rank} tried to write")
        trainer_module.save_checkpoint = refuse
        trainer_module.SummaryWriter = refuse
    cfg = tiny_config(out_dir, STEPS, *overrides)
    make_trainer(cfg, dist_info=info, dropout=0.0).fit()
    shutdown_distributed(info)


def test_two_gloo_processes_equal_one_process_with_the_global_batch(tmp_path):
    single = make_trainer(tiny_config(tmp_path / "single", STEPS, "data.batch_size=2"), dropout=0.0)
    single_losses = single.fit()

    mp.spawn(_rank_main, args=(2, _free_port(), str(tmp_path / "ddp")), nprocs=2, join=True)

    state = load_checkpoint(tmp_path / "ddp" / "checkpoint.pt")
    assert state["step"] == STEPS and len(state["rng"]) == 2
    for name, value in single.model.state_dict().items():
        torch.testing.assert_close(state["model"][name], value, rtol=1e-5, atol=1e-6, msg=name)
    # The checkpoint is not the initial model: training moved the parameters.
    fresh = make_trainer(tiny_config(tmp_path / "fresh", STEPS), dropout=0.0).model.state_dict()
    assert any(not torch.allclose(fresh[k], v) for k, v in state["model"].items())

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = sorted(p.name for p in (tmp_path / "ddp" / "tb").iterdir())
    assert len(events) == 1, events  # one writer: rank 0's
    acc = EventAccumulator(str(tmp_path / "ddp" / "tb"))
    acc.Reload()
    logged = [e.value for e in acc.Scalars("train/loss")]  # mean over both processes
    torch.testing.assert_close(torch.tensor(logged), torch.tensor(single_losses), rtol=1e-5, atol=1e-6)
    written = sorted(p.name for p in (tmp_path / "ddp").iterdir())
    assert written == ["checkpoint.previous.pt", "checkpoint.pt", "tb"]


def _assert_same_model(state, model):
    for name, value in model.state_dict().items():
        torch.testing.assert_close(state[name], value, rtol=1e-5, atol=1e-6, msg=name)


def test_accumulated_micro_batches_equal_one_batch(tmp_path):
    whole = make_trainer(tiny_config(tmp_path / "whole", STEPS, "data.batch_size=4"), dropout=0.0)
    whole_losses = whole.fit()
    parts = make_trainer(tiny_config(tmp_path / "parts", STEPS, "data.batch_size=1",
                                     "optim.accumulation=4"), dropout=0.0)
    parts_losses = parts.fit()
    _assert_same_model(parts.model.state_dict(), whole.model)
    torch.testing.assert_close(torch.tensor(parts_losses), torch.tensor(whole_losses),
                               rtol=1e-5, atol=1e-6)


def test_two_gloo_processes_with_accumulation_equal_one_process_with_the_global_batch(tmp_path):
    single = make_trainer(tiny_config(tmp_path / "single", STEPS, "data.batch_size=4"), dropout=0.0)
    single.fit()
    overrides = ("data.batch_size=1", "optim.accumulation=2")
    mp.spawn(_rank_main, args=(2, _free_port(), str(tmp_path / "ddp"), overrides), nprocs=2,
             join=True)
    state = load_checkpoint(tmp_path / "ddp" / "checkpoint.pt")
    assert state["step"] == STEPS and state["sampler"]["batch_size"] == 2
    _assert_same_model(state["model"], single.model)
