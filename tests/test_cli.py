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


def test_subcommand_is_required_and_unknown_options_fail(capsys):
    with pytest.raises(SystemExit):
        main([])
    with pytest.raises(SystemExit):
        main(["train", "--no-such-flag"])
    assert "usage: uno" in capsys.readouterr().err


def test_train_parses_config_out_resume_and_overrides():
    args = parser().parse_args(["train", "--config", "paper", "--out", "x", "--resume", "optim.lr=1e-3",
                                "loss.n_pos=7"])
    assert (args.config, args.out, args.resume, args.overrides) == ("paper", "x", True,
                                                                   ["optim.lr=1e-3", "loss.n_pos=7"])


def test_train_rejects_a_bad_override_before_training(tmp_path):
    with pytest.raises(ValueError, match="unknown keys \\['lrate'\\]"):
        main(["train", "--config", "small", "--out", str(tmp_path), "optim.lrate=1"])
    assert not any(tmp_path.iterdir())
