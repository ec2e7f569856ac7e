"""One loader for every verb and API that takes a model (uno.loading.models): a training checkpoint and a
weights file of the same weights give the same model, window and config; the shipped weights go through
the verbs that once took training checkpoints only."""

import pytest
import torch

from uno import Forecaster
from uno.cli import main
from uno.jobs.common import HELD_OUT_SEED_OFFSET, eval_config, held_out_seed
from uno.jobs.weights import export_weights
from uno.loading.checkpoint import load_checkpoint, rng_state, save_checkpoint
from uno.loading.config import load_config
from uno.loading.models import load_model, load_world_model
from uno.model import ModelConfig, UnO
from uno.model.weights import read_header, resolve, save_weights

WINDOW = {"history": 3, "interval_s": 0.3}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small UnO as a training checkpoint (step 5, the small config with 7 logs) and as the weights file
    ``uno weights`` makes of it."""
    root = tmp_path_factory.mktemp("loading")
    torch.manual_seed(0)
    model = UnO(ModelConfig.preset("small"))
    cfg = load_config("small", ["data.options.logs=7"])
    save_checkpoint(root / "checkpoint.pt", {"model": model.state_dict(), "optimizer": {}, "scheduler": {},
                                             "step": 5, "sampler": {}, "rng": rng_state(), "config": cfg.to_dict()})
    export_weights(root / "checkpoint.pt", root / "w.safetensors")
    return {"model": model, "config": cfg, "checkpoint": root / "checkpoint.pt", "weights": root / "w.safetensors",
            "root": root}


def _same(a: torch.nn.Module, b: torch.nn.Module) -> None:
    assert a.state_dict().keys() == b.state_dict().keys()
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_a_checkpoint_and_its_weights_file_load_alike(files):
    from_checkpoint, from_weights = load_world_model(files["checkpoint"]), load_world_model(files["weights"])
    _same(files["model"], from_checkpoint.model)
    _same(files["model"], from_weights.model)
    assert from_checkpoint.window == from_weights.window == WINDOW
    assert from_checkpoint.config == from_weights.config == files["config"]  # the header records the config
    assert from_checkpoint.step == from_weights.step == 5
    assert not from_weights.model.training
    queries = torch.tensor([[1.0, 2.0, 0.5, 0.6], [-10.0, 3.0, 1.0, 1.2]])
    points = torch.tensor([[5.0, 0.0, 0.2, 0.0], [6.0, 1.0, 0.4, -0.3]])
    a = Forecaster.from_checkpoint(files["checkpoint"]).occupancy(points, queries)
    b = Forecaster.from_checkpoint(files["weights"]).occupancy(points, queries)
    assert torch.equal(a, b)


def test_weights_without_a_recorded_config_read_as_the_synthetic_world_of_their_preset(files, tmp_path):
    path = save_weights(tmp_path / "bare.safetensors", files["model"], WINDOW)
    world = load_world_model(path)
    assert world.config.model.preset == "small" and world.config.data.dataset == "synthetic"
    assert world.config.data.options == {"preset": "small", "window": WINDOW} and world.step == 0
    custom = UnO(ModelConfig.preset("small", features=16, msda_heads=4))
    world = load_world_model(save_weights(tmp_path / "custom.safetensors", custom, WINDOW))
    assert world.model.cfg == custom.cfg and world.config.model.preset == "paper"  # paper + every field


def test_eval_config_reads_either_file_and_refuses_model_overrides(files):
    assert eval_config(files["weights"]) == eval_config(files["checkpoint"]) == files["config"]
    assert eval_config(files["weights"], ["data.options.logs=2"]).data.options["logs"] == 2
    with pytest.raises(ValueError, match="override 'model.preset=paper': the model is the checkpoint's"):
        eval_config(files["weights"], ["model.preset=paper"])
    shipped = eval_config("uno_small")
    assert shipped.model.preset == "small" and shipped.data.options["preset"] == "small"


def test_a_bev_checkpoint_is_not_a_world_model(files, tmp_path):
    state = load_checkpoint(files["checkpoint"])
    state["config"] = {**state["config"], "bev": {}}
    save_checkpoint(tmp_path / "bev.pt", state)
    with pytest.raises(ValueError, match="is a BEV fine-tuning checkpoint .* score it with `uno eval-bev`"):
        load_world_model(tmp_path / "bev.pt")


def test_the_weights_verb_takes_shipped_weights_too(tmp_path):
    main(["weights", "--checkpoint", "uno_small", "--out", str(tmp_path / "eval.pt")])
    shipped = load_world_model("uno_small")
    _same(shipped.model, load_model(tmp_path / "eval.pt"))
    state = load_checkpoint(tmp_path / "eval.pt")
    assert state["step"] == shipped.step == int(read_header(resolve("uno_small"))["info"]["steps"])
    assert state["config"] == shipped.config.to_dict()


def test_held_out_logs_default_to_unseen_seeds_and_take_another_seed(files):
    cfg = files["config"]
    assert held_out_seed(cfg) == cfg.run.seed + HELD_OUT_SEED_OFFSET and held_out_seed(cfg, 31337) == 31337
    real = load_config("small", ["data.dataset=av2", "data.root=/data/av2"])
    assert held_out_seed(real) == real.run.seed
    with pytest.raises(ValueError, match="'held_out_seed' picks synthetic logs; for av2 give eval_root"):
        held_out_seed(real, 5)
