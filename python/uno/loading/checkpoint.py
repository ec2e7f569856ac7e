"""Training checkpoints: written atomically, read without unpickling arbitrary objects.

A checkpoint is a ``torch.save`` of plain containers and tensors only, so ``torch.load(...,
weights_only=True)`` reads it. It holds everything an exact resume needs: model, optimizer and
scheduler states, the step, the data sampler's position, and the torch (CPU and CUDA), NumPy and
Python random states.

Two generations are kept: ``checkpoint.pt`` and, beside it, the one it replaced
(:func:`previous_path`, ``checkpoint.previous.pt``). A resume (:func:`load_latest_checkpoint`)
takes the newest of them that reads, so a newest file corrupted after it was written (a bad disk,
a copy cut short) costs one checkpoint interval, not the run.
"""

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np
import torch

FORMAT = "uno-train-checkpoint"
VERSION = 1
REQUIRED = ("model", "optimizer", "scheduler", "step", "sampler", "rng", "config")


class CheckpointError(RuntimeError):
    """A file that is not a readable uno training checkpoint."""


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (disk full, no permission); the files already there
    are unchanged."""


def previous_path(path: Union[str, Path]) -> Path:
    """Where :func:`save_checkpoint` keeps the checkpoint that ``path`` held before its last write."""
    path = Path(path)
    return path.with_name(f"{path.stem}.previous{path.suffix}")


def save_checkpoint(path: Union[str, Path], state: dict, keep_previous: bool = False) -> None:
    """Writes ``state`` (see :data:`REQUIRED`) to ``path`` atomically; with ``keep_previous`` the
    checkpoint it replaces moves to :func:`previous_path` (the trainer's two generations).

    The bytes go to a temporary file in the same folder and are flushed to disk; only then does the
    old ``path`` become the previous checkpoint and the temporary file ``path``, each in one
    ``os.replace``: a reader, or a resume after a crash, sees whole checkpoints only (at worst the
    previous one alone, between the two renames).

    Raises:
        ValueError: ``state`` lacks a required key, or its model holds non-finite weights (such a
            checkpoint could only resume a broken run).
        CheckpointWriteError: writing failed (disk full, ...); ``path`` and the previous
            checkpoint are left as they were and no temporary file remains.
    """
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"save_checkpoint: argument 'state' lacks keys {missing}")
    _require_finite(state["model"], f"save_checkpoint: step {state['step']}'s model")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, "version": VERSION, **state}, f)
            f.flush()
            os.fsync(f.fileno())
        if keep_previous and path.exists():
            os.replace(path, previous_path(path))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        raise CheckpointWriteError(
            f"could not write the checkpoint of step {state['step']} to '{path}' ({e}); the "
            f"checkpoints already in '{path.parent}' are unchanged") from e
    finally:
        if tmp.exists():
            tmp.unlink()


def _fsync_dir(folder: Path) -> None:
    """Makes the renames in ``folder`` durable (where the platform can open a directory)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _require_finite(tensors: dict, what: str) -> None:
    """Raises ValueError naming the floating tensors of ``tensors`` with a NaN or an infinity."""
    names = [k for k, v in tensors.items() if torch.is_tensor(v) and v.is_floating_point()]
    if not names:
        return
    flags = [torch.isfinite(tensors[k]).all() for k in names]
    finite = torch.stack([f.to(flags[0].device) for f in flags]).tolist()  # one sync per device
    bad = [k for k, ok in zip(names, finite) if not ok]
    if bad:
        raise ValueError(f"{what} has non-finite weights in {bad[:5]}{' ...' if len(bad) > 5 else ''}; "
                         f"not written")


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
        # torch's refusal of a global it does not allow; other refusals (an unknown opcode) are
        # bytes that are no pickle at all.
        refused = [line.strip() for line in str(e).splitlines() if "Unsupported global" in line]
        if refused:
            raise CheckpointError(f"checkpoint '{path}' holds objects that are not tensors or plain "
                                  f"containers and was not unpickled: {refused[0].split('. ')[0]}") from e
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


def load_latest_checkpoint(path: Union[str, Path], map_location="cpu"
                           ) -> Optional[Tuple[dict, Path, List[str]]]:
    """The newest readable of ``path`` and its :func:`previous_path`, for a resume.

    Returns None when neither file exists, else ``(state, the file read, notes)`` where ``notes``
    says why each newer file was passed over (missing, truncated, corrupt, foreign).

    Raises:
        CheckpointError: files exist but none reads; the message gives each file's reason.
    """
    candidates = [Path(path), previous_path(path)]
    if not any(p.exists() for p in candidates):
        return None
    notes = []
    for p in candidates:
        if not p.exists():
            notes.append(f"checkpoint '{p}' does not exist" + (
                " (a save stopped between its two renames)" if p == candidates[0] else ""))
            continue
        try:
            return load_checkpoint(p, map_location), p, notes
        except CheckpointError as e:
            notes.append(str(e))
    raise CheckpointError("no readable checkpoint to resume from: " + "; ".join(notes))


def _first_line(e: Exception) -> str:
    """The informative line of ``e``: torch's unpickler hides its reason behind advice."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    return (text.strip().splitlines() or [type(e).__name__])[0]


def _corrupt(path: Path, e: Exception) -> CheckpointError:
    return CheckpointError(f"checkpoint '{path}' is truncated or corrupt ({path.stat().st_size} bytes): "
                           f"{_first_line(e)}")


def rng_state(device: torch.device = torch.device("cpu")) -> dict:
    """The torch CPU, ``device``'s CUDA (if it is a GPU), NumPy and Python random states, as tensors
    and plain containers."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
        "python": random.getstate(),
    }


def set_rng_state(state: dict, device: torch.device = torch.device("cpu")) -> None:
    """Restores what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate(state["python"])
