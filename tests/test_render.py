"""render_depth: op vs the pure-PyTorch reference, gradients, registration, bad input, threads."""

import numpy as np
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

import uno_ext
from conftest import assert_strides_do_not_matter, cuda_only, strided_views
from uno_ext import reference

DTYPES = [torch.float32, torch.float64]
MODES = ["threshold", "expected", "free_space"]
GRAD_MODES = ["expected", "free_space"]
SIZES = [(1, 1), (3, 2), (7, 17), (64, 300), (129, 1000), (5, 5000)]  # 5000: > 32 CUDA chunks
STEP = 0.1


def render_inputs(rays, samples, dtype=torch.float32, device="cpu", gen=None, distinct=False):
    """Occupancy ``[rays, samples]`` shaped like a model's along LiDAR rays.

    Mostly free space (sigmoid of logits around -4) with one surface bump per ray at a random
    depth: transmittance stays high up to the surface and drops there, as along real rays (uniform
    noise would drive it to zero within a few samples and leave most gradients zero).
    ``distinct`` instead gives well-separated distinct values (gap ``1 / (rays * samples)``), so
    cummax has no ties and finite differences do not flip it.
    """
    if distinct:
        n = rays * samples
        occ = (torch.randperm(n, generator=gen, dtype=torch.float64) + 0.5) / max(n, 1)
        return occ.view(rays, samples).to(dtype=dtype, device=device)
    i = torch.arange(samples, dtype=dtype)
    surface = torch.rand(rays, 1, generator=gen, dtype=dtype) * samples
    width = 1 + 4 * torch.rand(rays, 1, generator=gen, dtype=dtype)
    logits = torch.randn(rays, samples, generator=gen, dtype=dtype).mul_(1.5).sub_(4)
    logits += (i - surface).div_(width).square_().neg_().exp_().mul_(10)  # in place: bench scale
    return logits.sigmoid_().to(device)


def tolerances(dtype):
    return dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)


def upstream_grad(out, gen):
    return torch.randn(out.shape, generator=gen, dtype=out.dtype).to(out.device)


def grads(fn, occ, mode, grad_out):
    x = occ.clone().requires_grad_()
    out = fn(x, STEP, mode)
    out.backward(grad_out)
    return out.detach(), x.grad


def assert_matches_reference(occ, mode, gen, tau=0.5):
    """Forward (and backward where there is one) of the op vs the reference, and vs the CPU kernel
    for CUDA inputs."""
    tol = tolerances(occ.dtype)
    ours = uno_ext.render_depth(occ, STEP, mode, tau)
    torch.testing.assert_close(ours, reference.render_depth(occ, STEP, mode, tau), **tol)
    if occ.is_cuda:
        torch.testing.assert_close(ours.cpu(), uno_ext.render_depth(occ.cpu(), STEP, mode, tau), **tol)
    if mode not in GRAD_MODES:
        assert not ours.requires_grad
        return
    grad_out = upstream_grad(ours, gen)
    _, ours_grad = grads(uno_ext.render_depth, occ, mode, grad_out)
    _, ref_grad = grads(reference.render_depth, occ, mode, grad_out)
    torch.testing.assert_close(ours_grad, ref_grad, **tol)
    if occ.is_cuda:
        _, cpu_grad = grads(uno_ext.render_depth, occ.cpu(), mode, grad_out.cpu())
        torch.testing.assert_close(ours_grad.cpu(), cpu_grad, **tol)


# ---- correctness ----


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_matches_reference(device, dtype, mode, size, gen):
    assert_matches_reference(render_inputs(*size, dtype, device, gen), mode, gen)


@pytest.mark.parametrize("mode", MODES)
def test_hand_computed_values(device, mode):
    occ = torch.tensor([[0.0, 0.5, 1.0, 0.3], [0.2, 0.1, 0.2, 0.4]], device=device)
    # E_0 = 2 * 1 * 0.5 + 4 * 0.5 * 1; no sample of ray 1 exceeds 0.5, so it reads d_3 = 6.
    expected = {
        "threshold": [4.0, 6.0],
        "expected": [3.0, 2 * 0.8 * 0.1 + 4 * 0.8 * 0.9 * 0.2 + 6 * 0.8 * 0.9 * 0.8 * 0.4],
        "free_space": [[1.0, 0.5, 0.0, 0.0], [0.8, 0.8, 0.8, 0.6]],
    }[mode]
    out = uno_ext.render_depth(occ, 2.0, mode, 0.5)
    torch.testing.assert_close(out, torch.tensor(expected, device=device))


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_exact_zeros_and_ones(device, dtype, mode, gen):
    occ = render_inputs(33, 257, dtype, device, gen)
    pick = torch.rand(occ.shape, generator=gen).to(device)
    occ[pick < 0.05] = 0.0
    occ[pick > 0.99] = 1.0
    occ[0] = 1.0
    occ[1] = 0.0
    assert_matches_reference(occ, mode, gen)


