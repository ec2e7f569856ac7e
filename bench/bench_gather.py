"""Benchmark of uno::deformable_gather against the same computation through plain F.grid_sample.

Paper-scale shapes: the implicit decoder's gather (1.8M queries x 128 channels from the 320 x 400
map Z, K = 1, float32 and bfloat16) and multi-scale deformable attention (3 levels 320 x 400,
160 x 200, 80 x 100; 8 heads of 16 channels as [B * heads, H_l, W_l, 16]; 4 points per level
within 2 pixels of each query's reference point; queries = every pixel of the three levels; one
weighted call per level, summed). ``--scale s`` multiplies the query counts by s and, when
s < 1, each map side by sqrt(s) (the same queries per pixel, for quick runs). Bytes are the
least the op must move: value, loc, weight read and out written (forward), plus grad_out, value,
loc, weight read and grad_value, grad_loc, grad_weight written (backward).

The reference column is the fastest of the plain ``F.grid_sample`` versions of ``plain_variants``
(what a user would write: the K samples as a [B, Q, K] grid, then the weighted sum over K, the
[B, Q, C] result as a transposed view; bfloat16 maps sampled in float32, as ours accumulates);
each is checked against ours before timing, and ours against ``uno_ext.reference``.
``--uno-reference`` also times ``uno_ext.reference.deformable_gather``.

    python bench/bench_gather.py [--device cpu|cuda] [--threads N] [--scale S] [--markdown]
"""

import functools
import operator
import pathlib
import sys

import torch
import torch.nn.functional as F

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import uno_ext  # noqa: E402
from common import UNO_REFERENCE, Table, copy_bandwidth, describe, fastest, parse_args, timeit  # noqa: E402
from test_gather import TOLERANCE, assert_all_close, make_inputs, output_and_grads  # noqa: E402

DECODER_QUERIES = 1_800_000
DECODER_MAP = (320, 400, 128)
MSDA_LEVELS = ((320, 400), (160, 200), (80, 100))
MSDA_HEADS, MSDA_HEAD_CHANNELS, MSDA_POINTS = 8, 16, 4
CHECKED_QUERIES = 20_000


def map_shape(h, w, scale):
    """A map side times sqrt(scale) when scale < 1 (at least 2 pixels)."""
    f = min(1.0, scale) ** 0.5
    return max(2, round(h * f)), max(2, round(w * f))


def decoder_case(dtype, scale, device, gen):
    H, W, C = DECODER_MAP
    H, W = map_shape(H, W, scale)
    Q = max(1, int(DECODER_QUERIES * scale))
    levels = [make_inputs(1, H, W, C, Q, 1, dtype=dtype, weighted=False, margin=0.0,
                          device=device, gen=gen)]
    return f"{Q / 1e6:.2g}M q x {C} ch, {H}x{W}, K=1, {str(dtype)[6:]}", levels


