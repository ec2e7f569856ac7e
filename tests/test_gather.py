"""Tests of uno::deformable_gather: the kernels against the pure-PyTorch reference, F.grid_sample and
hand-computed values, gradients, registration, bad input, threads and 64-bit indexing."""

import pytest
import torch
import torch.nn.functional as F

import uno_ext
from conftest import assert_same_result, assert_strides_do_not_matter, cuda_only, strided_views
from uno_ext import reference

# (B, H, W, C, Q, K): a single pixel, small odd sizes, C not a multiple of any vector width,
# multi-scale attention heads (C = 16, K = 4), and the decoder's C = 128.
SIZES = [
    (1, 1, 1, 1, 4, 1),
    (2, 5, 7, 8, 11, 3),
    (3, 12, 9, 33, 40, 4),
    (8, 10, 12, 16, 50, 4),
    (1, 32, 40, 128, 64, 1),
]
TOLERANCE = {
    torch.float32: dict(atol=1e-5, rtol=1e-5),
    torch.float64: dict(atol=1e-12, rtol=1e-12),
    torch.bfloat16: dict(atol=2e-2, rtol=1e-2),
    torch.float16: dict(atol=2e-3, rtol=2e-3),
}


def make_inputs(B=2, H=5, W=7, C=8, Q=11, K=3, dtype=torch.float32, loc_dtype=torch.float32,
                weighted=True, margin=1.0, device="cpu", gen=None):
    """Random (value [B, H, W, C], loc [B, Q, K, 2], weight [B, Q, K] or None).

    value ~ N(0, 1) in ``dtype``; loc uniform over the map widened by ``margin`` pixels on every
    side (so some samples are partly or fully off the map), in ``loc_dtype``; weight uniform in
    [-0.5, 1.5). Drawn on the CPU from ``gen`` and moved to ``device``, so every device sees the
    same numbers.
    """
    value = torch.randn(B, H, W, C, generator=gen, dtype=torch.float64).to(dtype)
    extent = torch.tensor([W + 2 * margin, H + 2 * margin], dtype=torch.float64)
    loc = (torch.rand(B, Q, K, 2, generator=gen, dtype=torch.float64) * extent - margin).to(loc_dtype)
    weight = None
    if weighted:
        weight = (torch.rand(B, Q, K, generator=gen, dtype=torch.float64) * 2 - 0.5).to(loc_dtype)
    move = lambda t: None if t is None else t.to(device)  # noqa: E731
    return move(value), move(loc), move(weight)


def grid_sample_gather(value, loc, weight=None):
    """The same op through F.grid_sample (the straightforward PyTorch version)."""
    B, H, W, C = value.shape
    # torch's CPU grid_sample corrupted memory on bfloat16 maps and crashed on channels-last views
    # (torch 2.13): on the CPU it samples a contiguous float32 copy instead.
    dtype = torch.float32 if value.device.type == "cpu" and value.element_size() < 4 else value.dtype
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=loc.dtype, device=loc.device)
    grid = (loc * scale - 1).to(dtype)
    samples = F.grid_sample(value.permute(0, 3, 1, 2).to(dtype).contiguous(), grid, mode="bilinear",
                            padding_mode="zeros", align_corners=False)  # [B, C, Q, K]
    if weight is not None:
        samples = samples * weight[:, None].to(samples.dtype)
    return samples.sum(3).transpose(1, 2).to(value.dtype)


def output_and_grads(fn, value, loc, weight, grad_out):
    """[out, grad_value, grad_loc(, grad_weight)] of fn for the upstream gradient grad_out."""
    leaves = [t.detach().clone().requires_grad_() for t in (value, loc, weight) if t is not None]
    out = fn(leaves[0], leaves[1], leaves[2] if weight is not None else None)
    out.backward(grad_out)
    return [out.detach()] + [t.grad for t in leaves]


def assert_all_close(actual, expected, dtype):
    for a, e in zip(actual, expected, strict=True):
        torch.testing.assert_close(a.double(), e.double(), **TOLERANCE[dtype])