@pytest.mark.parametrize("dtype", DTYPES)
def test_free_space_ties_follow_cummax(device, dtype, gen):
    occ = (render_inputs(40, 130, dtype, device, gen) * 4).round() / 4  # many equal values
    assert_matches_reference(occ, "free_space", gen)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_view_at_an_odd_offset(device, dtype, mode, gen):
    """A contiguous view whose data does not start on a 16-byte boundary (no vector loads)."""
    flat = render_inputs(1, 12 * 256 + 1, dtype, device, gen).view(-1)
    assert_matches_reference(flat[1:].view(12, 256), mode, gen)


@pytest.mark.parametrize("mode", MODES)
def test_single_sample(device, mode, gen):
    assert_matches_reference(render_inputs(9, 1, torch.float64, device, gen), mode, gen)


def test_threshold_without_any_sample_above_tau(device, gen):
    occ = render_inputs(20, 50, torch.float32, device, gen) * 0.5  # all <= 0.5
    out = uno_ext.render_depth(occ, 0.25, "threshold", 0.5)
    assert torch.equal(out, torch.full((20,), 0.25 * 49, device=device))


@pytest.mark.parametrize("mode", MODES)
def test_no_rays(device, mode, gen):
    occ = torch.empty(0, 12, device=device)
    out = uno_ext.render_depth(occ, STEP, mode)
    assert out.shape == ((0, 12) if mode == "free_space" else (0,))
    if mode in GRAD_MODES:
        x = occ.clone().requires_grad_()
        uno_ext.render_depth(x, STEP, mode).sum().backward()
        assert x.grad.shape == (0, 12)


# ---- gradients and registration ----


@pytest.mark.parametrize("size", [(1, 1), (3, 7), (2, 40)])
@pytest.mark.parametrize("mode", GRAD_MODES)
def test_gradcheck(device, mode, size, gen):
    occ = render_inputs(*size, torch.float64, device, gen, distinct=mode == "free_space")
    occ.requires_grad_()
    assert torch.autograd.gradcheck(lambda x: uno_ext.render_depth(x, STEP, mode), (occ,))


@pytest.mark.parametrize("layout", ["contiguous", "transposed", "sliced"])
@pytest.mark.parametrize("mode", MODES)
def test_opcheck(device, mode, gen, layout):
    occ = render_inputs(5, 70, torch.float64, device, gen, distinct=True)
    occ = occ if layout == "contiguous" else strided_views(occ)[layout]
    occ.requires_grad_(mode in GRAD_MODES)
    torch.library.opcheck(torch.ops.uno.render_depth.default, (occ, STEP, mode, 0.5))


def test_opcheck_backward(device, gen):
    occ = render_inputs(5, 70, torch.float64, device, gen, distinct=True)
    for mode, grad in [("expected", torch.randn(5, generator=gen, dtype=torch.float64)),
                       ("free_space", torch.randn(5, 70, generator=gen, dtype=torch.float64))]:
        torch.library.opcheck(torch.ops.uno.render_depth_backward.default,
                              (grad.to(device), occ, STEP, mode))


# Strided inputs: the kernels read a contiguous copy, so every layout gives the same bits.
LAYOUTS = ["transposed", "sliced", "offset"]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("mode", GRAD_MODES)
def test_a_strided_occ_gives_the_contiguous_result_and_gradient(device, gen, mode, layout):
    occ = render_inputs(7, 170, torch.float32, device, gen)  # 170: not a multiple of a vector
    grad = upstream_grad(occ[:, 0] if mode == "expected" else occ, gen)
    assert_strides_do_not_matter(uno_ext.render_depth, dict(occ=occ, step=STEP, mode=mode), grad,
                                 "occ", layout)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_threshold_of_a_strided_occ_is_the_contiguous_one(device, gen, layout):
    occ = render_inputs(7, 170, torch.float32, device, gen)
    expected = uno_ext.render_depth(occ, STEP, "threshold", 0.3)
    assert torch.equal(uno_ext.render_depth(strided_views(occ)[layout], STEP, "threshold", 0.3),
                       expected)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("mode", GRAD_MODES)
def test_backward_of_strided_arguments_equals_the_contiguous_one(device, gen, mode, layout):
    occ = render_inputs(7, 170, torch.float32, device, gen)
    grad = upstream_grad(occ[:, 0] if mode == "expected" else occ, gen)
    backward = torch.ops.uno.render_depth_backward
    expected = backward(grad, occ, STEP, mode)
    views = strided_views(grad)
    strided_grad = views.get(layout, views["sliced"])  # a 1-D grad has one strided layout
    got = backward(strided_grad, strided_views(occ)[layout], STEP, mode)
    assert got.is_contiguous() and torch.equal(got, expected)


