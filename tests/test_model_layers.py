"""UnO model layers against independent pure-PyTorch formulations."""

import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from uno.model.backbone import SqueezeExcitation
from uno.model.decoder import ResidualFC
from uno.model.dynamic_conv import DynamicConv2d
from uno.model.fpn import FeaturePyramid
from uno.model.msda import MultiScaleDeformableAttention, pixel_centres


def test_dynamic_conv_is_the_attention_weighted_sum_of_k_convolutions(gen):
    for stride in (1, 2):
        conv = DynamicConv2d(6, 5, kernels=3, reduction=2, stride=stride).double()
        with torch.no_grad():
            for p in conv.parameters():
                p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype))
        x = torch.randn(3, 6, 9, 10, generator=gen, dtype=torch.float64).to(memory_format=torch.channels_last)
        # By linearity, the mixed kernel's output is the mix of each kernel's output.
        mix = torch.softmax(conv.attention(x.mean(dim=(2, 3))), dim=1)                       # [B, K]
        each = torch.stack([F.conv2d(x, w, stride=stride, padding=1) for w in conv.weight], dim=1)
        expected = (mix[:, :, None, None, None] * each).sum(dim=1)
        got = conv(x)
        torch.testing.assert_close(got, expected)
        assert got.is_contiguous(memory_format=torch.channels_last)


def test_dynamic_conv_samples_use_their_own_kernels(gen):
    conv = DynamicConv2d(4, 4, kernels=4, reduction=1)
    a = torch.randn(1, 4, 6, 6, generator=gen)
    b = torch.randn(1, 4, 6, 6, generator=gen) * 3 + 1
    torch.testing.assert_close(conv(torch.cat([a, b])), torch.cat([conv(a), conv(b)]))


def test_squeeze_excitation_gates_channels(gen):
    se = SqueezeExcitation(8, reduction=2)
    x = torch.randn(2, 8, 5, 5, generator=gen)
    gate = torch.sigmoid(se.gate[2](torch.relu(se.gate[0](x.mean(dim=(2, 3))))))
    torch.testing.assert_close(se(x), x * gate[:, :, None, None])


def test_residual_fc_starts_as_identity_and_learns(gen):
    layer = ResidualFC(12, 4)
    x = torch.randn(7, 12, generator=gen)
    torch.testing.assert_close(layer(x), x)
    with torch.no_grad():
        layer.fc2.weight.normal_(generator=gen)
    expected = x + F.linear(torch.relu(F.linear(torch.relu(x), layer.fc1.weight, layer.fc1.bias)),
                            layer.fc2.weight, layer.fc2.bias)
    torch.testing.assert_close(layer(x), expected)


def projected(attn: MultiScaleDeformableAttention, query, value):
    """The attention's sampling offsets [B, Q, h, L, P, 2] (pixels), weights [B, Q, h, L, P] and projected
    value [B, N, h, d]."""
    b, q, c = query.shape
    h, lv, p = attn.heads, attn.levels, attn.points
    offsets = attn.offsets(query).view(b, q, h, lv, p, 2)
    weights = torch.softmax(attn.weights(query).view(b, q, h, lv * p), -1).view(b, q, h, lv, p)
    return offsets, weights, attn.value_proj(value).view(b, value.shape[1], h, c // h)


def reference_msda(attn: MultiScaleDeformableAttention, query, ref, value, shapes):
    """Deformable attention written per head and level with F.grid_sample (no folding, no native op)."""
    b, q, c = query.shape
    offsets, weights, value = projected(attn, query, value)
    h, d = value.shape[2], value.shape[3]
    out = torch.zeros(b, q, h, d, dtype=query.dtype)
    start = 0
    for level, (rows, cols) in enumerate(shapes):
        level_value = value[:, start:start + rows * cols].view(b, rows, cols, h, d)
        start += rows * cols
        for head in range(h):
            pix = ref[None, :, None, :] * torch.tensor([cols, rows], dtype=query.dtype) \
                + offsets[:, :, head, level]                                             # [B, Q, P, 2]
            grid = pix / torch.tensor([cols, rows], dtype=query.dtype) * 2 - 1
            sampled = F.grid_sample(level_value[..., head, :].permute(0, 3, 1, 2), grid, mode="bilinear",
                                    padding_mode="zeros", align_corners=False)           # [B, d, Q, P]
            out[:, :, head] += (sampled * weights[:, None, :, head, level]).sum(-1).transpose(1, 2)
    return attn.out_proj(out.reshape(b, q, c))


def random_attention(gen, channels, heads, points, shapes, queries):
    """(attention, query, ref, value) in float64, its parameters drawn away from the structured init
    (offsets of a few pixels: samples on and off every level, every path carrying weight)."""
    attn = MultiScaleDeformableAttention(channels=channels, levels=len(shapes), heads=heads,
                                         points=points).double()
    with torch.no_grad():
        for p in attn.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype))
    tokens = sum(r * c for r, c in shapes)
    value = torch.randn(2, tokens, channels, generator=gen, dtype=torch.float64)
    query = torch.randn(2, queries, channels, generator=gen, dtype=torch.float64)
    ref = torch.rand(queries, 2, generator=gen, dtype=torch.float64)
    return attn, query, ref, value