def msda_locations(level, all_levels, Q, gen):
    """[B * heads, Q, points, 2] locations on ``level``: each query's reference point (the centre
    of its pixel, queries running over the pixels of every level in turn) plus offsets uniform in
    +-2 pixels, as deformable attention samples near its reference point."""
    centres = []
    for h, w in all_levels:
        ys, xs = torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w,
                                indexing="ij")
        centres.append(torch.stack([xs, ys], -1).reshape(-1, 2))
    reference = torch.cat(centres).repeat(Q // len(torch.cat(centres)) + 1, 1)[:Q]
    h, w = level
    offsets = torch.rand(MSDA_HEADS, Q, MSDA_POINTS, 2, generator=gen) * 4 - 2
    return (reference[None, :, None] * torch.tensor([w, h]) + offsets).contiguous()


def msda_case(scale, device, gen):
    shapes = [map_shape(h, w, scale) for h, w in MSDA_LEVELS]
    Q = max(1, int(sum(h * w for h, w in MSDA_LEVELS) * scale))
    levels = []
    for h, w in shapes:
        value, _, weight = make_inputs(MSDA_HEADS, h, w, MSDA_HEAD_CHANNELS, Q, MSDA_POINTS,
                                       weighted=True, gen=gen)
        loc = msda_locations((h, w), shapes, Q, gen)
        levels.append((value.to(device), loc.to(device), weight.to(device)))
    return (f"MSDA {Q / 1e3:.3g}k q, 3 levels, {MSDA_HEADS} heads x {MSDA_HEAD_CHANNELS} ch, "
            f"{MSDA_POINTS} pts, float32"), levels


def plain_gather(value, loc, weight=None, channels_last=True):
    """deformable_gather through F.grid_sample: value [B, H, W, C], loc [B, Q, K, 2] (pixels),
    weight [B, Q, K] or None -> [B, Q, C] in value's dtype (a transposed view). The map is passed
    as its NCHW view (channels-last strides, no copy) or, with ``channels_last=False``, as a
    contiguous NCHW copy; reduced-precision maps are sampled in float32, float64 ones in float64."""
    B, H, W, C = value.shape
    work = torch.float64 if value.dtype == torch.float64 else torch.float32
    image = value.permute(0, 3, 1, 2).to(work)
    if not channels_last:
        image = image.contiguous()
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=work, device=loc.device)
    grid = loc.to(work) * scale - 1
    samples = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # [B, C, Q, K]
    if weight is None and loc.shape[2] == 1:
        out = samples[..., 0]
    elif weight is None:
        out = samples.sum(-1)
    else:
        out = (samples * weight[:, None].to(work)).sum(-1)
    return out.to(value.dtype).transpose(1, 2)


def plain_variants(device):
    """name -> plain F.grid_sample gather. torch's CPU grid_sample crashed on channels-last views
    (torch 2.13), so the CPU gets the contiguous copy only."""
    variants = {"F.grid_sample, NCHW copy": functools.partial(plain_gather, channels_last=False)}
    if torch.device(device).type == "cuda":
        variants["F.grid_sample, channels-last view"] = plain_gather
    return variants


def check(levels, variants):
    """On the first queries of each level: ours against uno_ext.reference (outputs and
    gradients); each plain variant against ours in float64 (outputs and gradients: grid_sample's
    float32 grid in [-1, 1] moves a sample by up to ~1e-5 pixels, enough to flip which pixel
    centre a location lies past and so its location gradient), and in the benchmark's dtype
    (outputs, within that rounding). Returns the variants that ran; one that torch rejects
    (a RuntimeError) is left out with a note, one that gives other numbers fails."""
    variants = dict(variants)
    for value, loc, weight in levels:
        q = min(CHECKED_QUERIES, loc.shape[1])
        loc, weight = loc[:, :q].contiguous(), None if weight is None else weight[:, :q].contiguous()
        grad = torch.randn(value.shape[0], q, value.shape[3], device=value.device).to(value.dtype)
        ours = output_and_grads(uno_ext.deformable_gather, value, loc, weight, grad)
        expected = output_and_grads(uno_ext.reference.deformable_gather, value, loc, weight, grad)
        # A location gradient sums C products (value differences x upstream gradient); ours and the reference
        # add them in other orders, so in float32 their rounding grows with C (1.3e-5 seen at C = 128).
        loc_tol = dict(TOLERANCE[value.dtype])
        loc_tol["atol"] *= max(1.0, value.shape[-1] / 16) if value.dtype == torch.float32 else 1.0
        assert_all_close(ours[:2], expected[:2], value.dtype)
        torch.testing.assert_close(ours[2].double(), expected[2].double(), **loc_tol)
        assert_all_close(ours[3:], expected[3:], value.dtype)
        as64 = [None if t is None else t.double() for t in (value, loc, weight, grad)]
        ours64 = output_and_grads(uno_ext.deformable_gather, *as64)
        tol = dict(TOLERANCE[value.dtype])
        tol["atol"] += 1e-3
        for name, fn in list(variants.items()):
            try:
                plain64, plain = output_and_grads(fn, *as64), fn(value, loc, weight)
            except RuntimeError as e:
                print(f"# reference '{name}' left out: {str(e).splitlines()[0]}")
                del variants[name]
                continue
            # grid_sample's normalise / unnormalise round trip moves a location by up to half an ulp of the
            # map's width (~6e-14 px at 400 px), which the bilinear cross term (|grad_loc| up to ~70) turns
            # into ~4e-12 on grad_loc: 1e-10 leaves a margin; our own reference keeps 1e-12. A location that
            # lies on a pixel centre (a kink of the bilinear weights) within that shift may take the
            # gradient of either side: its grad_loc is left out of this comparison.
            on_kink = ((as64[1] - 0.5) - (as64[1] - 0.5).round()).abs() < 1e-9
            smooth = ~on_kink.any(-1, keepdim=True).expand_as(on_kink)
            for i, (a, e) in enumerate(zip(plain64, ours64, strict=True)):
                if i == 2:
                    a, e = a[smooth], e[smooth]
                torch.testing.assert_close(a, e, atol=1e-10, rtol=1e-12)
            torch.testing.assert_close(plain.double(), ours[0].double(), **tol)
    if not variants:
        raise RuntimeError("bench_gather: no plain F.grid_sample reference ran")
    return variants