def test_threshold_output_does_not_require_grad(device, gen):
    occ = render_inputs(4, 30, torch.float32, device, gen).requires_grad_()
    assert not uno_ext.render_depth(occ, STEP, "threshold").requires_grad


def test_torch_compile_fullgraph(device, gen):
    def render_all(occ):  # only the ops: inductor then has no C++ of its own to build
        return (uno_ext.render_depth(occ, STEP, "expected"),
                uno_ext.render_depth(occ, STEP, "free_space"),
                uno_ext.render_depth(occ, STEP, "threshold", 0.3))

    occ = render_inputs(6, 40, torch.float32, device, gen)
    eager_x, compiled_x = occ.clone().requires_grad_(), occ.clone().requires_grad_()
    eager = render_all(eager_x)
    compiled = torch.compile(render_all, fullgraph=True)(compiled_x)
    torch.testing.assert_close(compiled, eager)
    grad_outs = [upstream_grad(out, gen) for out in eager[:2]]
    torch.autograd.backward(eager[:2], grad_outs)
    torch.autograd.backward(compiled[:2], grad_outs)
    torch.testing.assert_close(compiled_x.grad, eager_x.grad)


# ---- bad input: each raises from the op and from the wrapper, naming the argument ----


def assert_both_raise(name, occ, step=STEP, mode="expected", tau=0.5):
    for fn in (torch.ops.uno.render_depth, uno_ext.render_depth):
        with pytest.raises((RuntimeError, ValueError, TypeError), match=f"'{name}'"):
            fn(occ, step, mode, tau)


def assert_backward_raises(name, grad, occ, step=STEP, mode="expected"):
    """The backward op and its fake kernel (what torch.compile traces) raise naming ``name``."""
    with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
        torch.ops.uno.render_depth_backward(grad, occ, step, mode)
    with FakeTensorMode() as fake:
        grad, occ = fake.from_tensor(grad), fake.from_tensor(occ)
        with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
            torch.ops.uno.render_depth_backward(grad, occ, step, mode)


@pytest.mark.parametrize("dtype", [torch.float16, torch.int32])
def test_bad_occ_dtype(device, dtype):
    assert_both_raise("occ", torch.zeros(3, 5, dtype=dtype, device=device))


@pytest.mark.parametrize("shape", [(15,), (3, 5, 2)])
def test_bad_occ_shape(device, shape):
    assert_both_raise("occ", torch.rand(shape, device=device))


def test_occ_without_samples(device):
    assert_both_raise("occ", torch.empty(4, 0, device=device))


@pytest.mark.parametrize("step", [float("nan"), float("inf")])
def test_non_finite_step(device, step):
    assert_both_raise("step", torch.rand(3, 5, device=device), step=step)


@pytest.mark.parametrize("step", [0.0, -0.1])
def test_non_positive_step(device, step):
    assert_both_raise("step", torch.rand(3, 5, device=device), step=step)


@pytest.mark.parametrize("tau", [float("nan"), float("-inf")])
def test_non_finite_tau(device, tau):
    assert_both_raise("tau", torch.rand(3, 5, device=device), mode="threshold", tau=tau)


def test_unknown_mode(device):
    assert_both_raise("mode", torch.rand(3, 5, device=device), mode="median")


def test_backward_of_threshold(device):
    occ = torch.rand(3, 5, device=device)
    assert_backward_raises("mode", torch.rand(3, device=device), occ, mode="threshold")


@pytest.mark.parametrize("mode, shape", [("expected", (3, 5)), ("expected", (4,)),
                                         ("free_space", (3,)), ("free_space", (3, 6))])
def test_bad_grad_shape(device, mode, shape):
    occ = torch.rand(3, 5, device=device)
    assert_backward_raises("grad", torch.rand(shape, device=device), occ, mode=mode)


def test_bad_grad_dtype(device):
    occ = torch.rand(3, 5, device=device)
    assert_backward_raises("grad", torch.rand(3, dtype=torch.float64, device=device), occ)


@cuda_only
def test_grad_on_another_device():
    occ = torch.rand(3, 5, device="cuda")
    assert_backward_raises("grad", torch.rand(3), occ)


# The step is validated in occ's dtype: float32 cannot hold a step of 1e39, and depths step * i
# past the float32 range would be inf and make the expected depth NaN (inf * 0).
F32_MAX = torch.finfo(torch.float32).max


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("step, samples", [(1e39, 5), (F32_MAX, 3), (1e38, 5), (1e-40, 5),
                                           (1e-50, 5)])
