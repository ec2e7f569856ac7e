"""Argument checks shared by the wrappers and the fake kernels.

Errors read ``"<op>: argument '<name>' <what is wrong>, got <what was given>"``, the same form as
the C++ kernels' checks in ``csrc/common.h``.
"""

import contextlib
import contextvars
import math
import numbers
from collections.abc import Iterable, Iterator
from typing import Sequence

import torch

FLOATS = (torch.float32, torch.float64)
FLOATS_AND_HALF = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


_VALUE_CHECKS = contextvars.ContextVar("uno_value_checks", default=True)


def value_checks_enabled() -> bool:
    """Whether the checks that read tensor values (a device synchronisation on CUDA) run: true
    unless inside :func:`value_checks` ``(False)`` or a ``torch.compile`` trace."""
    # is_compiling() first: dynamo cannot trace ContextVar.get.
    return not torch.compiler.is_compiling() and _VALUE_CHECKS.get()


@contextlib.contextmanager
def value_checks(enabled: bool) -> Iterator[None]:
    """Turns the value-reading checks of the wrappers (and of ``uno``'s model inputs) on or off
    inside the block. A training loop turns them off so that no step waits for the GPU; the
    kernels still never write out of bounds (they drop out-of-range entries), but bad values are
    then not reported."""
    token = _VALUE_CHECKS.set(bool(enabled))
    try:
        yield
    finally:
        _VALUE_CHECKS.reset(token)


def fail(op: str, name: str, what: str) -> None:
    raise ValueError(f"{op}: argument '{name}' {what}")


def tensor(op: str, name: str, t, dim: int = None, dtypes: Iterable = None,
           sizes: Sequence = None) -> None:
    """Checks type, rank, dtype and sizes (``None`` entries of ``sizes`` are free)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: argument '{name}' must be a torch.Tensor, got {type(t).__name__}")
    if dim is not None and t.dim() != dim:
        fail(op, name, f"must have {dim} dimensions, got shape {tuple(t.shape)}")
    if dtypes is not None and t.dtype not in tuple(dtypes):
        fail(op, name, f"has an unsupported dtype, got {t.dtype}")
    if sizes is not None:
        for d, s in enumerate(sizes):
            if s is not None and t.shape[d] != s:
                fail(op, name, f"must have size {s} in dimension {d}, got shape {tuple(t.shape)}")


def same_device(op: str, name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.device != ref.device:
        fail(op, name, f"must be on the device of '{ref_name}' ({ref.device}), got {t.device}")


def same_dtype(op: str, name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if t.dtype != ref.dtype:
        fail(op, name, f"must have the dtype of '{ref_name}' ({ref.dtype}), got {t.dtype}")


def real(op: str, name: str, x) -> float:
    """``x`` as a float: a Python, numpy or other ``numbers.Real`` number, as the raw ops take
    (a traced symbolic float passes as it is)."""
    if isinstance(x, torch.SymFloat):
        return x
    if not isinstance(x, numbers.Real):
        raise TypeError(f"{op}: argument '{name}' must be a real number, got {x!r} "
                        f"({type(x).__name__})")
    return float(x)


def integer(op: str, name: str, x) -> int:
    """``x`` as an int: a Python, numpy or other ``numbers.Integral`` that fits int64 (a float,
    even a whole one, is refused, as the raw ops refuse it, rather than truncated; a traced
    symbolic int passes as it is)."""
    if isinstance(x, torch.SymInt):
        return x
    if not isinstance(x, numbers.Integral):
        raise TypeError(f"{op}: argument '{name}' must be an integer, got {x!r} "
                        f"({type(x).__name__})")
    x = int(x)
    if not -(2**63) <= x < 2**63:
        fail(op, name, f"must fit in int64, got {x}")
    return x


def _entries(op: str, name: str, v, size: int, kind: str) -> list:
    if isinstance(v, (str, bytes)) or not isinstance(v, Iterable):
        raise TypeError(f"{op}: argument '{name}' must be a sequence of {size} {kind}, got {v!r}")
    return list(v)


def float_list(op: str, name: str, v, size: int, positive: bool = False) -> list:
    """Checks a grid-spec sequence of ``size`` finite (and optionally positive) real numbers and
    returns it as a list of floats."""
    v = [real(op, name, x) for x in _entries(op, name, v, size, "real numbers")]
    if len(v) != size:
        fail(op, name, f"must have {size} entries, got {v}")
    if not all(math.isfinite(x) for x in v if not isinstance(x, torch.SymFloat)):
        fail(op, name, f"must be finite, got {v}")
    if positive and not all(x > 0 for x in v):
        fail(op, name, f"must be positive, got {v}")
    return v


def int_list(op: str, name: str, v, size: int) -> list:
    """Checks a sequence of ``size`` positive integers (grid shapes) and returns it as a list of
    ints; non-integers are refused, never truncated."""
    v = [integer(op, name, x) for x in _entries(op, name, v, size, "integers")]
    if len(v) != size:
        fail(op, name, f"must have {size} entries, got {v}")
    if not all(x > 0 for x in v):
        fail(op, name, f"must be positive, got {v}")
    return v


def finite_scalar(op: str, name: str, x, positive: bool = False) -> float:
    """Checks a finite (and optionally positive) real number and returns it as a float."""
    x = real(op, name, x)
    if not isinstance(x, torch.SymFloat) and not math.isfinite(x):
        fail(op, name, f"must be finite, got {x}")
    if positive and not x > 0:
        fail(op, name, f"must be positive, got {x}")
    return x