def test_decoder_block_features_equal_each_block_on_the_concatenation(gen):
    """The decoder's feature inputs (two matrix products over all blocks) against the formed [B, Q, 2F]
    concatenation through each block's own layer, in float64: values and the gradients of the features and
    of every layer's weight and bias; and the whole decoder against that formulation."""
    from uno.model import ModelConfig
    from uno.model import ops
    from uno.model.decoder import ImplicitDecoder
    cfg = ModelConfig.preset("small")
    dec = ImplicitDecoder(cfg).double()
    with torch.no_grad():
        for p in dec.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64) * 0.3)
    z_q = torch.randn(2, 7, cfg.features, generator=gen, dtype=torch.float64, requires_grad=True)
    z_r = torch.randn(2, 7, cfg.features, generator=gen, dtype=torch.float64, requires_grad=True)
    z_f = torch.cat([z_q, z_r], dim=-1)
    expected = torch.cat([layer(z_f) for layer in dec.feature_in], dim=-1)
    got = dec.block_features(z_q, z_r)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    upstream = torch.randn(got.shape, generator=gen, dtype=torch.float64)
    inputs = [z_q, z_r, *(p for layer in dec.feature_in for p in layer.parameters())]
    grads = zip(torch.autograd.grad(got, inputs, upstream), torch.autograd.grad(expected, inputs, upstream))
    for g_got, g_exp in grads:
        torch.testing.assert_close(g_got, g_exp, rtol=1e-12, atol=1e-12)

    z = torch.randn(1, 12, 12, cfg.features, generator=gen, dtype=torch.float64)
    queries = torch.rand(1, 50, 4, generator=gen, dtype=torch.float64) * torch.tensor([8.0, 8.0, 2.0, 3.0],
                                                                                     dtype=torch.float64)
    queries[..., :2] += torch.tensor([cfg.x_range[0], cfg.y_range[0]], dtype=torch.float64)
    loc, q = dec.locate(queries), cfg.normalise(queries)
    zq = ops.gather(z, loc[:, :, None])
    dq = dec.offset(torch.relu(dec.offset_residual(dec.offset_feature(zq) + dec.offset_query(q))))
    zf = torch.cat([zq, ops.gather(z, (loc + dq)[:, :, None])], dim=-1)
    net = dec.query_in(q)
    for layer, block in zip(dec.feature_in, dec.blocks):
        net = block(net + layer(zf))
    torch.testing.assert_close(dec(z, queries), dec.logit(torch.relu(net)).squeeze(-1), rtol=1e-12, atol=1e-12)


def test_msda_matches_a_per_head_reference(gen):
    shapes = [(8, 6), (4, 3), (2, 2)]
    attn, query, ref, value = random_attention(gen, 12, 3, 2, shapes, 10)
    torch.testing.assert_close(attn(query, ref, value, shapes), reference_msda(attn, query, ref, value, shapes))


def per_level_msda(attn: MultiScaleDeformableAttention, query, ref, value, shapes):
    """The attention as it was before msda_gather: one deformable_gather per level, heads folded into
    the batch (bench_msda.per_level_gather)."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    from bench_msda import per_level_gather

    b, q, c = query.shape
    offsets, weights, value = projected(attn, query, value)
    pixels = torch.stack([ref * torch.tensor([cols, rows], dtype=ref.dtype) for rows, cols in shapes], 1)
    loc = (pixels[None, :, None, :, None] + offsets).contiguous()                  # [B, Q, h, L, P, 2]
    out = per_level_gather(value.contiguous(), shapes, loc, weights.to(loc.dtype).contiguous())
    return attn.out_proj(out.reshape(b, q, c))


def test_msda_output_and_gradients_equal_the_per_level_path(gen):
    shapes = [(9, 11), (5, 6), (1, 2)]
    attn, query, ref, value = random_attention(gen, 16, 4, 3, shapes, 30)
    grad = torch.randn(2, 30, 16, generator=gen, dtype=torch.float64)
    results = []
    for forward in (attn, lambda *args: per_level_msda(attn, *args)):
        inputs = [t.clone().requires_grad_() for t in (query, value)]
        out = forward(inputs[0], ref, inputs[1], shapes)
        leaves = inputs + list(attn.parameters())
        results.append([out] + list(torch.autograd.grad(out, leaves, grad)))
    for ours, old in zip(*results, strict=True):
        torch.testing.assert_close(ours, old, atol=1e-12, rtol=1e-12)


def test_msda_initial_sampling_pattern():
    attn = MultiScaleDeformableAttention(channels=16, levels=3, heads=4, points=2)
    offsets = attn.offsets.bias.view(4, 3, 2, 2)
    # Head 0 looks along +x, head 1 along +y, ...; point i reaches i + 1 pixels; all levels alike.
    torch.testing.assert_close(offsets[0, 1], torch.tensor([[1.0, 0.0], [2.0, 0.0]]))
    torch.testing.assert_close(offsets[1, 2], torch.tensor([[0.0, 1.0], [0.0, 2.0]]), atol=1e-6, rtol=0)
    assert torch.equal(attn.weights.weight, torch.zeros_like(attn.weights.weight))


def test_pixel_centres_are_row_major():
    centres = pixel_centres(2, 4)
    assert centres.shape == (8, 2)
    torch.testing.assert_close(centres[1], torch.tensor([0.375, 0.25]))
    torch.testing.assert_close(centres[4], torch.tensor([0.125, 0.75]))


def test_fpn_merges_every_level_top_down(gen):
    fpn = FeaturePyramid(channels=6, levels=3)
    maps = [torch.randn(2, 16 // s, 12 // s, 6, generator=gen) for s in (1, 2, 4)]
    z = fpn(maps)
    assert z.shape == (2, 16, 12, 6) and z.is_contiguous()
    for level in range(3):
        changed = [m.clone() for m in maps]
        changed[level] += 1.0
        assert (fpn(changed) - z).abs().max() > 1e-3
