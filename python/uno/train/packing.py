"""Windows through the data loader's workers as one byte buffer each.

A worker hands every tensor of a batch to the main process as a shared-memory file of its own, and the
main process pays a socket handshake for each (16 per step of two windows; together about 9 ms of a
2-core CPU), then the pin-memory thread pins each tensor apart. Packed in the worker, a window's tensors
are views of one buffer: one file and one pinned copy per window, the same values.
"""

import copy
import math
from typing import NamedTuple

import torch

ALIGN = 64  # bytes between the starts of two tensors in a buffer: every dtype's view is aligned


class _Slot(NamedTuple):
    offset: int  # bytes
    dtype: torch.dtype
    shape: tuple


class PackedWindow:
    """A window dict whose top-level tensors live in one flat uint8 ``buffer``; :meth:`unpack` gives the
    dict back, its tensors views of the buffer (contiguous, same dtypes, shapes and values)."""

    def __init__(self, sample: dict):
        slots, total = {}, 0
        for key, value in sample.items():
            if torch.is_tensor(value):
                slots[key] = _Slot(total, value.dtype, tuple(value.shape))
                total += -(-value.numel() * value.element_size() // ALIGN) * ALIGN
        self.buffer = torch.empty(total, dtype=torch.uint8)
        self.fields = {key: slots.get(key, value) for key, value in sample.items()}
        for key, slot in slots.items():
            self._view(slot).copy_(sample[key])

    def _view(self, slot: _Slot) -> torch.Tensor:
        size = math.prod(slot.shape) * slot.dtype.itemsize
        return self.buffer[slot.offset:slot.offset + size].view(slot.dtype).view(slot.shape)

    def pin_memory(self) -> "PackedWindow":
        """The window with its buffer in pinned memory (what the loader's pin-memory thread calls)."""
        pinned = copy.copy(self)
        pinned.buffer = self.buffer.pin_memory()
        return pinned

    def unpack(self) -> dict:
        """The window dict, its tensors views of ``buffer``."""
        return {key: self._view(value) if isinstance(value, _Slot) else value for key, value in self.fields.items()}


def pack_windows(samples: list) -> list:
    """The loader's ``collate_fn`` in its workers: each window dict of the batch packed."""
    return [PackedWindow(s) if isinstance(s, dict) else s for s in samples]


def unpack_windows(batch: list) -> list:
    """The batch of :func:`pack_windows` as window dicts again (anything not packed as it came)."""
    return [s.unpack() if isinstance(s, PackedWindow) else s for s in batch]
