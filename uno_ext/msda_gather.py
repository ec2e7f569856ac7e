"""msda_gather: the sampling step of multi-scale deformable attention (Zhu et al., ICLR 2021), every
level, head and point of a query in one op.

Serves the encoder's deformable attention: the value tokens of all levels stay in the
``[B, N, heads, D]`` layout the value projection produces, no per-level copies.
"""

from typing import Sequence, Tuple, Union

import torch

from . import _checks

OP = "msda_gather"
BACKWARD_OP = "msda_gather_backward"
MAX_LEVELS = 8  # csrc/msda_gather.h's kMaxLevels

Shapes = Union[Sequence[Tuple[int, int]], torch.Tensor]


def flat_shapes(op: str, shapes: Shapes) -> list:
    """``[(rows, cols), ...]`` or an integer tensor ``[L, 2]`` -> the op's flat list
    ``[rows_0, cols_0, rows_1, ...]``, checked (1 to MAX_LEVELS levels, every size >= 1)."""
    if isinstance(shapes, torch.Tensor):
        if shapes.dtype.is_floating_point or shapes.is_complex() or shapes.dtype == torch.bool:
            _checks.fail(op, "shapes", f"must hold integers, got {shapes.dtype}")
        if shapes.dim() != 2 or shapes.shape[1] != 2:
            _checks.fail(op, "shapes", f"must have shape [L, 2], got {tuple(shapes.shape)}")
        pairs = shapes.tolist()
    else:
        pairs = [tuple(pair) for pair in shapes]
        if any(len(pair) != 2 for pair in pairs):
            _checks.fail(op, "shapes", f"must list (rows, cols) pairs, got {pairs}")
    if not 1 <= len(pairs) <= MAX_LEVELS:
        _checks.fail(op, "shapes", f"must list 1 to {MAX_LEVELS} levels, got {len(pairs)}")
    flat = [int(x) for pair in pairs for x in pair]
    if not all(x >= 1 for x in flat):
        _checks.fail(op, "shapes", f"must have every rows and cols >= 1, got {pairs}")
    return flat


def _pairs(op: str, flat) -> list:
    """The op's flat shapes list back to (rows, cols) pairs (an odd length is an error)."""
    if len(flat) % 2:
        _checks.fail(op, "shapes",
                     f"must list (rows, cols) of each level (2 L entries), got {list(flat)}")
    return list(zip(flat[0::2], flat[1::2]))


def check_inputs(op: str, value, flat: list, loc, weight) -> None:
    """Raises naming the argument when the inputs break the contract of :func:`msda_gather`."""
    levels = len(flat) // 2
    _checks.tensor(op, "value", value, dim=4, dtypes=_checks.FLOATS_AND_HALF)
    tokens = sum(rows * cols for rows, cols in zip(flat[0::2], flat[1::2]))
    if value.shape[1] != tokens:
        _checks.fail(op, "value", f"must have N = sum of rows * cols over the levels ({tokens}) in "
                     f"dimension 1, got shape {tuple(value.shape)}")
    B, heads = value.shape[0], value.shape[2]
    _checks.tensor(op, "loc", loc, dim=6, dtypes=_checks.FLOATS,
                   sizes=(B, None, heads, levels, None, 2))
    _checks.same_device(op, "loc", loc, "value", value)
    _checks.tensor(op, "weight", weight, dim=5)
    _checks.same_dtype(op, "weight", weight, "loc", loc)
    _checks.tensor(op, "weight", weight, sizes=loc.shape[:5])
    _checks.same_device(op, "weight", weight, "value", value)


def msda_gather(value: torch.Tensor, shapes: Shapes, loc: torch.Tensor,
                weight: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear samples of every level, summed over levels and points, per head.

    Args:
        value: ``[B, N, heads, D]``, float32 / float64 / bfloat16 / float16: the levels' maps,
            each row-major (``rows_l * cols_l`` tokens), concatenated along N.
        shapes: the levels' ``(rows, cols)`` as a sequence of pairs or an integer tensor
            ``[L, 2]`` (read on the host), 1 to 8 levels.
        loc: ``[B, Q, heads, L, P, 2]`` float32 / float64, in pixels of each level: ``[..., 0]``
            is x along cols, ``[..., 1]`` is y along rows, pixel ``(i, j)`` centred at
            ``(j + 0.5, i + 0.5)``; a level is zero outside ``[0, cols) x [0, rows)``; non-finite
            locations contribute zero and get zero gradient.
        weight: ``[B, Q, heads, L, P]`` in loc's dtype (the attention weights).

        Any strides: the kernels read a non-contiguous tensor through a contiguous copy.

    Returns:
        ``[B, Q, heads, D]`` in value's dtype: ``out[b, q, h] = sum_{l, p} weight[b, q, h, l, p]
        * bilinear(level l of value[b, :, h], loc[b, q, h, l, p])``, accumulated in float32
        (float64 for float64 value). Differentiable in value, loc and weight; the backward is
        deterministic (no atomics).
    """
    flat = flat_shapes(OP, shapes)
    check_inputs(OP, value, flat, loc, weight)
    return torch.ops.uno.msda_gather(value, flat, loc, weight)


@torch.library.register_fake("uno::msda_gather")
def _msda_gather_fake(value, shapes, loc, weight):
    check_inputs(OP, value, flat_shapes(OP, _pairs(OP, shapes)), loc, weight)
    return value.new_empty((value.shape[0], loc.shape[1], value.shape[2], value.shape[3]))


@torch.library.register_fake("uno::msda_gather_backward")
def _msda_gather_backward_fake(grad_out, value, shapes, loc, weight, output_mask):
    check_inputs(BACKWARD_OP, value, flat_shapes(BACKWARD_OP, _pairs(BACKWARD_OP, shapes)), loc,
                 weight)
    _checks.tensor(BACKWARD_OP, "grad_out", grad_out, dim=4,
                   sizes=(value.shape[0], loc.shape[1], value.shape[2], value.shape[3]))
    _checks.same_dtype(BACKWARD_OP, "grad_out", grad_out, "value", value)
    likes = (value, loc, weight)
    return tuple(like.new_empty(like.shape if wanted else (0,))
                 for like, wanted in zip(likes, output_mask))


def _setup_context(ctx, inputs, output):
    value, shapes, loc, weight = inputs
    ctx.shapes = shapes
    ctx.save_for_backward(value, loc, weight)


def _backward(ctx, grad):
    value, loc, weight = ctx.saved_tensors
    want_value, _, want_loc, want_weight = ctx.needs_input_grad
    grad_value, grad_loc, grad_weight = torch.ops.uno.msda_gather_backward(
        grad, value, ctx.shapes, loc, weight, [want_value, want_loc, want_weight])
    return (grad_value if want_value else None, None, grad_loc if want_loc else None,
            grad_weight if want_weight else None)


torch.library.register_autograd("uno::msda_gather", _backward, setup_context=_setup_context)
