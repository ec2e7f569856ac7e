"""Depth and free space rendered from occupancy along rays: ``torch.ops.uno.render_depth``.

Sample ``i`` of every ray lies at depth ``step * i`` metres from the ray's origin.
"""

import math
import sys

import torch

from . import _checks

MODES = ("threshold", "expected", "free_space")
_OP = "render_depth"
_BACKWARD_OP = "render_depth_backward"


def _check_mode(op: str, mode) -> None:
    if not isinstance(mode, str) or mode not in MODES:
        _checks.fail(op, "mode", f'must be "threshold", "expected" or "free_space", got {mode!r}')


def _check_occ(op: str, occ) -> None:
    _checks.tensor(op, "occ", occ, dim=2, dtypes=_checks.FLOATS)
    if occ.shape[1] == 0:
        _checks.fail(op, "occ", f"must have at least one sample per ray, got shape {tuple(occ.shape)}")


FLOAT32_TINY, FLOAT32_MAX = 2.0**-126, (2 - 2.0**-23) * 2.0**127


def _float32(x: float) -> float:
    """``x`` (normal, > 0) rounded to the nearest float32, ties to even; inf past its range.
    Pure Python, so that torch.compile traces it as constants."""
    mantissa, exponent = math.frexp(x)
    rounded = math.ldexp(round(mantissa * 2**24), exponent - 24)
    return rounded if rounded <= FLOAT32_MAX else math.inf


def _check_step(op: str, occ, step) -> None:
    """``step`` is a normal number of occ's dtype, the type the kernels compute depths in, and
    the deepest sample's depth ``step * (S - 1)`` is finite in it (as csrc/render_depth.cpp)."""
    step = _checks.finite_scalar(op, "step", step, positive=True)
    samples = occ.shape[1]
    if isinstance(step, torch.SymFloat) or not isinstance(samples, int):
        return
    single = occ.dtype == torch.float32
    tiny, top = (FLOAT32_TINY, FLOAT32_MAX) if single else (sys.float_info.min, sys.float_info.max)
    if not tiny <= step <= top:
        _checks.fail(op, "step", f"must lie in the normal range of occ's dtype {occ.dtype} "
                     f"([{tiny:g}, {top:g}]), got {step}")
    # The kernels' product: a float32 product of float32 factors is exact in float64, then rounded.
    last = _float32(_float32(samples - 1) * _float32(step)) if single and samples > 1 \
        else (samples - 1) * step
    if not math.isfinite(last):
        _checks.fail(op, "step", f"puts the last sample at depth step * (S - 1) beyond the range "
                     f"of occ's dtype {occ.dtype} ({top:g}), got {step} with S = {samples}")


def _check_args(occ, step: float, mode: str, tau: float) -> None:
    _check_mode(_OP, mode)
    _check_occ(_OP, occ)
    _check_step(_OP, occ, step)
    _checks.finite_scalar(_OP, "tau", tau)


def _check_backward_args(grad, occ, step: float, mode: str) -> None:
    _check_mode(_BACKWARD_OP, mode)
    if mode == "threshold":
        _checks.fail(_BACKWARD_OP, "mode", '"threshold" has no gradient')
    _check_occ(_BACKWARD_OP, occ)
    _check_step(_BACKWARD_OP, occ, step)
    sizes = occ.shape[:1] if mode == "expected" else occ.shape
    _checks.tensor(_BACKWARD_OP, "grad", grad, dim=len(sizes), sizes=sizes)
    _checks.same_device(_BACKWARD_OP, "grad", grad, "occ", occ)
    _checks.same_dtype(_BACKWARD_OP, "grad", grad, "occ", occ)


def render_depth(occ: torch.Tensor, step: float, mode: str, tau: float = 0.5) -> torch.Tensor:
    """Renders occupancy probabilities along rays.

    Args:
        occ: ``[R, S]`` float32 or float64 probabilities, any strides, ``S >= 1``; sample ``i``
            lies at depth ``d_i = step * i``.
        step: sample spacing in metres, finite and positive: a normal number of occ's dtype
            (float32: in [1.2e-38, 3.4e38]) with the last depth ``step * (S - 1)`` finite in it.
        mode: ``"threshold"``: ``[R]`` depth (m) of the first sample with ``occ > tau``, or
            ``d_{S-1}`` when none is; not differentiable (the output does not require grad).
            ``"expected"``: ``[R]`` expected depth (m) ``sum_i d_i T_i o_i`` with transmittance
            ``T_i = prod_{j<i} (1 - o_j)``; differentiable in ``occ``.
            ``"free_space"``: ``[R, S]`` ``1 - cummax(occ)`` along each ray; differentiable in
            ``occ`` (ties in the running maximum go to the later sample, as in ``torch.cummax``).
        tau: the threshold of ``"threshold"``, finite.
    """
    _check_args(occ, step, mode, tau)
    return torch.ops.uno.render_depth(occ, step, mode, tau)


@torch.library.register_fake("uno::render_depth")
def _render_depth_fake(occ, step, mode, tau=0.5):
    _check_args(occ, step, mode, tau)
    # new_empty, not empty_like: the kernels' outputs are contiguous whatever occ's strides.
    return occ.new_empty(occ.shape if mode == "free_space" else occ.shape[:1])


@torch.library.register_fake("uno::render_depth_backward")
def _render_depth_backward_fake(grad, occ, step, mode):
    _check_backward_args(grad, occ, step, mode)
    return occ.new_empty(occ.shape)


def _setup_context(ctx, inputs, output):
    occ, step, mode = inputs[:3]
    if mode == "threshold":
        ctx.mark_non_differentiable(output)
    ctx.save_for_backward(occ)
    ctx.step = step
    ctx.mode = mode


def _backward(ctx, grad):
    (occ,) = ctx.saved_tensors
    grad_occ = torch.ops.uno.render_depth_backward(grad, occ, ctx.step, ctx.mode)
    return grad_occ, None, None, None


torch.library.register_autograd("uno::render_depth", _backward, setup_context=_setup_context)
