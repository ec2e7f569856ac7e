"""The one way to read a trained model: a training checkpoint (``uno train``, ``uno demo``, ``uno weights
--eval-checkpoint``) or a ``.safetensors`` weights file (``uno weights``; a bare name is one shipped in
``uno/checkpoints/``) alike. Neither unpickles code.

    world = load_world_model("uno_small")            # WorldModel: model, config, window, step, path
    model, cfg, classes = load_bev_model("runs/bev10/checkpoint.pt")
"""

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Union

import torch

from uno.data.synthetic import SyntheticConfig
from uno.data.synthetic.config import PRESETS as SYNTHETIC_PRESETS
from uno.data.windows import WindowConfig
from uno.loading.build import build_bev_model, build_model
from uno.loading.checkpoint import load_checkpoint
from uno.loading.config import DataSection, ModelSection, TrainConfig, from_dict
from uno.loading.finetune_config import FinetuneConfig, config_from_checkpoint
from uno.model.weights import load_weights, read_header, resolve


@dataclass
class WorldModel:
    """A trained world model read from ``path``: ``model`` in eval mode, the training ``config`` it came
    from (its data and schedule), the history ``window`` it reads ({"history": H, "interval_s": s}) and
    the training ``step`` of its weights."""

    model: torch.nn.Module
    config: TrainConfig
    window: Dict
    step: int
    path: Path


def load_world_model(path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> WorldModel:
    """The world model of a training checkpoint or a weights file (module docstring), on ``device``.

    A weights file's config is the training config its header records (``uno weights`` writes it), else
    the synthetic world of its model preset. Raises FileNotFoundError, ``CheckpointError`` or
    ``WeightsError`` naming the file, and ValueError for a BEV fine-tuning checkpoint."""
    path = resolve(path)
    if path.suffix == ".safetensors":
        model, header = load_weights(path, device)
        config = _weights_config(header)
        return WorldModel(model, config, dict(header["window"]), int(header["info"].get("steps", 0)), path)
    state = load_checkpoint(path)
    config = _checkpoint_config(state, path)
    window = training_window(config)
    return WorldModel(model_of(state, device), config, {"history": window.history, "interval_s": window.interval_s},
                      int(state["step"]), path)


def load_world_config(path: Union[str, Path]) -> TrainConfig:
    """The training config of a world model file (as ``load_world_model`` gives it) without building the model:
    a weights file's header alone, or a checkpoint's config."""
    path = resolve(path)
    if path.suffix == ".safetensors":
        return _weights_config(read_header(path))
    return _checkpoint_config(load_checkpoint(path), path)


def _checkpoint_config(state: dict, path: Path) -> TrainConfig:
    """The ``TrainConfig`` of a world model's checkpoint; ValueError for a BEV fine-tuning checkpoint."""
    if "bev" in state["config"]:
        raise ValueError(f"checkpoint '{path}' is a BEV fine-tuning checkpoint (`uno finetune`), not a world "
                         f"model: score it with `uno eval-bev`")
    return from_dict(TrainConfig, state["config"], "")


def load_model(path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> torch.nn.Module:
    """The trained world model of a checkpoint or weights file, in eval mode on ``device``.

    Query a UnO with ``torch.sigmoid(model(points, points_batch, batch_size, queries))``: occupancy
    probabilities at queries [B, Q, 4] (x, y, z metres in the ego frame, t seconds after the newest
    history sweep) given the history points [P, 4].
    """
    return load_world_model(path, device).model


def model_of(state: dict, device: Union[str, torch.device] = "cpu") -> torch.nn.Module:
    """The model of a training checkpoint already read (``load_checkpoint``), in eval mode on ``device``;
    bfloat16 weights (``uno weights --eval-checkpoint --bf16``) are cast back to float32."""
    model = build_model(from_dict(TrainConfig, state["config"], "").model)
    model.load_state_dict(state["model"])
    return model.to(device).eval()


def training_window(cfg: TrainConfig) -> WindowConfig:
    """The ``WindowConfig`` a training config's data section gives its windows."""
    options = dict(cfg.data.options)
    window = options.get("window", {})
    if cfg.data.dataset == "synthetic":
        base = SyntheticConfig.preset(options.get("preset", "paper")).window
        return dataclasses.replace(base, **window)
    return WindowConfig.preset(cfg.data.dataset, **window)


def _weights_config(header: Dict) -> TrainConfig:
    """The training config a weights file's header records, else the synthetic world of its preset."""
    recorded = header["info"].get("train_config")
    if recorded:
        return from_dict(TrainConfig, json.loads(recorded), "")
    preset = header["preset"]
    model = (ModelSection(preset=preset) if preset != "custom"
             else ModelSection(preset="paper", overrides=dataclasses.asdict(header["model_config"])))
    world = preset if preset in SYNTHETIC_PRESETS else "paper"
    return TrainConfig(model=model, data=DataSection(options={"preset": world, "window": dict(header["window"])}))


def frozen_base_weights(path: Union[str, Path]) -> Dict[str, torch.Tensor]:
    """The world model weights file ``path`` under the names of a BEV model of head ``bev`` built on it."""
    return {f"uno.{k}": v for k, v in load_world_model(path).model.state_dict().items()}


def load_bev_model(checkpoint: Union[str, Path], device: Union[str, torch.device] = "cpu"):
    """(model with the best validation weights, in eval mode, ``FinetuneConfig``, class names) of a BEV
    checkpoint (``uno finetune``). A checkpoint with a ``base`` ({"file": path relative to its folder, "sha256"})
    holds only the tensors that differ from that world model's (a frozen-encoder run); the rest come from it."""
    state = load_checkpoint(checkpoint)
    cfg: FinetuneConfig = config_from_checkpoint(state, str(checkpoint))
    model = build_bev_model(cfg, len(cfg.bev.classes))
    best = (state.get("validator") or {}).get("best_model")
    weights = best if best is not None else state["model"]
    if state.get("base"):
        path = Path(checkpoint).parent / state["base"]["file"]
        if not path.exists():
            raise FileNotFoundError(f"checkpoint '{checkpoint}' builds on the world model {path}, which does not "
                                    f"exist")
        if hashlib.sha256(path.read_bytes()).hexdigest() != state["base"]["sha256"]:
            raise ValueError(f"checkpoint '{checkpoint}' builds on {path}, whose sha256 differs from the one it "
                             f"records: not the world model it was fine-tuned from")
        weights = {**frozen_base_weights(path), **weights}
    model.load_state_dict(weights)
    return model.to(device).eval(), cfg, tuple(cfg.bev.classes)
