"""``uno weights``: a training checkpoint -> a weights-only ``.safetensors`` file (``uno.model.weights``) and
beside it ``<name>.txt``, its provenance in plain ``key: value`` lines (the training command, commit, card,
steps, wall time and final losses as given, and what the file itself says: preset, window, size, sha256).
Or -> an evaluation checkpoint (``.pt``): the training checkpoint's format with its model weights alone (no
optimizer, so it cannot resume), optionally in bfloat16, which every command that reads a checkpoint takes.
"""

import hashlib
import json
from pathlib import Path
from typing import Dict, Mapping

import torch

from uno.forecaster import training_window
from uno.model.weights import read_header, save_weights
from uno.train import load_checkpoint
from uno.train.build import model_of
from uno.train.checkpoint import save_checkpoint
from uno.train.config import TrainConfig, from_dict


def export_weights(checkpoint, out, notes: Mapping[str, str] = (), bf16: bool = False) -> Dict:
    """Writes ``out`` (.safetensors) and ``out`` with suffix .txt; returns the provenance written."""
    state = load_checkpoint(checkpoint)
    cfg = from_dict(TrainConfig, state["config"], "")
    window = training_window(cfg)
    model = model_of(state)
    provenance = {"source_checkpoint": str(checkpoint), "steps": str(state["step"]),
                  "train_config": json.dumps(state["config"]), **dict(notes)}
    path = save_weights(out, model, {"history": window.history, "interval_s": window.interval_s}, provenance,
                        dtype=torch.bfloat16 if bf16 else None)
    header = read_header(path)
    lines = {"file": path.name, "format": "uno-weights (safetensors; loading never unpickles)",
             "preset": header["preset"], "window": json.dumps(header["window"]),
             "parameters": str(sum(p.numel() for p in model.parameters())),
             "dtype": "bfloat16" if bf16 else "float32", "bytes": str(path.stat().st_size),
             "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), **provenance}
    text = path.with_suffix(".txt")
    text.write_text("".join(f"{k}: {v}\n" for k, v in lines.items()))
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB, preset '{header['preset']}', step {state['step']}) "
          f"and {text}")
    return lines


def slim_checkpoint(checkpoint, out, bf16: bool = False) -> int:
    """Writes ``out``: ``checkpoint`` with its model weights (bfloat16 with ``bf16``), config and step only;
    returns its size in bytes. ``load_model`` casts the weights back to float32."""
    state = load_checkpoint(checkpoint)
    model = {k: v.to(torch.bfloat16) if bf16 and v.is_floating_point() else v for k, v in state["model"].items()}
    save_checkpoint(out, {"model": model, "optimizer": {}, "scheduler": {}, "step": state["step"], "sampler": {},
                          "rng": state["rng"], "config": state["config"]})
    size = Path(out).stat().st_size
    print(f"{out} ({size / 1e6:.1f} MB, {'bfloat16' if bf16 else 'float32'} weights of step {state['step']}, "
          f"no optimizer state)")
    return size
