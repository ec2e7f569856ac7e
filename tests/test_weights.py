"""Weights-only checkpoints (safetensors + a header with the model config and window): round trips, the
provenance text of ``uno weights``, and files that must be refused without executing anything."""

import dataclasses
import json
import pickle

import pytest
import torch
from safetensors.torch import save_file

from uno.forecaster import Forecaster
from uno.model import ModelConfig, UnO
from uno.model.weights import WeightsError, load_weights, read_header, save_weights
from uno.loading.config import TrainConfig, load_config
from uno.loading.checkpoint import rng_state, save_checkpoint

WINDOW = {"history": 3, "interval_s": 0.3}


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    return UnO(ModelConfig.preset("small")).eval()


def _same_weights(a, b, **tol):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        torch.testing.assert_close(sa[k].float(), sb[k].float(), **tol)


def test_float32_round_trip_is_exact_and_the_header_says_what_it_holds(small, tmp_path):
    path = save_weights(tmp_path / "w.safetensors", small, WINDOW, {"command": "uno train --config small"})
    model, header = load_weights(path)
    _same_weights(small, model, rtol=0, atol=0)
    assert header["preset"] == "small" and header["model_config"] == ModelConfig.preset("small")
    assert header["window"] == WINDOW and header["info"] == {"command": "uno train --config small"}
    assert not model.training


def test_bfloat16_weights_halve_the_file_and_load_as_float32(small, tmp_path):
    full = save_weights(tmp_path / "f.safetensors", small, WINDOW)
    half = save_weights(tmp_path / "h.safetensors", small, WINDOW, dtype=torch.bfloat16)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    model, _ = load_weights(half)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    _same_weights(small, model, rtol=1e-2, atol=1e-2)


def test_refused_files_name_the_problem(small, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_header(tmp_path / "none.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(WeightsError, match="not a safetensors file"):
        load_weights(tmp_path / "junk.safetensors")
    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"format": "someone-else"})
    with pytest.raises(WeightsError, match="not uno weights"):
        load_weights(tmp_path / "other.safetensors")
    # The header of the small preset over the tensors of another configuration: a checkpoint of another preset.
    torch.manual_seed(0)
    other = UnO(ModelConfig.preset("small", features=16, msda_heads=4))
    meta = {"format": "uno-weights", "version": "1", "preset": "small", "window": json.dumps(WINDOW),
            "model_config": json.dumps(dataclasses.asdict(ModelConfig.preset("small")))}
    save_file({k: v.contiguous() for k, v in other.state_dict().items()}, str(tmp_path / "mixed.safetensors"),
              metadata=meta)
    with pytest.raises(WeightsError, match="has shape .* the 'small' model needs"):
        load_weights(tmp_path / "mixed.safetensors")


class _Trap:
    """Unpickling this creates a file: a loader that unpickles code would leave it behind."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_neither_loader_runs_pickled_code(tmp_path):
    pickle.loads(pickle.dumps(_Trap(tmp_path / "armed")))
    assert (tmp_path / "armed").exists()  # the trap works on a loader that unpickles
    marker = tmp_path / "pwned"
    for name in ("trap.safetensors", "trap.pt"):
        with open(tmp_path / name, "wb") as f:
            pickle.dump({"model": _Trap(marker)}, f, protocol=2)
        with pytest.raises(Exception) as err:
            Forecaster.from_checkpoint(tmp_path / name)
        assert not marker.exists(), f"{name}: {err.value}"


def test_uno_weights_converts_a_training_checkpoint_with_its_provenance(small, tmp_path, capsys):
    from uno.cli import main

    cfg: TrainConfig = load_config("small")
    save_checkpoint(tmp_path / "checkpoint.pt", {"model": small.state_dict(), "optimizer": {}, "scheduler": {},
                                                 "step": 7, "sampler": {}, "rng": rng_state(),
                                                 "config": cfg.to_dict()})
    main(["weights", "--checkpoint", str(tmp_path / "checkpoint.pt"), "--out", str(tmp_path / "w.safetensors"),
          "--note", "card=NVIDIA H100", "--note", "command=uno train --config small"])
    model, header = load_weights(tmp_path / "w.safetensors")
    _same_weights(small, model, rtol=0, atol=0)
    assert header["window"] == WINDOW  # the small config's synthetic window: 3 sweeps 0.3 s apart
    text = dict(line.split(": ", 1) for line in (tmp_path / "w.txt").read_text().splitlines())
    assert text["card"] == "NVIDIA H100" and text["steps"] == "7" and text["preset"] == "small"
    assert len(text["sha256"]) == 64 and int(text["bytes"]) == (tmp_path / "w.safetensors").stat().st_size
    forecaster = Forecaster.from_checkpoint(tmp_path / "checkpoint.pt")
    assert forecaster.window == WINDOW
    _same_weights(small, forecaster.model, rtol=0, atol=0)


def test_uno_weights_writes_a_bf16_evaluation_checkpoint_that_loads_as_the_model(small, tmp_path):
    from uno.cli import main
    from uno.loading.checkpoint import load_checkpoint
    from uno.loading.models import load_model

    cfg: TrainConfig = load_config("small")
    save_checkpoint(tmp_path / "checkpoint.pt", {"model": small.state_dict(), "optimizer": {"x": torch.ones(3)},
                                                 "scheduler": {}, "step": 9, "sampler": {}, "rng": rng_state(),
                                                 "config": cfg.to_dict()})
    main(["weights", "--checkpoint", str(tmp_path / "checkpoint.pt"), "--out", str(tmp_path / "eval.pt"), "--bf16"])
    state = load_checkpoint(tmp_path / "eval.pt")
    assert state["optimizer"] == {} and state["step"] == 9 and state["config"] == cfg.to_dict()
    floats = [v for v in state["model"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.bfloat16 for v in floats)
    model = load_model(tmp_path / "eval.pt")
    for k, v in small.state_dict().items():  # float32 again, each weight its bf16 rounding
        got = model.state_dict()[k]
        assert got.dtype == v.dtype
        torch.testing.assert_close(got, v.to(torch.bfloat16).to(v.dtype), rtol=0, atol=0)


def test_a_checkpoint_is_a_path_or_the_name_of_shipped_weights(tmp_path):
    from uno.model.weights import resolve, shipped_names

    (tmp_path / "mine.pt").write_bytes(b"")
    assert resolve(tmp_path / "mine.pt") == tmp_path / "mine.pt"
    for name in shipped_names():
        assert resolve(name).is_file() and resolve(name).suffix == ".safetensors"
    with pytest.raises(FileNotFoundError, match="neither a file nor the name of shipped weights"):
        resolve("no-such-weights")
    with pytest.raises(FileNotFoundError, match="neither a file nor"):
        Forecaster.from_checkpoint(tmp_path / "gone.safetensors")


def test_the_shipped_reference_is_small_weights_only_and_says_how_it_was_made():
    import hashlib

    from uno.model.weights import resolve, shipped_names

    assert "uno_small" in shipped_names()
    path = resolve("uno_small")
    assert path.stat().st_size <= 16e6
    text = dict(line.split(": ", 1) for line in path.with_suffix(".txt").read_text().splitlines())
    for key in ("command", "commit", "card", "steps", "wall_time_s", "final_train_loss"):
        assert text.get(key), key
    assert "docs/reference/train.sh" in text["command"] and text["card"].startswith("NVIDIA")
    assert text["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    model, header = load_weights(path)  # safetensors: no pickle is read
    assert header["preset"] == "small" and int(header["info"]["steps"]) == int(text["steps"])
    assert all(torch.isfinite(p).all() for p in model.parameters())