def bytes_moved(levels, backward):
    total = 0
    for value, loc, weight in levels:
        v, l = value.numel() * value.element_size(), loc.numel() * loc.element_size()
        w = 0 if weight is None else weight.numel() * weight.element_size()
        out = value.shape[0] * loc.shape[1] * value.shape[3] * value.element_size()
        total += v + l + w + out
        if backward:
            total += out + (v + l + w) * 2
    return total


def summed(fn, levels):
    """fn over the levels, summed (one level: its output itself, with no extra pass over it)."""
    return functools.reduce(operator.add, (fn(*level) for level in levels))


def forward_of(fn, levels):
    return lambda: summed(fn, levels)


def forward_backward_of(fn, levels):
    leaves = [t.requires_grad_() for level in levels for t in level if t is not None]
    value, loc = levels[0][0], levels[0][1]
    grad = torch.randn(value.shape[0], loc.shape[1], value.shape[3], device=value.device)
    grad = grad.to(value.dtype)

    def run():
        return torch.autograd.grad(summed(fn, levels), leaves, grad)

    return run


def main():
    args = parse_args(__doc__, switches=(UNO_REFERENCE,))
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    table = Table(copy_bandwidth(device))
    variants = plain_variants(device)
    # The references take seconds per call on the CPU: time them once there.
    ref_repeats, ref_warmup = (args.repeats, 1) if device.type == "cuda" else (1, 0)
    cases = [decoder_case(torch.float32, args.scale, device, gen),
             decoder_case(torch.bfloat16, args.scale, device, gen),
             msda_case(args.scale, device, gen)]
    for size, levels in cases:
        usable = check(levels, variants)
        for label, make, backward in (("fwd", forward_of, False),
                                      ("fwd+bwd", forward_backward_of, True)):
            ours = timeit(make(uno_ext.deformable_gather, levels), device, args.repeats)
            ref, name = fastest({n: make(fn, levels) for n, fn in usable.items()}, device,
                                ref_repeats, ref_warmup)
            extra = (timeit(make(uno_ext.reference.deformable_gather, levels), device,
                            ref_repeats, ref_warmup) if args.uno_reference else None)
            table.add(f"deformable_gather {label}", size, ours, ref, bytes_moved(levels, backward),
                      note=f"vs {name}", uno_reference_s=extra)
    print(f"deformable_gather on {describe(device)}, torch {torch.__version__}")
    table.print(args.markdown)


if __name__ == "__main__":
    main()
