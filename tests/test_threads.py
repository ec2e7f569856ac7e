"""A run's CPU threads: every usable core, shared by the processes of a host, unless OMP_NUM_THREADS says."""

import pytest
import torch

from uno.jobs.demo import demo_steps
from uno.loading.config import load_config
from uno.loading.device import size_threads, usable_cores

from _train_standin import make_trainer, tiny_config


@pytest.fixture
def threads_kept(monkeypatch):
    """The test may change torch's threads and OMP_NUM_THREADS; both come back."""
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    yield
    torch.set_num_threads(before)


def test_a_run_takes_every_usable_core(threads_kept):
    torch.set_num_threads(1)
    assert size_threads() == usable_cores() == torch.get_num_threads()


def test_the_processes_of_a_host_share_the_cores(threads_kept):
    assert size_threads(processes=2) == max(1, usable_cores() // 2) == torch.get_num_threads()
    assert size_threads(processes=10 * usable_cores()) == 1


@pytest.mark.parametrize("given, expected", [("1", 1), ("3", 3), ("", None), ("zero", None), ("0", None)])
def test_omp_num_threads_wins_when_it_is_a_count(threads_kept, monkeypatch, given, expected):
    monkeypatch.setenv("OMP_NUM_THREADS", given)
    assert size_threads() == (expected or usable_cores()) == torch.get_num_threads()


def test_a_cpu_trainer_sizes_its_threads(threads_kept, tmp_path):
    torch.set_num_threads(1)
    make_trainer(tiny_config(tmp_path, 4))
    assert torch.get_num_threads() == usable_cores()


def test_the_demo_trains_its_own_length_with_the_papers_warmup_fraction():
    steps, warmup = demo_steps(None)
    assert 0 < steps <= load_config("small").optim.total_steps
    assert warmup / steps == pytest.approx(1000 / 50_000, rel=0.5)
    assert demo_steps(40) == (40, 1) and demo_steps(3) == (3, 1) and demo_steps(1) == (1, 0)
