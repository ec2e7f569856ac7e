"""Weights-only UnO checkpoints: a safetensors file of the model's tensors whose header carries the
``ModelConfig`` and the history window the model reads, as JSON text. Loading one parses a JSON header
and copies tensors; nothing in the file is executed (no pickle).

    save_weights("uno_small.safetensors", model, window={"history": 3, "interval_s": 0.3})
    model, header = load_weights("uno_small.safetensors", device="cpu")
"""

import dataclasses
import json
from importlib import resources
from pathlib import Path
from typing import Dict, Mapping, Optional, Tuple, Union

import torch

from uno.model.config import PRESETS, ModelConfig
from uno.model.uno import UnO

FORMAT = "uno-weights"
SHIPPED = "uno.checkpoints"
VERSION = "1"


def shipped_names() -> list:
    """Names of the weights files shipped in ``uno/checkpoints/``."""
    return sorted(p.name[:-len(".safetensors")] for p in resources.files(SHIPPED).iterdir()
                  if p.name.endswith(".safetensors"))


def resolve(name_or_path: Union[str, Path]) -> Path:
    """A checkpoint path as given, or the shipped weights of that name (``uno/checkpoints/<name>.safetensors``).
    Raises FileNotFoundError naming both when neither exists."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = resources.files(SHIPPED) / f"{name_or_path}.safetensors"
    if not path.suffix and shipped.is_file():
        return Path(str(shipped))
    raise FileNotFoundError(f"checkpoint '{name_or_path}' is neither a file nor the name of shipped weights "
                            f"({', '.join(shipped_names()) or 'none are shipped'})")


class WeightsError(ValueError):
    """A file that is not a readable uno weights file, or weights that do not fit their config."""


def preset_of(cfg: ModelConfig) -> str:
    """The name of the preset ``cfg`` equals, or ``custom``."""
    return next((name for name, preset in PRESETS.items() if preset == cfg), "custom")


def save_weights(path: Union[str, Path], model: UnO, window: Mapping, info: Optional[Mapping] = None,
                 dtype: Optional[torch.dtype] = None) -> Path:
    """Writes ``model``'s state dict to ``path`` (safetensors).

    ``window`` is the history the model was trained on: ``{"history": H, "interval_s": s}`` (sweeps and
    seconds between them). ``info`` holds free text (the command, commit, card, steps, losses): string
    keys and JSON-serialisable values. ``dtype`` casts floating-point tensors (``torch.bfloat16`` halves
    the file); loading casts them back to float32.
    """
    from safetensors.torch import save_file

    missing = [k for k in ("history", "interval_s") if k not in window]
    if missing:
        raise ValueError(f"save_weights: argument 'window' lacks {missing}")
    tensors = {}
    for name, t in model.state_dict().items():
        t = t.detach().to("cpu")
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        tensors[name] = t.contiguous()
    header = {"format": FORMAT, "version": VERSION, "preset": preset_of(model.cfg),
              "model_config": json.dumps(dataclasses.asdict(model.cfg)),
              "window": json.dumps({"history": int(window["history"]), "interval_s": float(window["interval_s"])}),
              "info": json.dumps(dict(info or {}))}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=header)
    return path


def read_header(path: Union[str, Path]) -> Dict:
    """The header of a weights file: ``preset`` (str), ``model_config`` (ModelConfig), ``window`` (dict) and
    ``info`` (dict). Raises FileNotFoundError or WeightsError naming the file."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file '{path}' does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise WeightsError(f"'{path}' is not a safetensors file ({e})") from e
    if meta.get("format") != FORMAT:
        raise WeightsError(f"'{path}' is a safetensors file but not uno weights (no format tag '{FORMAT}')")
    if meta.get("version") != VERSION:
        raise WeightsError(f"'{path}' has uno weights version {meta.get('version')!r}, this uno reads {VERSION!r}")
    try:
        cfg = ModelConfig(**json.loads(meta["model_config"]))
        window = json.loads(meta["window"])
        info = json.loads(meta.get("info", "{}"))
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"'{path}': unreadable model config or window in the header ({e})") from e
    return {"preset": meta.get("preset", preset_of(cfg)), "model_config": cfg, "window": window, "info": info}


def load_weights(path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> Tuple[UnO, Dict]:
    """The UnO of a weights file in eval mode on ``device`` (float32), and the file's header
    (``read_header``). Weights that do not fit the header's config raise WeightsError naming the tensor."""
    from safetensors.torch import load_file

    header = read_header(path)
    model = UnO(header["model_config"])
    state = load_file(str(path), device="cpu")
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise WeightsError(f"'{path}' does not hold the weights of its '{header['preset']}' model: missing "
                           f"{missing[:4]}, unexpected {unexpected[:4]}")
    for name, t in expected.items():
        if state[name].shape != t.shape:
            raise WeightsError(f"'{path}': tensor '{name}' has shape {tuple(state[name].shape)}, the "
                               f"'{header['preset']}' model needs {tuple(t.shape)}")
        state[name] = state[name].to(t.dtype)
    model.load_state_dict(state)
    return model.to(device).eval(), header
