"""Every verb of ``uno`` with bad input: one line ``uno <verb>: error: ...`` on stderr, exit status 2 for a
usage error and 1 for a failure; ``--debug`` or ``UNO_DEBUG=1`` adds the traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from uno.cli import VERBS, main
from uno.model import ModelConfig, UnO
from uno.model.renderer import RendererConfig, RenderHead
from uno.model.weights import save_weights

from conftest import AV2_SAMPLE, needs_av2_sample


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    torch.manual_seed(0)
    weights = save_weights(root / "small.safetensors", UnO(ModelConfig.preset("small")),
                           {"history": 3, "interval_s": 0.3})
    torch.save({"model": {"w": torch.zeros(1000)}}, root / "whole.pt")
    (root / "corrupt.pt").write_bytes((root / "whole.pt").read_bytes()[:2000])  # a checkpoint cut short
    torch.save(RenderHead(RendererConfig.preset("paper")).state_dict(), root / "paper_renderer.pt")
    (root / "empty").mkdir()
    return {"weights": str(weights), "corrupt": str(root / "corrupt.pt"), "missing": str(root / "none.pt"),
            "renderer": str(root / "paper_renderer.pt"), "empty": str(root / "empty"), "root": root}


CASES = [
    # (argv with {placeholders}, exit status, the error's words)
    ([], 2, "uno", "the following arguments are required"),
    (["frobnicate"], 2, "uno", "invalid choice: 'frobnicate'"),
    (["train", "--no-such-flag"], 2, "uno train", "unrecognized arguments: --no-such-flag"),
    (["train", "--config", "nonesuch"], 2, "uno train", "unknown config 'nonesuch'"),
    (["train", "optim.lrate=1"], 2, "uno train", "unknown keys ['lrate']"),
    (["train", "optim.lr"], 2, "uno train", "must look like 'section.key=value'"),
    (["demo", "loss.n_poss=3"], 2, "uno demo", "unknown keys ['n_poss']"),
    (["demo", "--steps", "many"], 2, "uno demo", "invalid int value: 'many'"),
    (["demo", "--reference", "{weights}", "--no-reference"], 2, "uno demo", "exclude each other"),
    (["eval", "--checkpoint", "{missing}"], 2, "uno eval", "is neither a file nor the name of shipped weights"),
    (["eval", "--checkpoint", "{corrupt}"], 1, "uno eval", "is truncated or corrupt"),
    (["eval", "--checkpoint", "{weights}", "--renderer", "huge"], 2, "uno eval", "invalid choice: 'huge'"),
    (["finetune", "--labels", "10"], 2, "uno finetune", "the following arguments are required: --out"),
    (["finetune", "--checkpoint", "{missing}", "--labels", "10", "--out", "{root}/ft"], 2, "uno finetune",
     "is neither a file nor the name of shipped weights"),
    (["finetune", "--labels", "many", "--out", "{root}/ft", "--head", "mp3"], 2, "uno finetune",
     "argument '--labels' must be a positive number"),
    (["eval-bev", "--checkpoint", "{missing}"], 2, "uno eval-bev", "does not exist"),
    (["eval-bev", "--checkpoint", "{corrupt}"], 1, "uno eval-bev", "is truncated or corrupt"),
    (["eval-recall", "--checkpoint", "{missing}"], 2, "uno eval-recall", "must be NAME=PATH"),
    (["eval-recall", "--checkpoint", "UnO={missing}"], 2, "uno eval-recall",
     "is neither a file nor the name of shipped weights"),
    (["bev-study", "pretrain", "--out", "{root}/b"], 2, "uno bev-study", "pretrain needs a method: one of"),
    (["bev-study", "ablation", "nope", "--out", "{root}/b"], 2, "uno bev-study", "ablation's method must be one of"),
    (["bev-study", "later", "--out", "{root}/b"], 2, "uno bev-study", "invalid choice: 'later'"),
    (["forecast", "--checkpoint", "{missing}"], 2, "uno forecast", "is neither a file nor the name of shipped weights"),
    (["forecast", "--checkpoint", "nonesuch"], 2, "uno forecast", "is neither a file nor the name of shipped weights"),
    (["forecast", "--checkpoint", "{corrupt}"], 1, "uno forecast", "is truncated or corrupt"),
    (["forecast", "--checkpoint", "{weights}", "--windows", "0"], 2, "uno forecast", "'--windows' must be >= 1"),
    (["forecast", "--checkpoint", "{weights}", "--times", "1,soon"], 2, "uno forecast",
     "expected comma-separated numbers"),
    (["forecast", "--checkpoint", "{weights}", "--times", "0,1"], 2, "uno forecast", "'--times' must be seconds"),
    (["forecast", "--checkpoint", "{weights}", "--height", "2"], 2, "uno forecast", "'--height' must be low,high"),
    (["forecast", "--checkpoint", "{weights}", "--data", "{empty}"], 1, "uno forecast",
     "is not an AV2 log or root"),
    (["forecast", "--checkpoint", "{weights}", "--renderer", "{renderer}"], 1, "uno forecast",
     "is not a rendering head of this model's preset"),
    (["export", "--checkpoint", "{missing}"], 2, "uno export", "is neither a file nor the name of shipped weights"),
    (["export", "--checkpoint", "{corrupt}"], 1, "uno export", "is truncated or corrupt"),
    (["weights", "--checkpoint", "{weights}", "--out", "w.bin"], 2, "uno weights", "must end in .safetensors or .pt"),
    (["weights", "--checkpoint", "{weights}", "--out", "w.pt", "--note", "a=b"], 2, "uno weights",
     "an evaluation checkpoint (.pt) has none"),
    (["weights", "--checkpoint", "{corrupt}", "--out", "{root}/w.safetensors"], 1, "uno weights",
     "is truncated or corrupt"),
    (["info", "--preset", "huge"], 2, "uno info", "invalid choice: 'huge'"),
    (["reproduce", "--preset", "huge", "--out", "{root}/s", "--work", "{root}/w"], 1, "uno reproduce",
     "argument 'preset' must be one of ['cpu', 'medium']"),
    (["reproduce", "--stage", "train", "--out", "{root}/s", "--work", "{root}/w"], 1, "uno reproduce",
     "argument 'stage' must be one of"),
    (["reproduce", "--stage", "recall", "--out", "{root}/s", "--work", "{root}/w"], 1, "uno reproduce",
     "weights/uno.safetensors does not exist: stage 'pretrain-uno' makes it"),
]


def _run(argv, files, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([a.format(**files) for a in argv])
    return exit_.value.code, capsys.readouterr().err


def test_every_verb_has_a_bad_input_case():
    assert {argv[0] for argv, *_ in CASES if argv and argv[0] in VERBS} == set(VERBS)


@pytest.mark.parametrize("argv, status, prog, words", CASES, ids=[" ".join(c[0]) or "(none)" for c in CASES])
def test_bad_input_is_one_line_and_an_exit_status(argv, status, prog, words, files, capsys):
    code, err = _run(argv, files, capsys)
    assert code == status
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and words in lines[0], err


@needs_av2_sample
def test_a_log_too_short_for_the_model_window_is_one_clear_error(files, capsys):
    code, err = _run(["forecast", "--checkpoint", "{weights}", "--data", str(AV2_SAMPLE)], files, capsys)
    assert code == 1 and err.count("\n") == 1
    assert "no window of 3 sweeps 0.3 s apart followed by 3 s of sweeps" in err


def test_debug_shows_the_traceback_before_the_line(files, capsys):
    for argv in (["--debug", "export", "--checkpoint", "{corrupt}"], ["export", "--debug", "--checkpoint", "{corrupt}"]):
        code, err = _run(argv, files, capsys)
        assert code == 1 and err.startswith("Traceback") and "CheckpointError" in err
        assert err.strip().splitlines()[-1].startswith("uno export: error: ")


def test_the_installed_command_exits_with_the_status_and_honours_uno_debug(files):
    env = {k: v for k, v in os.environ.items() if k != "UNO_DEBUG"}
    command = [str(Path(sys.executable).with_name("uno")), "export", "--checkpoint", files["corrupt"]]
    plain = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert plain.returncode == 1 and plain.stderr.count("\n") == 1 and "Traceback" not in plain.stderr
    debug = subprocess.run(command, capture_output=True, text=True, env={**env, "UNO_DEBUG": "1"}, timeout=300)
    assert debug.returncode == 1 and "Traceback" in debug.stderr
