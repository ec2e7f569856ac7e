"""The ``uno`` command line: info, train and the argument errors."""

import pytest
import torch

import uno_ext
from uno.cli import main, parser


def test_info_prints_versions_ops_devices_and_parameter_counts(capsys):
    main(["info", "--preset", "small"])
    out = capsys.readouterr().out
    assert f"uno {uno_ext.__version__}" in out and f"torch {torch.__version__}" in out
    for op, devices in uno_ext.build_info()["ops"].items():
        assert f"{op} {', '.join(devices) or '-'}" in [" ".join(l.split()) for l in out.splitlines()]
    assert "UnO preset 'small'" in out
    total = next(l for l in out.splitlines() if l.strip().startswith("total"))
    from uno.model import ModelConfig, UnO
    assert f"{sum(p.numel() for p in UnO(ModelConfig.preset('small')).parameters()):,d}" in total




def test_train_parses_config_out_resume_and_overrides():
    args = parser().parse_args(["train", "--config", "paper", "--out", "x", "--resume", "optim.lr=1e-3",
                                "loss.n_pos=7"])
    assert (args.config, args.out, args.resume, args.overrides) == ("paper", "x", True,
                                                                   ["optim.lr=1e-3", "loss.n_pos=7"])


def test_train_rejects_a_bad_override_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--config", "small", "--out", str(tmp_path), "optim.lrate=1"])
    assert exit_.value.code == 2 and "unknown keys ['lrate']" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_train_writes_checkpoint_and_logs_then_resumes(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from uno.loading.checkpoint import load_checkpoint

    tiny = ["optim.warmup_steps=1", "loss.n_pos=256", "loss.n_neg=256", "data.options.logs=1",
            "data.batch_size=1", "run.progress=false", "run.log_every=1"]
    main(["train", "--config", "small", "--out", str(tmp_path), "optim.total_steps=2", *tiny])
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2
    main(["train", "--config", "small", "--out", str(tmp_path), "--resume", "optim.total_steps=3", *tiny])
    assert "from step 2 to 3" in capsys.readouterr().out
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["step"] == 3 and state["config"]["loss"]["n_pos"] == 256
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("train/loss")] == [0, 1, 2]
    for tag in ("train/accuracy_positive", "train/accuracy_negative", "train/lr", "train/samples_per_s",
                "train/step_time_s"):
        assert len(acc.Scalars(tag)) == 3, tag


# About 260 s on 2 cores: half in the point cloud scores (uno.jobs.demo decodes every held-out ray of 8
# windows through both models), a quarter in the pictures; the job fixes those sizes, not the test.
@pytest.mark.slow
def test_demo_writes_checkpoint_logs_pictures_and_score(tmp_path, capsys):
    import json

    threads = torch.get_num_threads()
    try:
        main(["demo", "--out", str(tmp_path), "--steps", "3", "optim.warmup_steps=1", "loss.n_pos=512",
              "loss.n_neg=512", "data.options.logs=1", "run.progress=false"])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert "persistence" in out and "on moving objects the model" in out and "held-out protocol" in out
    assert "point cloud forecast" in out and "RayTracing" in out
    names = {p.name for p in tmp_path.iterdir()}
    # The shipped GPU-trained weights (uno_small) are scored and drawn beside the CPU run by default.
    assert {"checkpoint.pt", "tb", "forecast_model", "forecast_reference", "score.json"} <= names
    assert "\nreference:" in out and "this run's model:" in out
    for folder in ("forecast_model", "forecast_reference"):
        for window in ("window_0", "window_1"):
            assert {"bev.gif", "bev.png", "points.png", "bev.npz", "points.npz"} <= \
                {p.name for p in (tmp_path / folder / window).iterdir()}
    score = json.loads((tmp_path / "score.json").read_text())
    for name in ("model", "reference"):
        for t in ("1", "2", "3"):
            row = score["pointclouds"][name][t]
            assert row["rays"] > 0 and row["RayTracing"]["l1_m"] > 0 and row["model"]["l1_m"] > 0
    for method in ("model", "reference", "persistence"):
        for subset in ("all", "moving"):
            assert 0.0 <= score[method][subset]["ap"] <= 1.0
            assert 0.0 <= score[method][subset]["ap_forecast"] <= 1.0
            assert score[method][subset]["queries"] > 0