def test_step_outside_float32_range_names_step(device, mode, step, samples):
    occ = torch.rand(3, samples, device=device)
    assert_both_raise("step", occ, step=step, mode=mode)
    with FakeTensorMode() as fake:
        with pytest.raises(ValueError, match="'step'"):
            uno_ext.render_depth(fake.from_tensor(occ), step, mode)


@pytest.mark.parametrize("mode", GRAD_MODES)
def test_backward_step_outside_float32_range_names_step(device, mode):
    occ = torch.rand(3, 5, device=device)
    grad = torch.rand(3, device=device) if mode == "expected" else torch.rand(3, 5, device=device)
    assert_backward_raises("step", grad, occ, step=1e38, mode=mode)


def test_largest_float32_steps_give_finite_depths(device):
    # (S - 1) * step just inside the float32 range: every depth finite, computed by hand.
    step = 1e38
    occ = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.5, 0.0]], device=device)
    d = np.float32(step) * np.arange(4, dtype=np.float32)
    threshold = torch.ops.uno.render_depth(occ, step, "threshold", 0.4).cpu()
    assert threshold.tolist() == [float(d[3]), float(d[1])]
    expected = uno_ext.render_depth(occ, step, "expected").cpu()
    assert torch.isfinite(expected).all()
    want = [0.0, float(np.float32(d[1] * np.float32(0.5)) + np.float32(d[2] * np.float32(0.25)))]
    torch.testing.assert_close(expected, torch.tensor(want), rtol=1e-6, atol=0)
    big = uno_ext.render_depth(occ.double(), 1e300, "expected").cpu()
    torch.testing.assert_close(big, torch.tensor([0.0, 1e300 * 0.5 + 2e300 * 0.25],
                                                 dtype=torch.float64), rtol=1e-12, atol=0)
    # dE/do_i = T_i (d_i - A_i), A_i the expected depth behind sample i, by hand: row 0 (empty)
    # T = 1, A = 0, so d_i; row 1: T = (1, 1, 0.5, 0.25), A = (1e38, 1e38, 0, 0). The CUDA kernel
    # pads a row to whole chunks, where i * step overflows: the padding must not reach the sums.
    grad_occ = torch.ops.uno.render_depth_backward(torch.ones(2, device=device), occ, step, "expected").cpu()
    want_grad = torch.tensor([[0.0, 1e38, 2e38, 3e38], [-1e38, 0.0, 1e38, 0.25 * 3e38]])
    torch.testing.assert_close(grad_occ, want_grad, rtol=1e-6, atol=0)


@pytest.mark.parametrize("name, value", [("step", "0.1"), ("step", None), ("step", [0.1]),
                                         ("tau", "0.5"), ("tau", None)])
def test_scalar_of_the_wrong_type_names_it(device, name, value):
    occ = torch.rand(3, 5, device=device)
    args = {"step": STEP, "tau": 0.5, name: value}
    assert_both_raise(name, occ, step=args["step"], mode="threshold", tau=args["tau"])


# ---- threads and 64-bit indexing ----


@pytest.mark.parametrize("mode", MODES)
def test_one_and_two_threads_agree(mode, gen):
    occ = render_inputs(700, 300, torch.float32, "cpu", gen)
    grad_out = None
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            x = occ.clone().requires_grad_()
            out = uno_ext.render_depth(x, STEP, mode)
            if mode in GRAD_MODES:
                grad_out = upstream_grad(out, gen) if grad_out is None else grad_out
                out.backward(grad_out)
            results.append((out.detach(), x.grad))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(results[0][0], results[1][0])
    if mode in GRAD_MODES:
        assert torch.equal(results[0][1], results[1][1])


def test_more_than_2_31_elements(device, gen):
    """A float32 occ of [2**21 + 8, 1024] (8.6 GB of address space). Only the last rows, which
    start past element 2**31, are written and checked: rows are independent, and on the CPU the
    untouched pages are never backed by memory."""
    rays, samples, checked = 2**21 + 8, 1024, 16
    occ = torch.empty(rays, samples, device=device)
    assert occ.numel() > 2**31
    tail = render_inputs(checked, samples, torch.float32, device, gen)
    occ[-checked:] = tail
    for mode in ("threshold", "expected"):
        out = uno_ext.render_depth(occ, STEP, mode)
        torch.testing.assert_close(out[-checked:], reference.render_depth(tail, STEP, mode),
                                   **tolerances(torch.float32))
    if occ.is_cuda:  # the GPU has the memory for an [R, S] gradient too
        grad_out = torch.randn(rays, generator=gen).to(device)
        grad_occ = torch.ops.uno.render_depth_backward(grad_out, occ, STEP, "expected")
        _, ref_grad = grads(reference.render_depth, tail, "expected", grad_out[-checked:])
        torch.testing.assert_close(grad_occ[-checked:], ref_grad, **tolerances(torch.float32))
