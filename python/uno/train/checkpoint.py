"""Training checkpoints: written atomically, read without unpickling arbitrary objects.

A checkpoint is a ``torch.save`` of plain containers and tensors only, so ``torch.load(...,
weights_only=True)`` reads it. It holds everything an exact resume needs: model, optimizer and
scheduler states, the step, the data sampler's position, and the torch (CPU and CUDA), NumPy and
Python random states.
"""

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Union

import numpy as np
import torch

FORMAT = "uno-train-checkpoint"
VERSION = 1
REQUIRED = ("model", "optimizer", "scheduler", "step", "sampler", "rng", "config")


class CheckpointError(RuntimeError):
    """A file that is not a readable uno training checkpoint."""


def save_checkpoint(path: Union[str, Path], state: dict) -> None:
    """Writes ``state`` (see :data:`REQUIRED`) to ``path`` atomically.

    The bytes go to a temporary file in the same folder, are flushed to disk, and then replace
    ``path`` in one ``os.replace``: a reader, or a resume after a crash, sees the old checkpoint or
    the new one, never half of one.
    """
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"save_checkpoint: argument 'state' lacks keys {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, "version": VERSION, **state}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_checkpoint(path: Union[str, Path], map_location="cpu") -> dict:
    """Reads a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is truncated or corrupt, holds objects other than tensors and
            plain containers, or is some other file (a bare state dict, another program's output).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint '{path}' does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower():  # torch's refusal of a global it does not allow
            raise CheckpointError(f"checkpoint '{path}' holds objects that are not tensors or plain "
                                  f"containers and was not unpickled: {_first_line(e)}") from e
        raise _corrupt(path, e) from e
    except (RuntimeError, OSError, EOFError, zipfile.BadZipFile, ValueError, KeyError, IndexError) as e:
        raise _corrupt(path, e) from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        keys = sorted(state)[:8] if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint '{path}' is not a uno training checkpoint "
                              f"(no format tag '{FORMAT}'; found {keys})")
    if state.get("version") != VERSION:
        raise CheckpointError(f"checkpoint '{path}' has format version {state.get('version')}, "
                              f"this uno reads version {VERSION}")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint '{path}' lacks the entries {missing}")
    return state


def _first_line(e: Exception) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def _corrupt(path: Path, e: Exception) -> CheckpointError:
    return CheckpointError(f"checkpoint '{path}' is truncated or corrupt ({path.stat().st_size} bytes): "
                           f"{_first_line(e)}")


def rng_state() -> dict:
    """The torch, CUDA, NumPy and Python random states, as tensors and plain containers."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restores what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state["cuda"]:
        torch.cuda.set_rng_state_all(state["cuda"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(state["python"])

