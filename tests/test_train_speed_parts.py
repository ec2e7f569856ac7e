"""The pieces that keep a training step off the host: value checks that can be turned off, a UnO step
that reads no device value back, the step profiler's busy-time union, the profiled window, and
torch.compile of the network."""

import json
import random

import pytest
import torch

import uno_ext
from uno.model import ModelConfig, UnO
from uno.train.profiling import StepProfiler, busy_time_us

from _host_probe import HostDataOps
from _train_standin import make_trainer, tiny_config


def test_busy_time_is_the_union_of_intervals():
    rng = random.Random(3)
    for _ in range(50):
        intervals = []
        for _ in range(rng.randint(0, 12)):
            a = rng.randint(0, 60)
            intervals.append((a, a + rng.randint(0, 15)))
        covered = {t for a, b in intervals for t in range(a, b)}  # unit cells [t, t + 1)
        assert busy_time_us(intervals) == len(covered)


def test_value_checks_can_be_turned_off_and_come_back():
    coords = torch.zeros(3, 2)
    feats = torch.ones(3, 1)
    batch = torch.tensor([0, 5, 0])
    with pytest.raises(ValueError, match="'batch' must lie in"):
        uno_ext.voxelize_scatter(coords, feats, batch, [-1.0, -1.0], [1.0, 1.0], [2, 2], 1)
    with uno_ext.value_checks(False):
        assert not uno_ext.value_checks_enabled()
        grid, count, _ = uno_ext.voxelize_scatter(coords, feats, batch, [-1.0, -1.0], [1.0, 1.0], [2, 2], 1)
    assert uno_ext.value_checks_enabled()
    assert count.sum() == 2 and grid.sum() == 2  # the out-of-range point is dropped, not written


def test_model_finiteness_check_follows_value_checks():
    model = UnO(ModelConfig.preset("small")).eval()
    points = torch.zeros(4, 4)
    points[0, 0] = float("nan")
    batch = torch.zeros(4, dtype=torch.int64)
    with pytest.raises(ValueError, match="'points' must be finite"):
        model.encode(points, batch, 1)
    with uno_ext.value_checks(False):
        model.encode(points, batch, 1)  # no device read: the trainer guards the loss instead


def test_a_uno_training_step_reads_no_device_value(tmp_path):
    """With value checks off (as ``fit`` runs) and the fused AdamW (what the trainer picks on a GPU), a whole
    UnO step (forward, loss, backward, clipping, the non-finite guard, the update) has no op that waits for
    the device or makes a tensor from host data. Checked on the CPU, where the same Python runs."""
    from uno.loading.config import load_config
    from uno.train.build import build_trainer
    from uno.train.schedule import make_scheduler
    cfg = load_config("small", [f"run.out_dir={tmp_path}", "data.num_workers=0", "data.options.logs=1",
                                "data.options.world.duration_s=5.0", "run.progress=false",
                                "optim.total_steps=3", "optim.warmup_steps=0"])
    trainer = build_trainer(cfg)
    trainer.optimizer = torch.optim.AdamW(trainer.model.parameters(), lr=cfg.optim.lr, fused=True)
    trainer.scheduler = make_scheduler(trainer.optimizer, cfg.optim)
    samples = [trainer.dataset[i] for i in range(trainer.windows_per_step)]
    with uno_ext.value_checks(False):
        trainer.train_step(trainer.prepare(samples, 0), 0)  # the optimizer's state is made here
        prepared = trainer.prepare(samples, 1)
        with HostDataOps() as probe:
            loss, _ = trainer.train_step(prepared, 1)
    assert probe.seen == []
    assert torch.isfinite(loss)


def test_profiled_steps_write_a_report(tmp_path):
    trainer = make_trainer(tiny_config(tmp_path, 6, "run.profile_steps=[2, 5]"))
    trainer.fit()
    summary = json.loads((tmp_path / "profile.json").read_text())
    assert summary["steps"] == [2, 5] and summary["wall_s"] > 0 and summary["device"] == "cpu"
    assert "Self CPU" in (tmp_path / "profile.txt").read_text()


@pytest.mark.parametrize("steps", [[3], [4, 2], [-1, 3], [1.5, 3]])
def test_bad_profile_window_names_the_key(tmp_path, steps):
    with pytest.raises(ValueError, match="run.profile_steps"):
        StepProfiler(steps, tmp_path, torch.device("cpu"))


def test_compiled_training_matches_eager(tmp_path):
    eager = make_trainer(tiny_config(tmp_path / "eager", 4, "run.compile=eager"), dropout=0.0).fit()
    compiled = make_trainer(tiny_config(tmp_path / "compiled", 4, "run.compile=compiled"), dropout=0.0)
    assert compiled.compiled is not None
    torch.testing.assert_close(torch.tensor(compiled.fit()), torch.tensor(eager), rtol=1e-4, atol=1e-5)
