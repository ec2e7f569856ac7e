"""The held-out objective of a world model (uno.train.held_out): the convergence rule on hand-made histories,
and in `uno train` its values at every checkpoint, equal to the run's own loss recomputed on the same windows
and seeds, kept across a resume."""

import math

import pytest
import torch

from uno.data.windows import spread_indices
from uno.loading.build import build_dataset
from uno.loading.config import load_config
from uno.registry import replace_nested
from uno.train.build import build_trainer
from uno.train.held_out import VALIDATION_SEED_OFFSET, change_over_last_doubling, converged
from uno.train.losses import occupancy_bce

TINY = ["optim.total_steps=4", "optim.warmup_steps=0", "loss.n_pos=256", "loss.n_neg=256", "run.progress=false",
        "run.checkpoint_every=2", "data.options.logs=1", "data.options.world.duration_s=5.0", "data.num_workers=0",
        "run.validation_windows=2", "run.validation_logs=1", "run.device=cpu"]  # the checks below run on the CPU


def test_the_change_over_the_last_doubling():
    history = [[100, 1.0], [200, 0.8], [400, 0.62], [800, 0.61]]
    assert change_over_last_doubling(history) == pytest.approx(abs(0.61 - 0.62) / 0.61)  # 800 against 400
    assert converged(history) and not converged(history, tolerance=0.01)
    # The largest step at or before 500 / 2 is 100, not 300.
    assert change_over_last_doubling([[100, 1.0], [300, 0.5], [500, 0.4]]) == pytest.approx(0.6 / 0.4)
    assert not converged([[100, 1.0], [300, 0.5], [500, 0.4]])
    assert change_over_last_doubling([[100, 1.0], [150, 0.9]]) is None  # nothing at or before step 75
    assert change_over_last_doubling([]) is None and not converged([])
    assert change_over_last_doubling([[1, 1.0], [2, math.nan]]) is None


def test_uno_train_scores_its_own_loss_on_held_out_windows_and_resumes_it(tmp_path):
    cfg = load_config("small", TINY + [f"run.out_dir={tmp_path / 'a'}"])
    trainer = build_trainer(cfg)
    trainer.fit()
    history = trainer.validator.history
    assert [s for s, _ in history] == [2, 4] and all(math.isfinite(v) and v > 0 for _, v in history)

    # The last value is the mean BCE of the final model on the validation windows' pseudo-labels, drawn with
    # window i's seed: the same windows rebuilt here from the documented seeds.
    section = replace_nested(cfg.data, {"options": {**cfg.data.options, "logs": 1}})
    data = build_dataset(section, cfg.run.seed + VALIDATION_SEED_OFFSET)
    model = trainer.model.eval()
    losses = []
    with torch.no_grad():
        for i, j in enumerate(spread_indices(len(data), 2)):
            inputs, labels = trainer.make_batch([data[j]], [cfg.run.seed + VALIDATION_SEED_OFFSET + i], "cpu")
            losses.append(float(occupancy_bce(model(inputs["points"], inputs["points_batch"], 1, inputs["queries"]),
                                              labels)))
    assert history[-1][1] == pytest.approx(sum(losses) / len(losses), rel=1e-6)

    # Stopped after the first checkpoint and resumed: the same history as the run that went through.
    cut = build_trainer(load_config("small", TINY + [f"run.out_dir={tmp_path / 'b'}"]))
    cut.fit(until_step=2)
    resumed = build_trainer(load_config("small", TINY + [f"run.out_dir={tmp_path / 'b'}"]), resume=True)
    resumed.fit()
    assert [s for s, _ in resumed.validator.history] == [2, 4]
    assert [v for _, v in resumed.validator.history] == pytest.approx([v for _, v in history], rel=1e-6)


def test_bad_validation_settings_are_named():
    with pytest.raises(ValueError, match="'run.validation_logs' must be >= 1"):
        load_config("small", ["run.validation_logs=0"])
    with pytest.raises(ValueError, match="'run.validation_windows' must be >= 0"):
        build_trainer(load_config("small", TINY + ["run.validation_windows=-1"]))
    with pytest.raises(ValueError, match="'run.validation_root' must name a kitti validation split"):
        build_trainer(load_config("small", ["data.dataset=kitti", "data.root=/nowhere", "run.validation_windows=1"]))
