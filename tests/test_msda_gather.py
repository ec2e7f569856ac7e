"""Tests of uno::msda_gather: the kernels against the per-level pure-PyTorch reference, against
F.grid_sample (an independent computation) and hand-computed values; gradients, registration, edge
cases, bad input, threads and determinism."""

import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import uno_ext
from conftest import assert_strides_do_not_matter, cuda_only, strided_views
from test_gather import assert_all_close  # the per-dtype tolerances of deformable_gather's tests
from uno_ext import reference

# (B, shapes, Q, heads, D, P): one-pixel levels, small odd sizes, D not a multiple of any vector
# width, levels wider than the CUDA backward's 8-cell segments, attention heads (D = 16, P = 4),
# several vectors per lane (D = 300).
SIZES = [
    (1, [(1, 1)], 3, 1, 1, 1),
    (2, [(5, 7), (3, 4), (1, 1)], 9, 3, 5, 2),
    (1, [(4, 19), (2, 17)], 30, 2, 8, 3),
    (2, [(8, 10), (4, 5), (2, 3)], 40, 4, 16, 4),
    (1, [(3, 4), (2, 2)], 6, 2, 33, 2),
    (1, [(2, 3)], 5, 1, 300, 2),
]


def make_inputs(B=2, shapes=((5, 7), (3, 4)), Q=9, heads=3, D=5, P=2, dtype=torch.float32,
                loc_dtype=torch.float32, margin=1.0, device="cpu", gen=None):
    """Random (value [B, N, heads, D], loc [B, Q, heads, L, P, 2], weight [B, Q, heads, L, P]).

    value ~ N(0, 1) in ``dtype``; loc uniform over each level widened by ``margin`` pixels on
    every side (some samples partly or fully off their level), in ``loc_dtype``; weight uniform
    in [-0.5, 1.5). Drawn on the CPU from ``gen`` and moved to ``device``.
    """
    shapes = [tuple(s) for s in shapes]
    N, L = sum(r * c for r, c in shapes), len(shapes)
    value = torch.randn(B, N, heads, D, generator=gen, dtype=torch.float64).to(dtype)
    extent = torch.tensor([[c + 2 * margin, r + 2 * margin] for r, c in shapes], dtype=torch.float64)
    loc = torch.rand(B, Q, heads, L, P, 2, generator=gen, dtype=torch.float64) * extent[:, None] - margin
    weight = torch.rand(B, Q, heads, L, P, generator=gen, dtype=torch.float64) * 2 - 0.5
    return value.to(device), loc.to(loc_dtype).to(device), weight.to(loc_dtype).to(device)


def attention_inputs(shapes, heads, D, P, scale=1.0, dtype=torch.float32, device="cpu", gen=None):
    """(value [1, N, heads, D], loc [1, Q, heads, L, P, 2], weight [1, Q, heads, L, P]) as the
    attention makes them: query q's reference point is the centre of token q % N (the tokens of
    every level in turn, Q = scale * N), each sample that point in its level's pixels plus an offset
    uniform in +-2 pixels; weights a softmax over the L * P samples; value ~ N(0, 1)."""
    N, L = sum(r * c for r, c in shapes), len(shapes)
    Q = max(1, int(N * scale))
    centres = []
    for rows, cols in shapes:
        ys, xs = torch.meshgrid((torch.arange(rows) + 0.5) / rows, (torch.arange(cols) + 0.5) / cols,
                                indexing="ij")
        centres.append(torch.stack([xs, ys], -1).reshape(-1, 2))
    ref = torch.cat(centres)[torch.arange(Q) % N]                                          # [Q, 2]
    pixels = torch.stack([ref * torch.tensor([cols, rows]) for rows, cols in shapes], 1)   # [Q, L, 2]
    loc = pixels[None, :, None, :, None] + torch.rand(1, Q, heads, L, P, 2, generator=gen) * 4 - 2
    logits = torch.randn(1, Q, heads, L * P, generator=gen)
    weight = torch.softmax(logits, -1).view(1, Q, heads, L, P)
    value = torch.randn(1, N, heads, D, generator=gen).to(dtype)
    return [t.to(device).contiguous() for t in (value, loc, weight)]


