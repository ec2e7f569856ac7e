"""deformable_gather: bilinear samples of a channels-last feature map at continuous locations.

Serves UnO's implicit decoder (features of the map Z at the query point and at its predicted offset);
the encoder's multi-scale deformable attention uses :func:`uno_ext.msda_gather`, the same sampling
for every level and head in one call.
"""

from typing import Optional

import torch

from . import _checks

OP = "deformable_gather"
BACKWARD_OP = "deformable_gather_backward"


def check_inputs(op: str, value, loc, weight) -> None:
    """Raises naming the argument when the inputs break the contract of :func:`deformable_gather`."""
    _checks.tensor(op, "value", value, dim=4, dtypes=_checks.FLOATS_AND_HALF)
    if value.shape[1] < 1 or value.shape[2] < 1:
        _checks.fail(op, "value", f"must have a non-empty map (H, W >= 1), got shape {tuple(value.shape)}")
    _checks.tensor(op, "loc", loc, dim=4, dtypes=_checks.FLOATS, sizes=(value.shape[0], None, None, 2))
    _checks.same_device(op, "loc", loc, "value", value)
    if weight is not None:
        _checks.tensor(op, "weight", weight, dim=3)
        _checks.same_dtype(op, "weight", weight, "loc", loc)
        _checks.tensor(op, "weight", weight, sizes=loc.shape[:3])
        _checks.same_device(op, "weight", weight, "value", value)


def deformable_gather(value: torch.Tensor, loc: torch.Tensor,
                      weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Weighted sum over K bilinear samples of a channels-last map.

    Args:
        value: ``[B, H, W, C]`` map, float32 / float64 / bfloat16 / float16.
        loc: ``[B, Q, K, 2]`` float32 / float64 sample locations in pixels: ``loc[..., 0]`` is x
            along W (columns), ``loc[..., 1]`` is y along H (rows); pixel ``(i, j)`` has its centre
            at ``(j + 0.5, i + 0.5)``. The map is zero outside ``[0, W) x [0, H)``; non-finite
            locations contribute zero and get zero gradient.
        weight: ``[B, Q, K]`` in loc's dtype, or ``None`` for all ones.

        Any strides: the kernels read a non-contiguous tensor through a contiguous copy.

    Returns:
        ``[B, Q, C]`` in value's dtype: ``out[b, q] = sum_k weight[b, q, k] *
        bilinear(value[b], loc[b, q, k])``, accumulated in float32 (float64 for float64 value).
        Differentiable in value, loc and weight.
    """
    check_inputs(OP, value, loc, weight)
    return torch.ops.uno.deformable_gather(value, loc, weight)


@torch.library.register_fake("uno::deformable_gather")
def _deformable_gather_fake(value, loc, weight):
    check_inputs(OP, value, loc, weight)
    return value.new_empty((value.shape[0], loc.shape[1], value.shape[3]))


@torch.library.register_fake("uno::deformable_gather_backward")
def _deformable_gather_backward_fake(grad_out, value, loc, weight, output_mask):
    check_inputs(BACKWARD_OP, value, loc, weight)
    _checks.tensor(BACKWARD_OP, "grad_out", grad_out)
    _checks.same_device(BACKWARD_OP, "grad_out", grad_out, "value", value)
    _checks.tensor(BACKWARD_OP, "grad_out", grad_out, dim=3,
                   sizes=(value.shape[0], loc.shape[1], value.shape[3]))
    _checks.same_dtype(BACKWARD_OP, "grad_out", grad_out, "value", value)
    if len(output_mask) != 3:  # the CPU and CUDA kernels get a bool[3] from torch's parser
        _checks.fail(BACKWARD_OP, "output_mask", f"must have 3 entries, got {list(output_mask)}")
    shapes = (value.shape, loc.shape, loc.shape[:3])
    likes = (value, loc, loc)
    return tuple(like.new_empty(shape if wanted else (0,))
                 for shape, like, wanted in zip(shapes, likes, output_mask))


def _setup_context(ctx, inputs, output):
    value, loc, weight = inputs
    ctx.has_weight = weight is not None
    ctx.save_for_backward(value, loc, weight)


def _backward(ctx, grad):
    value, loc, weight = ctx.saved_tensors
    want_value, want_loc, want_weight = ctx.needs_input_grad
    want_weight = want_weight and ctx.has_weight
    grad_value, grad_loc, grad_weight = torch.ops.uno.deformable_gather_backward(
        grad, value, loc, weight, [want_value, want_loc, want_weight])
    return (grad_value if want_value else None, grad_loc if want_loc else None,
            grad_weight if want_weight else None)


torch.library.register_autograd("uno::deformable_gather", _backward, setup_context=_setup_context)
