"""Depth and free space rendered from occupancy along rays: ``torch.ops.uno.render_depth``.

Sample ``i`` of every ray lies at depth ``step * i`` metres from the ray's origin.
"""

import torch

from . import _checks

MODES = ("threshold", "expected", "free_space")
_OP = "render_depth"
_BACKWARD_OP = "render_depth_backward"
_FREE_SPACE_OP = "render_free_space"
_FREE_SPACE_BACKWARD_OP = "render_free_space_backward"


def _check_mode(op: str, mode) -> None:
    if mode not in MODES:
        _checks.fail(op, "mode", f'must be "threshold", "expected" or "free_space", got {mode!r}')


def _check_occ(op: str, occ, name: str = "occ") -> None:
    _checks.tensor(op, name, occ, dim=2, dtypes=_checks.FLOATS)
    _checks.contiguous(op, name, occ)
    if occ.shape[1] == 0:
        _checks.fail(op, name, f"must have at least one sample per ray, got shape {tuple(occ.shape)}")


def _check_args(occ, step: float, mode: str, tau: float) -> None:
    _check_mode(_OP, mode)
    _check_occ(_OP, occ)
    _checks.finite_scalar(_OP, "step", step, positive=True)
    _checks.finite_scalar(_OP, "tau", tau)


def _check_backward_args(grad, occ, step: float, mode: str) -> None:
    _check_mode(_BACKWARD_OP, mode)
    if mode == "threshold":
        _checks.fail(_BACKWARD_OP, "mode", '"threshold" has no gradient')
    _check_occ(_BACKWARD_OP, occ)
    _checks.finite_scalar(_BACKWARD_OP, "step", step, positive=True)
    sizes = occ.shape[:1] if mode == "expected" else occ.shape
    _checks.tensor(_BACKWARD_OP, "grad", grad, dim=len(sizes), sizes=sizes)
    _checks.same_device(_BACKWARD_OP, "grad", grad, "occ", occ)
    _checks.same_dtype(_BACKWARD_OP, "grad", grad, "occ", occ)
    _checks.contiguous(_BACKWARD_OP, "grad", grad)


def render_depth(occ: torch.Tensor, step: float, mode: str, tau: float = 0.5) -> torch.Tensor:
    """Renders occupancy probabilities along rays.

    Args:
        occ: ``[R, S]`` float32 or float64 probabilities, contiguous, ``S >= 1``; sample ``i`` lies
            at depth ``d_i = step * i``.
        step: sample spacing in metres, finite and positive.
        mode: ``"threshold"``: ``[R]`` depth (m) of the first sample with ``occ > tau``, or
            ``d_{S-1}`` when none is; not differentiable (the output does not require grad).
            ``"expected"``: ``[R]`` expected depth (m) ``sum_i d_i T_i o_i`` with transmittance
            ``T_i = prod_{j<i} (1 - o_j)``; differentiable in ``occ``.
            ``"free_space"``: ``[R, S]`` ``1 - cummax(occ)`` along each ray; differentiable in
            ``occ`` (ties in the running maximum go to the later sample, as in ``torch.cummax``);
            computed by ``torch.ops.uno.render_free_space``, which also keeps the record bits (the
            samples that take over the maximum) so that the backward reads only them and the
            gradient.
        tau: the threshold of ``"threshold"``, finite.
    """
    _check_args(occ, step, mode, tau)
    if mode == "free_space":  # keeps its records, so the backward need not read occ again
        return torch.ops.uno.render_free_space(occ)[0]
    return torch.ops.uno.render_depth(occ, step, mode, tau)


def record_words(samples: int, dtype: torch.dtype) -> int:
    """int32 words of ``render_free_space`` records per ray: one bit per sample, in chunks of
    32 x V samples, V = 16 bytes / element size (csrc/render_depth.h gives the bit layout)."""
    v = 16 // dtype.itemsize
    return -(-samples // (32 * v)) * v


@torch.library.register_fake("uno::render_depth")
def _render_depth_fake(occ, step, mode, tau=0.5):
    _check_args(occ, step, mode, tau)
    return torch.empty_like(occ) if mode == "free_space" else occ.new_empty(occ.shape[:1])


@torch.library.register_fake("uno::render_depth_backward")
def _render_depth_backward_fake(grad, occ, step, mode):
    _check_backward_args(grad, occ, step, mode)
    return torch.empty_like(occ)


@torch.library.register_fake("uno::render_free_space")
def _render_free_space_fake(occ):
    _check_occ(_FREE_SPACE_OP, occ)
    return torch.empty_like(occ), occ.new_empty((occ.shape[0], record_words(occ.shape[1], occ.dtype)),
                                                dtype=torch.int32)


@torch.library.register_fake("uno::render_free_space_backward")
def _render_free_space_backward_fake(grad, records):
    _check_occ(_FREE_SPACE_BACKWARD_OP, grad, name="grad")
    sizes = (grad.shape[0], record_words(grad.shape[1], grad.dtype))
    _checks.tensor(_FREE_SPACE_BACKWARD_OP, "records", records, dim=2, sizes=sizes,
                   dtypes=(torch.int32,))
    _checks.same_device(_FREE_SPACE_BACKWARD_OP, "records", records, "grad", grad)
    return torch.empty_like(grad)


def _setup_context(ctx, inputs, output):
    occ, step, mode = inputs[:3]
    if mode == "threshold":
        ctx.mark_non_differentiable(output)
    ctx.save_for_backward(occ)
    ctx.step = step
    ctx.mode = mode


def _backward(ctx, grad):
    (occ,) = ctx.saved_tensors
    grad_occ = torch.ops.uno.render_depth_backward(grad.contiguous(), occ, ctx.step, ctx.mode)
    return grad_occ, None, None, None


torch.library.register_autograd("uno::render_depth", _backward, setup_context=_setup_context)


def _free_space_setup_context(ctx, inputs, output):
    records = output[1]
    ctx.mark_non_differentiable(records)
    ctx.save_for_backward(records)


def _free_space_backward(ctx, grad, _grad_records):
    (records,) = ctx.saved_tensors
    return torch.ops.uno.render_free_space_backward(grad.contiguous(), records)


torch.library.register_autograd("uno::render_free_space", _free_space_backward,
                                setup_context=_free_space_setup_context)