def grid_sample_msda(value, shapes, loc, weight):
    """The same op as plain PyTorch writes it (Deformable DETR's fallback): per level, heads in the
    batch, F.grid_sample at normalised locations, weighted and summed."""
    B, _, heads, D = value.shape
    Q, L, P = loc.shape[1], loc.shape[3], loc.shape[4]
    # Reduced-precision maps are sampled in float32 on every device: grid_sample takes its grid in the map's
    # dtype, and a bfloat16 grid in [-1, 1] moves a sample by up to 0.4 px on a 400-px level (and torch's CPU
    # grid_sample corrupted memory on bfloat16 maps, torch 2.13).
    dtype = torch.float32 if value.element_size() < 4 else value.dtype
    per_level = value.split([r * c for r, c in shapes], dim=1)
    samples = []
    for level, (rows, cols) in enumerate(shapes):
        maps = per_level[level].to(dtype).permute(0, 2, 3, 1).reshape(B * heads, D, rows, cols)
        scale = torch.tensor([2.0 / cols, 2.0 / rows], dtype=loc.dtype, device=loc.device)
        grid = (loc[:, :, :, level] * scale - 1).transpose(1, 2).reshape(B * heads, Q, P, 2)
        samples.append(F.grid_sample(maps, grid.to(dtype), mode="bilinear", padding_mode="zeros",
                                     align_corners=False))                  # [B * heads, D, Q, P]
    stacked = torch.stack(samples, dim=-2).flatten(-2)                        # [B * heads, D, Q, L * P]
    w = weight.transpose(1, 2).reshape(B * heads, 1, Q, L * P).to(dtype)
    out = (stacked * w).sum(-1).view(B, heads, D, Q)
    return out.permute(0, 3, 1, 2).to(value.dtype)


def output_and_grads(fn, value, shapes, loc, weight, grad_out):
    """[out, grad_value, grad_loc, grad_weight] of fn for the upstream gradient grad_out."""
    leaves = [t.detach().clone().requires_grad_() for t in (value, loc, weight)]
    out = fn(leaves[0], shapes, leaves[1], leaves[2])
    out.backward(grad_out)
    return [out.detach()] + [t.grad for t in leaves]


def random_grad(value, loc, gen):
    B, heads, D = value.shape[0], value.shape[2], value.shape[3]
    g = torch.randn(B, loc.shape[1], heads, D, generator=gen, dtype=torch.float64)
    return g.to(value.dtype).to(value.device)