def random_grad(value, loc, gen):
    B, C, Q = value.shape[0], value.shape[3], loc.shape[1]
    return torch.randn(B, Q, C, generator=gen, dtype=torch.float64).to(value.dtype).to(value.device)


def on_cpu(tensors):
    return [None if t is None else t.cpu() for t in tensors]


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("weighted", [True, False])
def test_forward_and_gradients_match_reference(device, gen, size, dtype, weighted):
    value, loc, weight = make_inputs(*size, dtype=dtype, loc_dtype=dtype, weighted=weighted,
                                     device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
    expected = output_and_grads(reference.deformable_gather, value, loc, weight, grad_out)
    assert_all_close(ours, expected, dtype)
    if device == "cuda":
        cpu = output_and_grads(uno_ext.deformable_gather, *on_cpu([value, loc, weight, grad_out]))
        assert_all_close(on_cpu(ours), cpu, dtype)


@pytest.mark.parametrize("dtype,loc_dtype", [(torch.float32, torch.float64),
                                             (torch.float64, torch.float32)])
def test_mixed_value_and_loc_dtypes(device, gen, dtype, loc_dtype):
    value, loc, weight = make_inputs(dtype=dtype, loc_dtype=loc_dtype, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
    expected = output_and_grads(reference.deformable_gather, value, loc, weight, grad_out)
    assert [t.dtype for t in ours] == [dtype, dtype, loc_dtype, loc_dtype]
    assert_all_close(ours, expected, torch.float32)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("size", [(2, 5, 7, 8, 11, 3), (1, 16, 20, 130, 40, 1),
                                  (2, 16, 20, 128, 600, 2)])
def test_reduced_precision_value_matches_float64_reference(device, gen, dtype, size):
    value, loc, weight = make_inputs(*size, dtype=dtype, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
    assert [t.dtype for t in ours] == [dtype, dtype, torch.float32, torch.float32]
    exact = [t.double() for t in (value, loc, weight, grad_out)]
    expected = output_and_grads(reference.deformable_gather, *exact)
    assert_all_close(ours[:2], expected[:2], dtype)  # rounded to the value dtype once
    assert_all_close(ours[2:], expected[2:], torch.float32)  # accumulated in float32
    if device == "cuda":
        cpu = output_and_grads(uno_ext.deformable_gather, *on_cpu([value, loc, weight, grad_out]))
        assert_all_close(on_cpu(ours), cpu, dtype)


@pytest.mark.parametrize("size", [(2, 6, 9, 5, 30), (1, 8, 4, 3, 16)])
def test_one_sample_without_weight_equals_grid_sample(device, gen, size):
    B, H, W, C, Q = size
    value, loc, _ = make_inputs(B, H, W, C, Q, 1, dtype=torch.float64, loc_dtype=torch.float64,
                                weighted=False, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, None, grad_out)
    expected = output_and_grads(grid_sample_gather, value, loc, None, grad_out)
    assert_all_close(ours, expected, torch.float64)


def test_pixel_centres_and_borders_give_hand_computed_values(device, gen):
    H, W, C = 3, 4, 5
    value, _, _ = make_inputs(1, H, W, C, 1, 1, device=device, gen=gen)
    v = value[0]
    cases = [  # (x, y) -> expected sample
        ((2.5, 1.5), v[1, 2]),                        # a pixel centre
        ((0.5, 0.5), v[0, 0]),                        # the first pixel's centre
        ((W - 0.5, H - 0.5), v[H - 1, W - 1]),        # the last pixel's centre
        ((2.0, 1.5), (v[1, 1] + v[1, 2]) / 2),        # border between two columns
        ((1.5, 2.0), (v[1, 1] + v[2, 1]) / 2),        # border between two rows
        ((2.0, 1.0), v[0:2, 1:3].mean((0, 1))),       # a corner shared by four pixels
        ((0.0, 1.5), v[1, 0] / 2),                    # the map's left edge
        ((W, 1.5), v[1, W - 1] / 2),                  # the map's right edge
        ((0.0, 0.0), v[0, 0] / 4),                    # the map's top-left corner
        ((-0.25, 0.5), v[0, 0] / 4),                  # partly outside: a quarter of pixel 0
        ((1.5, H + 0.25), v[H - 1, 1] / 4),           # partly outside below the last row
    ]
    loc = torch.tensor([[[c[0]] for c in cases]], dtype=torch.float32, device=device)
    out = uno_ext.deformable_gather(value, loc)
    torch.testing.assert_close(out[0], torch.stack([c[1] for c in cases]), atol=1e-6, rtol=1e-6)


def test_gradients_at_pixel_centres_match_grid_sample(device, gen):
    # A power-of-two map keeps grid_sample's normalisation exact, so both land on the same cell.
    H, W = 4, 8
    value, _, _ = make_inputs(2, H, W, 3, 1, 1, dtype=torch.float64, device=device, gen=gen)
    ys, xs = torch.meshgrid(torch.arange(H + 2.0) - 0.5, torch.arange(W + 2.0) - 0.5, indexing="ij")
    loc = torch.stack([xs, ys], -1).reshape(1, -1, 1, 2).expand(2, -1, -1, -1)
    loc = loc.to(device=device, dtype=torch.float64).contiguous()
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, None, grad_out)
    expected = output_and_grads(grid_sample_gather, value, loc, None, grad_out)
    assert_all_close(ours, expected, torch.float64)


def test_samples_fully_outside_the_map_give_zeros_and_zero_gradients(device, gen):
    H, W = 4, 5
    value, _, weight = make_inputs(2, H, W, 6, 6, 1, device=device, gen=gen)
    outside = [(-0.75, 1.0), (-3.0, -3.0), (W + 0.5, 2.0), (W + 10.0, 1.0), (2.0, -0.6),
               (2.0, H + 0.5)]
    loc = torch.tensor(outside, device=device).reshape(1, 6, 1, 2).expand(2, -1, -1, -1).contiguous()
    grad_out = random_grad(value, loc, gen)
    out, grad_value, grad_loc, grad_weight = output_and_grads(
        uno_ext.deformable_gather, value, loc, weight, grad_out)
    for t in (out, grad_value, grad_loc, grad_weight):
        assert torch.count_nonzero(t) == 0


def test_non_finite_locations_contribute_zero_and_get_zero_gradient(device, gen):
    value, loc, weight = make_inputs(2, 5, 6, 7, 12, 3, margin=0.0, device=device, gen=gen)
    bad = torch.zeros(loc.shape[:3], dtype=torch.bool)
    bad[0, 0, 0] = bad[0, 3, 1] = bad[1, 5, 2] = bad[1, 7, 0] = True
    loc = loc.clone()
    loc[0, 0, 0, 0] = float("nan")
    loc[0, 3, 1, 1] = float("inf")
    loc[1, 5, 2, 0] = -float("inf")
    loc[1, 7, 0] = float("nan")
    bad = bad.to(device)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
    assert all(torch.isfinite(t).all() for t in ours)
    expected = output_and_grads(reference.deformable_gather, value, loc, weight, grad_out)
    assert_all_close(ours, expected, torch.float32)
    # The same output as without those samples at all.
    finite_loc = torch.where(bad[..., None], torch.full_like(loc, 2.0), loc)
    without = reference.deformable_gather(value, finite_loc, torch.where(bad, 0.0, weight))
    torch.testing.assert_close(ours[0], without, **TOLERANCE[torch.float32])
    grad_loc, grad_weight = ours[2], ours[3]
    assert torch.count_nonzero(grad_loc[bad]) == 0 and torch.count_nonzero(grad_weight[bad]) == 0


@pytest.mark.parametrize("B,Q,K", [(0, 5, 2), (2, 0, 2), (2, 5, 0)])
def test_empty_batch_queries_or_samples(device, gen, B, Q, K):
    value, loc, weight = make_inputs(B, 4, 5, 3, Q, K, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    out, grad_value, grad_loc, grad_weight = output_and_grads(
        uno_ext.deformable_gather, value, loc, weight, grad_out)
    assert out.shape == (B, Q, 3) and grad_loc.shape == loc.shape
    assert grad_value.shape == value.shape and grad_weight.shape == weight.shape
    for t in (out, grad_value):
        assert torch.count_nonzero(t) == 0


@pytest.mark.parametrize("weighted", [True, False])
def test_gradcheck_float64(device, gen, weighted):
    value, loc, weight = make_inputs(2, 4, 5, 3, 6, 2, dtype=torch.float64,
                                     loc_dtype=torch.float64, weighted=weighted, device=device,
                                     gen=gen)
    inputs = [t.requires_grad_() for t in (value, loc, weight) if t is not None]
    fn = uno_ext.deformable_gather if weighted else (lambda v, l: uno_ext.deformable_gather(v, l))
    assert torch.autograd.gradcheck(fn, inputs)


@pytest.mark.parametrize("layout", ["contiguous", "transposed", "sliced"])
@pytest.mark.parametrize("weighted", [True, False])
def test_opcheck(device, gen, weighted, layout):
    value, loc, weight = (t if t is None or layout == "contiguous" else strided_views(t)[layout]
                          for t in make_inputs(2, 4, 5, 8, 6, 3, weighted=weighted, device=device,
                                               gen=gen))
    for t in (value, loc, weight):
        if t is not None:
            t.requires_grad_()
    torch.library.opcheck(torch.ops.uno.deformable_gather.default, (value, loc, weight))
    grad_out = random_grad(value, loc, gen)
    detached = [None if t is None else t.detach() for t in (value, loc, weight)]
    for mask in ([True, True, True], [False, True, False], [True, False, False]):
        torch.library.opcheck(torch.ops.uno.deformable_gather_backward.default,
                              (grad_out, *detached, mask))


@pytest.mark.parametrize("mask", [[True, False, False], [False, True, False], [False, False, True],
                                  [False, True, True], [True, True, False]])
@pytest.mark.parametrize("C", [12, 128])  # on CUDA: the input order, the cell order
def test_backward_computes_each_wanted_gradient_alone(device, gen, mask, C):
    value, loc, weight = make_inputs(2, 6, 7, C, 400, 3, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    backward = torch.ops.uno.deformable_gather_backward
    full = backward(grad_out, value, loc, weight, [True, True, True])
    part = backward(grad_out, value, loc, weight, mask)
    for wanted, one, all_three in zip(mask, part, full):
        if wanted:
            torch.testing.assert_close(one, all_three, rtol=1e-6, atol=1e-6)


# Thousands of samples per cell of a tiny map (float64). On CUDA, C = 16 (128-byte rows) takes the
# input-order path with atomics, the others the cell order (runs spanning many chunks): 33
# unaligned rows, 128 one vector per lane, 256 several vectors per lane.
@pytest.mark.parametrize("C", [16, 33, 128, 256])
def test_crowded_cells_match_reference(device, gen, C):
    value, loc, weight = make_inputs(2, 2, 3, C, 3000, 2, dtype=torch.float64,
                                     loc_dtype=torch.float64, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
    expected = output_and_grads(reference.deformable_gather, value, loc, weight, grad_out)
    for a, e in zip(ours, expected, strict=True):
        torch.testing.assert_close(a, e, atol=1e-10, rtol=1e-10)


@cuda_only
def test_cuda_backward_of_wide_rows_is_deterministic(gen):
    # 512-byte rows take the cell order, whose sums run in a fixed order (no atomics).
    value, loc, weight = make_inputs(1, 8, 10, 128, 20000, 2, device="cuda", gen=gen)
    grad_out = random_grad(value, loc, gen)
    one, two = (output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out)
                for _ in range(2))
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


def test_compiled_function_matches_eager(gen):
    value, loc, weight = make_inputs(gen=gen)
    grad_out = random_grad(value, loc, gen)

    def decode(value, loc, weight):
        return torch.tanh(uno_ext.deformable_gather(value, loc, weight)) * 2

    compiled = torch.compile(decode, fullgraph=True)
    ours = output_and_grads(compiled, value, loc, weight, grad_out)
    eager = output_and_grads(decode, value, loc, weight, grad_out)
    assert_all_close(ours, eager, torch.float32)


def test_one_and_two_threads_agree_exactly(gen):
    value, loc, weight = make_inputs(2, 20, 30, 16, 3000, 2, gen=gen)
    grad_out = random_grad(value, loc, gen)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad_out))
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_more_than_2_31_elements(device, gen):
    # A bfloat16 map of 2.18e9 elements (4.4 GB, left untouched except its far corner) and a few
    # samples near that corner; checked against the reference on the corner alone.
    H = W = 4096
    C, Q, corner = 130, 16, 4
    value = torch.empty(1, H, W, C, dtype=torch.bfloat16, device=device)
    assert value.numel() > 2**31
    patch = torch.randn(1, corner, corner, C, generator=gen).to(torch.bfloat16)
    value[:, H - corner:, W - corner:] = patch.to(device)
    offset = torch.tensor([W - corner, H - corner], dtype=torch.float32)
    # x, y in [1, corner + 0.5) of the patch: every corner read lies in it or past the map's edge.
    near_corner = torch.rand(1, Q, 1, 2, generator=gen) * (corner - 0.5) + 1.0 + offset
    local = near_corner - offset  # exact, so both see the same float32 locations
    grad_out = torch.randn(1, Q, C, generator=gen).to(torch.bfloat16)
    loc = near_corner.to(device).requires_grad_()
    out = uno_ext.deformable_gather(value, loc)
    out.backward(grad_out.to(device))
    expected = output_and_grads(lambda v, l, w: reference.deformable_gather(v, l),
                                patch, local, None, grad_out)
    torch.testing.assert_close(out.cpu().double(), expected[0].double(), **TOLERANCE[torch.bfloat16])
    torch.testing.assert_close(loc.grad.cpu(), expected[2], atol=1e-3, rtol=1e-3)


# Bad input: each case raises from the op and from the wrapper, naming the argument.
CALLS = [torch.ops.uno.deformable_gather, uno_ext.deformable_gather]
ERRORS = (RuntimeError, ValueError, TypeError)


def assert_each_raises(name, value, loc, weight):
    for call in CALLS:
        with pytest.raises(ERRORS, match=f"'{name}'"):
            call(value, loc, weight)


def test_rejects_integer_value(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("value", value.to(torch.int32), loc, weight)


def test_rejects_half_loc(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, loc.half(), weight.half())


def test_rejects_weight_dtype_unlike_loc(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("weight", value, loc, weight.double())


def test_rejects_value_of_wrong_rank(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("value", value[0], loc, weight)


def test_rejects_loc_without_two_coordinates(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, torch.cat([loc, loc[..., :1]], -1), weight)


def test_rejects_loc_batch_unlike_value(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, loc[:1].contiguous(), weight[:1].contiguous())


def test_rejects_weight_shape_unlike_loc(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("weight", value, loc, weight[:, :, :1].contiguous())


def test_rejects_empty_map(gen):
    value, loc, weight = make_inputs(H=0, gen=gen)
    assert_each_raises("value", value, loc, weight)


@cuda_only
def test_rejects_inputs_on_another_device(gen):
    value, loc, weight = make_inputs(device="cuda", gen=gen)
    assert_each_raises("loc", value, loc.cpu(), weight)
    assert_each_raises("weight", value, loc, weight.cpu())


def test_backward_rejects_bad_grad_out(gen):
    value, loc, weight = make_inputs(gen=gen)
    grad_out = random_grad(value, loc, gen)
    backward = torch.ops.uno.deformable_gather_backward
    for bad in (grad_out[:, :-1].contiguous(), grad_out.double()):
        with pytest.raises(RuntimeError, match="'grad_out'"):
            backward(bad, value, loc, weight, [True, True, True])


# Strided inputs: the kernels read a contiguous copy, so every layout gives the same bits, except
# where the CUDA backward of narrow rows (the input order) sums grad_value with atomics in no fixed
# order: there the same values to float32 rounding.
LAYOUTS = ["transposed", "sliced", "offset"]


def exact_order(device, C: int) -> bool:
    return device.type == "cpu" or C * 4 >= 256  # kCellOrderBytes of float32 rows: the cell order


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", ["value", "loc", "weight"])
@pytest.mark.parametrize("C", [8, 128])  # on CUDA: the input order, the cell order
def test_a_strided_input_gives_the_contiguous_result_and_gradients(device, gen, layout, name, C):
    value, loc, weight = make_inputs(C=C, device=device, gen=gen)
    inputs = dict(value=value, loc=loc, weight=weight)
    assert_strides_do_not_matter(uno_ext.deformable_gather, inputs, random_grad(value, loc, gen),
                                 name, layout, exact=exact_order(value.device, C))


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("weighted", [True, False])
@pytest.mark.parametrize("C", [8, 128])
def test_backward_of_strided_arguments_equals_the_contiguous_one(device, gen, layout, weighted, C):
    value, loc, weight = make_inputs(C=C, weighted=weighted, device=device, gen=gen)
    args = [random_grad(value, loc, gen), value, loc, weight]
    strided = [None if t is None else strided_views(t)[layout] for t in args]
    backward = torch.ops.uno.deformable_gather_backward
    expected = backward(*args, [True, True, True])
    for g, e in zip(backward(*strided, [True, True, True]), expected, strict=True):
        assert g.is_contiguous()
        assert_same_result(g, e, exact=exact_order(value.device, C))


# Devices: a tensor alone on another device (meta, which every machine has) is named by every
# kernel the dispatcher may pick; with a meta tensor among CPU ones it picks the fake kernel.
@pytest.mark.parametrize("name", ["value", "loc", "weight"])
def test_names_a_tensor_on_another_device(gen, name):
    args = dict(zip(("value", "loc", "weight"), make_inputs(gen=gen)))
    args[name] = args[name].to("meta")
    assert_each_raises(name, args["value"], args["loc"], args["weight"])


# (device of the call, device of the odd tensor out): meta among CPU tensors, and on a GPU
# machine a CPU or meta tensor among CUDA ones.
DEVICE_PAIRS = [("cpu", "meta")] + ([("cuda", "cpu"), ("cuda", "meta")]
                                    if torch.cuda.is_available() else [])


@pytest.mark.parametrize("base, other", DEVICE_PAIRS)
@pytest.mark.parametrize("name", ["grad_out", "value", "loc", "weight"])
def test_backward_names_a_tensor_on_another_device(gen, name, base, other):
    value, loc, weight = make_inputs(device=base, gen=gen)
    args = dict(grad_out=random_grad(value, loc, gen), value=value, loc=loc, weight=weight)
    args[name] = args[name].to(other)
    with pytest.raises((RuntimeError, ValueError), match=f"'{name}'"):
        torch.ops.uno.deformable_gather_backward(*args.values(), [True, True, True])


def test_no_channels_on_a_map_of_2_40_rows(gen):
    # Zero elements whatever H: no work, so no buffer may grow with the map's rows.
    H = 2**40
    value = torch.empty(2, H, 3, 0)
    loc = torch.rand(2, 5, 3, 2, generator=gen) * torch.tensor([3.0, float(H)])
    weight = torch.rand(2, 5, 3, generator=gen)
    out = uno_ext.deformable_gather(value, loc, weight)
    assert out.shape == (2, 5, 0)
    grads = torch.ops.uno.deformable_gather_backward(out, value, loc, weight, [True, True, True])
    assert grads[0].shape == value.shape
    assert torch.equal(grads[1], torch.zeros_like(loc))
    assert torch.equal(grads[2], torch.zeros_like(weight))
