"""``uno weights``: a training checkpoint or weights file -> a weights-only ``.safetensors`` file
(``uno.model.weights``) and beside it ``<name>.txt``, its provenance in plain ``key: value`` lines (the training
command, commit, card, steps, wall time and final losses as given, and what the file itself says: preset,
window, size, sha256). Or -> an evaluation checkpoint (``.pt``): the training checkpoint's format with its
model weights alone (no optimizer, so it cannot resume), optionally in bfloat16, which every command that
reads a checkpoint takes.
"""

import hashlib
import json
from pathlib import Path
from typing import Dict, Mapping

import torch

from uno.loading.checkpoint import rng_state, save_checkpoint
from uno.loading.models import load_world_model
from uno.model import UnO
from uno.model.weights import read_header, save_weights


def export_weights(checkpoint, out, notes: Mapping[str, str] = (), bf16: bool = False) -> Dict:
    """Writes ``out`` (.safetensors) and ``out`` with suffix .txt from a UnO's training checkpoint or weights
    file; returns the provenance written."""
    world = load_world_model(checkpoint)
    if not isinstance(world.model, UnO):
        raise ValueError(f"checkpoint '{checkpoint}' holds a {type(world.model).__name__}; .safetensors weights hold "
                         f"a UnO (write an evaluation checkpoint instead: --out <file>.pt)")
    provenance = {"source_checkpoint": str(checkpoint), "steps": str(world.step),
                  "train_config": json.dumps(world.config.to_dict()), **dict(notes)}
    path = save_weights(out, world.model, world.window, provenance, dtype=torch.bfloat16 if bf16 else None)
    header = read_header(path)
    lines = {"file": path.name, "format": "uno-weights (safetensors; loading never unpickles)",
             "preset": header["preset"], "window": json.dumps(header["window"]),
             "parameters": str(sum(p.numel() for p in world.model.parameters())),
             "dtype": "bfloat16" if bf16 else "float32", "bytes": str(path.stat().st_size),
             "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), **provenance}
    text = path.with_suffix(".txt")
    text.write_text("".join(f"{k}: {v}\n" for k, v in lines.items()))
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB, preset '{header['preset']}', step {world.step}) "
          f"and {text}")
    return lines


def slim_checkpoint(checkpoint, out, bf16: bool = False) -> int:
    """Writes ``out``: the model weights (bfloat16 with ``bf16``), config and step of a training checkpoint or
    weights file, as a training checkpoint without optimizer state; returns its size in bytes.
    ``load_model`` casts the weights back to float32."""
    world = load_world_model(checkpoint)
    size = write_slim(out, world.model.state_dict(), world.step, world.config.to_dict(), bf16)
    print(f"{out} ({size / 1e6:.1f} MB, {'bfloat16' if bf16 else 'float32'} weights of step {world.step}, "
          f"no optimizer state)")
    return size


def write_slim(out, model_state: Mapping[str, torch.Tensor], step: int, config: dict, bf16: bool = False) -> int:
    """Writes ``out``: ``model_state`` (bfloat16 with ``bf16``), ``config`` (a training config's dict) and
    ``step`` as a training checkpoint without optimizer state; returns its size in bytes."""
    model = {k: v.detach().to("cpu", torch.bfloat16 if bf16 and v.is_floating_point() else v.dtype)
             for k, v in model_state.items()}
    save_checkpoint(out, {"model": model, "optimizer": {}, "scheduler": {}, "step": step, "sampler": {},
                          "rng": rng_state(), "config": config})
    return Path(out).stat().st_size