def on_cpu(tensors):
    return [t.cpu() for t in tensors]


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_and_gradients_match_reference(device, gen, size, dtype):
    B, shapes, Q, heads, D, P = size
    value, loc, weight = make_inputs(B, shapes, Q, heads, D, P, dtype=dtype, loc_dtype=dtype,
                                     device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(reference.msda_gather, value, shapes, loc, weight, grad_out)
    assert [t.dtype for t in ours] == [dtype] * 4
    assert_all_close(ours, expected, dtype)
    if device == "cuda":
        value, loc, weight, grad_out = on_cpu([value, loc, weight, grad_out])
        cpu = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
        assert_all_close(on_cpu(ours), cpu, dtype)


def test_attention_like_inputs_match_reference(device, gen):
    # Every token a query sampling near itself: dense and sparse levels (on CUDA, map-gradient
    # segments of 8, 2 and 1 cells).
    shapes = [(24, 30), (12, 15), (6, 8)]
    value, loc, weight = attention_inputs(shapes, 8, 16, 4, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(reference.msda_gather, value, shapes, loc, weight, grad_out)
    assert_all_close(ours, expected, torch.float32)
    if device == "cuda":
        value, loc, weight, grad_out = on_cpu([value, loc, weight, grad_out])
        cpu = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
        assert_all_close(on_cpu(ours), cpu, torch.float32)


@pytest.mark.parametrize("size", SIZES[1:4])
def test_float64_matches_grid_sample(device, gen, size):
    # F.grid_sample shares no code with the op or its reference.
    B, shapes, Q, heads, D, P = size
    value, loc, weight = make_inputs(B, shapes, Q, heads, D, P, dtype=torch.float64,
                                     loc_dtype=torch.float64, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(grid_sample_msda, value, shapes, loc, weight, grad_out)
    assert_all_close(ours, expected, torch.float64)


@pytest.mark.parametrize("dtype,loc_dtype", [(torch.float32, torch.float64),
                                             (torch.float64, torch.float32)])
def test_mixed_value_and_loc_dtypes(device, gen, dtype, loc_dtype):
    value, loc, weight = make_inputs(dtype=dtype, loc_dtype=loc_dtype, device=device, gen=gen)
    shapes = [(5, 7), (3, 4)]
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(reference.msda_gather, value, shapes, loc, weight, grad_out)
    assert [t.dtype for t in ours] == [dtype, dtype, loc_dtype, loc_dtype]
    assert_all_close(ours, expected, torch.float32)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("size", [SIZES[1], SIZES[3], (1, [(3, 4)], 20, 2, 130, 2)])
def test_reduced_precision_value_matches_float64_reference(device, gen, dtype, size):
    B, shapes, Q, heads, D, P = size
    value, loc, weight = make_inputs(B, shapes, Q, heads, D, P, dtype=dtype, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    assert [t.dtype for t in ours] == [dtype, dtype, torch.float32, torch.float32]
    exact = [t.double() for t in (value, loc, weight, grad_out)]
    expected = output_and_grads(reference.msda_gather, exact[0], shapes, *exact[1:])
    assert_all_close(ours[:2], expected[:2], dtype)  # accumulated in float32, rounded once
    assert_all_close(ours[2:], expected[2:], torch.float32)
    if device == "cuda":
        value, loc, weight, grad_out = on_cpu([value, loc, weight, grad_out])
        cpu = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
        assert_all_close(on_cpu(ours), cpu, dtype)


def test_hand_computed_samples_on_each_level_and_head(device, gen):
    shapes = [(3, 4), (2, 2)]
    value, _, _ = make_inputs(1, shapes, 1, 2, 3, 1, dtype=torch.float64, device=device, gen=gen)
    level0 = value[0, :12].view(3, 4, 2, 3)  # [rows, cols, heads, D]
    level1 = value[0, 12:].view(2, 2, 2, 3)
    # (head, level, x, y, expected)
    cases = [
        (0, 0, 2.5, 1.5, level0[1, 2, 0]),                               # a pixel centre
        (1, 0, 2.0, 1.5, (level0[1, 1, 1] + level0[1, 2, 1]) / 2),       # between two columns
        (0, 1, 1.0, 1.0, level1[:, :, 0].mean((0, 1))),                  # a corner of four pixels
        (1, 1, 2.0, 0.5, level1[0, 1, 1] / 2),                           # the level's right edge
        (0, 0, -0.25, 0.5, level0[0, 0, 0] / 4),                          # partly outside
        (1, 1, 0.0, 0.0, level1[0, 0, 1] / 4),                           # the top-left corner
    ]
    loc = torch.full((1, len(cases), 2, 2, 1, 2), float("nan"), dtype=torch.float64, device=device)
    weight = torch.zeros(1, len(cases), 2, 2, 1, dtype=torch.float64, device=device)
    for q, (head, level, x, y, _) in enumerate(cases):
        loc[0, q, head, level, 0] = torch.tensor([x, y])
        weight[0, q, head, level, 0] = 2.0
    out = uno_ext.msda_gather(value, shapes, loc, weight)
    for q, (head, _, _, _, expected) in enumerate(cases):
        torch.testing.assert_close(out[0, q, head], 2.0 * expected)
        torch.testing.assert_close(out[0, q, 1 - head], torch.zeros_like(expected))


def test_gradients_at_pixel_centres_and_edges_match_grid_sample(device, gen):
    # Power-of-two levels keep grid_sample's normalisation exact: both land on the same cell,
    # including samples exactly on pixel centres, borders and the levels' edges.
    shapes = [(4, 8), (2, 4)]
    ys, xs = torch.meshgrid(torch.arange(0.0, 11.0) / 2, torch.arange(0.0, 19.0) / 2, indexing="ij")
    grid = torch.stack([xs, ys], -1).reshape(-1, 2) - 0.5      # x in [-0.5, 8.5], y in [-0.5, 4.5]
    Q = grid.shape[0]
    value, _, weight = make_inputs(1, shapes, Q, 2, 3, 1, dtype=torch.float64,
                                   loc_dtype=torch.float64, device=device, gen=gen)
    loc = torch.stack([grid, grid / 2], dim=1)[None, :, None, :, None].expand(1, Q, 2, 2, 1, 2)
    loc = loc.to(device=device, dtype=torch.float64).contiguous()
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(grid_sample_msda, value, shapes, loc, weight, grad_out)
    assert_all_close(ours, expected, torch.float64)


def test_samples_fully_outside_their_level_give_zeros_and_zero_gradients(device, gen):
    shapes = [(4, 5), (2, 3)]
    outside = torch.tensor([(-0.75, 1.0), (-3.0, -3.0), (5.5, 2.0), (15.0, 1.0), (2.0, -0.6),
                            (2.0, 4.5)], dtype=torch.float64)
    value, _, weight = make_inputs(2, shapes, 6, 2, 4, 1, dtype=torch.float64,
                                   loc_dtype=torch.float64, device=device, gen=gen)
    # Level 1 is 3 columns x 2 rows.
    level1 = torch.tensor([(-0.75, 1.0), (-3.0, -3.0), (3.5, 1.0), (15.0, 1.0), (1.0, -0.6),
                           (1.0, 2.5)], dtype=torch.float64)
    loc = torch.stack([outside, level1], 1)[None, :, None, :, None].expand(2, 6, 2, 2, 1, 2)
    loc = loc.to(device).contiguous()
    grad_out = random_grad(value, loc, gen)
    for t in output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out):
        assert torch.count_nonzero(t) == 0


def test_non_finite_locations_contribute_zero_and_get_zero_gradient(device, gen):
    shapes = [(5, 6), (2, 3)]
    value, loc, weight = make_inputs(2, shapes, 8, 2, 7, 3, margin=0.0, device=device, gen=gen)
    bad = torch.zeros(loc.shape[:5], dtype=torch.bool)
    bad[0, 0, 0, 0, 0] = bad[0, 3, 1, 1, 1] = bad[1, 5, 0, 1, 2] = bad[1, 7, 1, 0, 0] = True
    loc = loc.clone()
    loc[0, 0, 0, 0, 0, 0] = float("nan")
    loc[0, 3, 1, 1, 1, 1] = float("inf")
    loc[1, 5, 0, 1, 2, 0] = -float("inf")
    loc[1, 7, 1, 0, 0] = float("nan")
    bad = bad.to(device)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    assert all(torch.isfinite(t).all() for t in ours)
    # The same as without those samples at all.
    finite_loc = torch.where(bad[..., None], torch.full_like(loc, 2.0), loc)
    without = output_and_grads(reference.msda_gather, value, shapes, finite_loc,
                               torch.where(bad, 0.0, weight), grad_out)
    assert_all_close(ours[:2], without[:2], torch.float32)
    grad_loc, grad_weight = ours[2], ours[3]
    assert torch.count_nonzero(grad_loc[bad]) == 0 and torch.count_nonzero(grad_weight[bad]) == 0
    assert_all_close([grad_loc[~bad], grad_weight[~bad]], [without[2][~bad], without[3][~bad]],
                     torch.float32)


@pytest.mark.parametrize("B,Q,P", [(0, 5, 2), (2, 0, 2), (2, 5, 0)])
def test_empty_batch_queries_or_points(device, gen, B, Q, P):
    shapes = [(4, 5), (1, 1)]
    value, loc, weight = make_inputs(B, shapes, Q, 2, 3, P, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    out, grad_value, grad_loc, grad_weight = output_and_grads(
        uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    assert out.shape == (B, Q, 2, 3) and grad_value.shape == value.shape
    assert grad_loc.shape == loc.shape and grad_weight.shape == weight.shape
    assert torch.count_nonzero(out) == 0 and torch.count_nonzero(grad_value) == 0


def test_heads_without_channels_give_zero_gradients(device, gen):
    shapes = [(4, 5), (1, 1)]
    value, loc, weight = make_inputs(2, shapes, 6, 2, 0, 3, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    out, grad_value, grad_loc, grad_weight = output_and_grads(
        uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    assert out.shape == (2, 6, 2, 0) and grad_value.shape == value.shape
    assert torch.count_nonzero(grad_loc) == 0 and torch.count_nonzero(grad_weight) == 0


def test_shapes_as_a_tensor_or_pairs(device, gen):
    value, loc, weight = make_inputs(device=device, gen=gen)
    pairs = [(5, 7), (3, 4)]
    as_tensor = uno_ext.msda_gather(value, torch.tensor(pairs), loc, weight)
    assert torch.equal(as_tensor, uno_ext.msda_gather(value, pairs, loc, weight))


def test_gradcheck_float64(device, gen):
    value, loc, weight = make_inputs(2, [(3, 4), (2, 2), (1, 1)], 5, 2, 3, 2, dtype=torch.float64,
                                     loc_dtype=torch.float64, device=device, gen=gen)
    shapes = [(3, 4), (2, 2), (1, 1)]
    inputs = [t.requires_grad_() for t in (value, loc, weight)]
    assert torch.autograd.gradcheck(lambda v, l, w: uno_ext.msda_gather(v, shapes, l, w), inputs)


@pytest.mark.parametrize("layout", ["contiguous", "transposed", "sliced"])
def test_opcheck(device, gen, layout):
    shapes = [(5, 7), (3, 4)]
    value, loc, weight = (t if layout == "contiguous" else strided_views(t)[layout]
                          for t in make_inputs(device=device, gen=gen))
    flat = [5, 7, 3, 4]
    args = [t.requires_grad_() for t in (value, loc, weight)]
    torch.library.opcheck(torch.ops.uno.msda_gather.default, (args[0], flat, args[1], args[2]))
    grad_out = random_grad(value, loc, gen)
    detached = [t.detach() for t in (value, loc, weight)]
    for mask in ([True, True, True], [False, True, False], [True, False, False]):
        torch.library.opcheck(torch.ops.uno.msda_gather_backward.default,
                              (grad_out, detached[0], flat, detached[1], detached[2], mask))
    assert shapes == [tuple(flat[:2]), tuple(flat[2:])]


@pytest.mark.parametrize("mask", [[True, False, False], [False, True, False], [False, False, True],
                                  [False, True, True], [True, True, False]])
def test_backward_computes_each_wanted_gradient_alone(device, gen, mask):
    shapes = [(6, 11), (3, 5)]
    value, loc, weight = make_inputs(2, shapes, 50, 2, 16, 3, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    backward = torch.ops.uno.msda_gather_backward
    flat = [6, 11, 3, 5]
    full = backward(grad_out, value, flat, loc, weight, [True, True, True])
    part = backward(grad_out, value, flat, loc, weight, mask)
    for wanted, one, all_three in zip(mask, part, full):
        if wanted:
            assert torch.equal(one, all_three)
        else:
            assert one.numel() == 0


@pytest.mark.parametrize("D", [16, 33])
def test_crowded_cells_match_reference(device, gen, D):
    # Thousands of samples per cell of tiny levels (long key ranges), float64.
    shapes = [(2, 3), (1, 2)]
    value, loc, weight = make_inputs(2, shapes, 800, 2, D, 2, dtype=torch.float64,
                                     loc_dtype=torch.float64, device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    ours = output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
    expected = output_and_grads(reference.msda_gather, value, shapes, loc, weight, grad_out)
    for a, e in zip(ours, expected, strict=True):
        torch.testing.assert_close(a, e, atol=1e-10, rtol=1e-10)


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_backward_is_deterministic(gen, dtype):
    shapes = [(40, 50), (20, 25), (10, 13)]
    value, loc, weight = attention_inputs(shapes, 8, 16, 4, dtype=dtype, device="cuda", gen=gen)
    grad_out = random_grad(value, loc, gen)
    one, two = (output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out)
                for _ in range(2))
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


def test_one_and_two_threads_agree_exactly(gen):
    shapes = [(20, 30), (10, 15)]
    value, loc, weight = make_inputs(1, shapes, 400, 4, 16, 4, gen=gen)
    grad_out = random_grad(value, loc, gen)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            results.append(output_and_grads(uno_ext.msda_gather, value, shapes, loc, weight, grad_out))
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*results):
        assert torch.equal(one, two)


def test_compiled_function_matches_eager(gen):
    shapes = [(5, 7), (3, 4)]
    value, loc, weight = make_inputs(gen=gen)
    grad_out = random_grad(value, loc, gen)

    def attend(value, shapes, loc, weight):
        return torch.tanh(uno_ext.msda_gather(value, shapes, loc, weight)) * 2

    compiled = torch.compile(attend, fullgraph=True)
    ours = output_and_grads(compiled, value, shapes, loc, weight, grad_out)
    eager = output_and_grads(attend, value, shapes, loc, weight, grad_out)
    assert_all_close(ours, eager, torch.float32)


# Bad input: each case raises from the op and from the wrapper, naming the argument.
ERRORS = (RuntimeError, ValueError, TypeError)
SHAPES = [(5, 7), (3, 4)]


def assert_each_raises(name, value, shapes, loc, weight):
    flat = [int(x) for pair in shapes for x in pair]
    with pytest.raises(ERRORS, match=f"'{name}'"):
        torch.ops.uno.msda_gather(value, flat, loc, weight)
    with pytest.raises(ERRORS, match=f"'{name}'"):
        uno_ext.msda_gather(value, shapes, loc, weight)


def test_rejects_integer_value(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("value", value.to(torch.int32), SHAPES, loc, weight)


def test_rejects_value_whose_tokens_do_not_match_the_shapes(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("value", value[:, 1:].contiguous(), SHAPES, loc, weight)


def test_rejects_value_of_wrong_rank(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("value", value.flatten(2), SHAPES, loc, weight)


@pytest.mark.parametrize("shapes", [[(5, 7), (3, 0)], [(5, 7), (0, 3)], [], [(1, 1)] * 9])
def test_rejects_bad_shapes(gen, shapes):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("shapes", value, shapes, loc, weight)


def test_rejects_a_flat_shapes_list_of_odd_length(gen):
    value, loc, weight = make_inputs(gen=gen)
    with pytest.raises(RuntimeError, match="'shapes'"):
        torch.ops.uno.msda_gather(value, [5, 7, 3], loc, weight)
    with torch._subclasses.FakeTensorMode() as mode:
        fake = [mode.from_tensor(t) for t in (value, loc, weight)]
        with pytest.raises(ValueError, match="'shapes'"):
            torch.ops.uno.msda_gather(fake[0], [5, 7, 3], fake[1], fake[2])


def test_rejects_shapes_tensor_not_of_pairs(gen):
    value, loc, weight = make_inputs(gen=gen)
    for bad in (torch.tensor([5, 7, 3, 4]), torch.tensor([[5.0, 7.0], [3.0, 4.0]])):
        with pytest.raises(ValueError, match="'shapes'"):
            uno_ext.msda_gather(value, bad, loc, weight)


def test_rejects_half_loc(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, SHAPES, loc.half(), weight.half())


def test_rejects_loc_with_a_level_count_unlike_shapes(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, SHAPES, loc[:, :, :, :1].contiguous(),
                       weight[:, :, :, :1].contiguous())


def test_rejects_loc_heads_or_batch_unlike_value(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, SHAPES, loc[:, :, :2].contiguous(), weight[:, :, :2].contiguous())
    assert_each_raises("loc", value, SHAPES, loc[:1].contiguous(), weight[:1].contiguous())


def test_rejects_loc_without_two_coordinates(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("loc", value, SHAPES, loc[..., :1].contiguous(), weight)


def test_rejects_weight_dtype_or_shape_unlike_loc(gen):
    value, loc, weight = make_inputs(gen=gen)
    assert_each_raises("weight", value, SHAPES, loc, weight.double())
    assert_each_raises("weight", value, SHAPES, loc, weight[..., :1].contiguous())


def test_backward_rejects_grad_out_of_wrong_shape(gen):
    value, loc, weight = make_inputs(gen=gen)
    grad_out = random_grad(value, loc, gen)
    with pytest.raises(ERRORS, match="'grad_out'"):
        torch.ops.uno.msda_gather_backward(grad_out[:, :1].contiguous(), value, [5, 7, 3, 4], loc,
                                           weight, [True, True, True])


# Strided inputs: the kernels read a contiguous copy, so every layout gives the same bits.
LAYOUTS = ["transposed", "sliced", "offset"]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", ["value", "loc", "weight"])
def test_a_strided_input_gives_the_contiguous_result_and_gradients(device, gen, layout, name):
    value, loc, weight = make_inputs(device=device, gen=gen)
    inputs = dict(value=value, shapes=SHAPES, loc=loc, weight=weight)
    assert_strides_do_not_matter(uno_ext.msda_gather, inputs, random_grad(value, loc, gen), name,
                                 layout)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_backward_of_strided_arguments_equals_the_contiguous_one(device, gen, layout):
    value, loc, weight = make_inputs(device=device, gen=gen)
    grad_out = random_grad(value, loc, gen)
    args = [grad_out, value, loc, weight]
    expected = torch.ops.uno.msda_gather_backward(args[0], args[1], [5, 7, 3, 4], args[2], args[3],
                                                  [True, True, True])
    strided = [strided_views(t)[layout] for t in args]
    got = torch.ops.uno.msda_gather_backward(strided[0], strided[1], [5, 7, 3, 4], strided[2],
                                             strided[3], [True, True, True])
    for g, e in zip(got, expected, strict=True):
        assert g.is_contiguous() and torch.equal(g, e)


@cuda_only
def test_cuda_forward_matches_cpu_at_the_paper_size(gen):
    """The paper preset's attention in bf16 (168k queries, 8 heads, 3 levels): on the H200 the full-size
    bf16 forward disagreed with the per-level path (bench_msda, 2026-12-16) while every small case
    agreed; this compares both CUDA paths with the CPU kernel on every query."""
    shapes = [(320, 400), (160, 200), (80, 100)]
    value, loc, weight = attention_inputs(shapes, 8, 16, 4, dtype=torch.bfloat16, gen=gen)
    cpu = uno_ext.msda_gather(value, shapes, loc, weight).double()
    fused = uno_ext.msda_gather(value.cuda(), shapes, loc.cuda(), weight.cuda())
    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    from bench_msda import per_level_gather  # the model's former path: deformable_gather per level

    on_gpu = [t.cuda() for t in (value, loc, weight)]
    outputs = {"fused": fused, "per-level deformable_gather": per_level_gather(on_gpu[0], shapes, *on_gpu[1:]),
               "grid_sample": grid_sample_msda(on_gpu[0].float(), shapes, *on_gpu[1:])}
    errors = {name: (out.double().cpu() - cpu).abs().max().item() for name, out in outputs.items()}
    assert max(errors.values()) < 0.05, errors
