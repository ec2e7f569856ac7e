"""UnO model: presets, parameter counts, shapes, initialisation, gradients, determinism, bf16, bad input."""

import re

import pytest
import torch

import uno_ext
from uno.model import ModelConfig, UnO, parameter_counts
from uno.model import ops, summary

from _host_probe import HostDataOps


def random_inputs(cfg: ModelConfig, batch_size: int, n_points: int, n_queries: int, gen: torch.Generator,
                  device="cpu", margin: float = 0.0):
    """History points [P, 4] with points_batch [P] and queries [B, Q, 4] uniform over the ROI grown by
    ``margin`` metres on every side (so queries may fall outside it), z over z_range, past / future t."""
    lows = torch.tensor([cfg.x_range[0] - margin, cfg.y_range[0] - margin, cfg.z_range[0]])
    spans = torch.tensor([cfg.x_range[1] - cfg.x_range[0] + 2 * margin,
                          cfg.y_range[1] - cfg.y_range[0] + 2 * margin, cfg.z_range[1] - cfg.z_range[0]])
    xyz = torch.rand(n_points, 3, generator=gen) * spans + lows
    t = -torch.rand(n_points, 1, generator=gen) * 2.4
    points = torch.cat([xyz, t], dim=1)
    points_batch = torch.randint(0, batch_size, (n_points,), generator=gen)
    q_xyz = torch.rand(batch_size, n_queries, 3, generator=gen) * spans + lows
    q_t = torch.rand(batch_size, n_queries, 1, generator=gen) * cfg.horizon
    queries = torch.cat([q_xyz, q_t], dim=2)
    return points.to(device), points_batch.to(device), queries.to(device)


def small_model(gen: torch.Generator, **overrides) -> UnO:
    torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=gen)))
    return UnO(ModelConfig.preset("small", **overrides))


# Presets and parameter counts ------------------------------------------------------------------------

def test_paper_preset_geometry():
    cfg = ModelConfig.preset("paper")
    assert cfg.grid_shape == (1280, 1600)
    assert cfg.z_shape == (320, 400)
    assert cfg.features == 128
    assert (cfg.x_range, cfg.y_range, cfg.voxel_size) == ((-100.0, 150.0), (-100.0, 100.0), 0.15625)


def test_paper_parameter_counts_match_the_paper():
    with torch.device("meta"):
        counts = parameter_counts(UnO(ModelConfig.preset("paper")))
    assert abs(counts["total"] - 17.4e6) <= 0.1 * 17.4e6, counts
    assert abs(counts["decoder"] - 0.06e6) <= 0.1 * 0.06e6, counts
    assert counts["total"] == counts["encoder"] + counts["decoder"]
    assert counts["encoder"] == sum(counts[p] for p in ("point_encoder", "backbone", "msda", "fpn"))


def test_summary_prints_counts(capsys):
    counts = summary.print_summary("paper")
    out = capsys.readouterr().out
    assert f"{counts['total']:,d}" in out and f"{counts['decoder']:,d}" in out
    assert "dynamic_kernels" in out and "msda_heads" in out


def test_small_preset_is_the_same_architecture_smaller():
    small, paper = ModelConfig.preset("small"), ModelConfig.preset("paper")
    def layer_kinds(cfg):  # parameter names without layer indices: which kinds of layer there are
        with torch.device("meta"):
            return {re.sub(r"\.\d+", "", n) for n, _ in UnO(cfg).named_parameters()}

    assert layer_kinds(small) == layer_kinds(paper)
    assert small.features < paper.features and small.grid_shape[0] * small.grid_shape[1] < 1280 * 1600


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="'name'"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="'x_range'"):
        ModelConfig.preset("small", x_range=(-16.0, 23.0))   # not a multiple of 16 voxels
    with pytest.raises(ValueError, match="'msda_heads'"):
        ModelConfig.preset("small", msda_heads=5)
    with pytest.raises(ValueError, match="'y_range'"):
        ModelConfig.preset("small", y_range=(20.0, -20.0))
    with pytest.raises(ValueError, match="'features'"):
        ModelConfig.preset("small", features=30, msda_heads=2)
    with pytest.raises(ValueError, match="'dynamic_kernels'"):
        ModelConfig.preset("small", dynamic_kernels=0)
    with pytest.raises(ValueError, match="'dropout'"):
        ModelConfig.preset("small", dropout=1.0)


def test_config_accepts_yaml_lists():
    cfg = ModelConfig.preset("small", x_range=[-16, 24], point_mlp_widths=[8, 16])
    assert cfg.x_range == (-16.0, 24.0) and cfg.point_mlp_widths == (8, 16)
    assert cfg == ModelConfig.preset("small", point_mlp_widths=(8, 16))


@pytest.mark.parametrize("preset", ["small", "medium"])
def test_encode_and_decode_take_no_host_data(preset):
    """A BEV forecast (encode + decode) in inference mode must be capturable by CUDA graphs: the decoder's
    ROI origin once came from torch.tensor([...]) on every call (a host copy that stopped the capture)."""
    gen = torch.Generator().manual_seed(3)
    cfg = ModelConfig.preset(preset)
    model = UnO(cfg).eval()
    points, points_batch, queries = random_inputs(cfg, 1, 2000, 300, gen)
    with torch.inference_mode(), HostDataOps() as probe:
        z = model.encode(points, points_batch, 1)
        assert probe.seen == [], f"encode: {probe.seen}"
        model.decode(z, queries)
        assert probe.seen == [], f"decode: {probe.seen}"


def test_normalise_maps_roi_to_unit_box():
    cfg = ModelConfig.preset("paper")
    corners = torch.tensor([[-100.0, -100.0, -5.0, -3.0], [150.0, 100.0, 5.0, 3.0], [25.0, 0.0, 0.0, 0.0]])
    expected = torch.tensor([[-1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(cfg.normalise(corners), expected)


# Shapes ----------------------------------------------------------------------------------------------

def test_paper_shapes_on_meta():
    cfg = ModelConfig.preset("paper")
    with torch.device("meta"):
        model = UnO(cfg)
        # No points: voxelize_scatter's wrapper checks batch values, which meta tensors lack.
        points = torch.empty(0, 4)
        points_batch = torch.empty(0, dtype=torch.int64)
        z = model.encode(points, points_batch, 1)
        logits = model.decode(z, torch.empty(1, 1_800_000, 4))
    assert z.shape == (1, 320, 400, 128) and z.is_contiguous()
    assert logits.shape == (1, 1_800_000)


def test_small_shapes_and_channels_last(gen, device):
    model = small_model(gen).to(device)
    points, points_batch, queries = random_inputs(model.cfg, 2, 3000, 500, gen, device)
    grid = model.point_encoder(points, points_batch, 2)
    assert grid.shape == (2, 128, 128, 32)
    levels = model.backbone(grid.permute(0, 3, 1, 2))
    assert [tuple(level.shape) for level in levels] == [(2, 32, 32, 32), (2, 32, 16, 16), (2, 32, 8, 8)]
    assert all(level.is_contiguous(memory_format=torch.channels_last) for level in levels)
    z = model.encode(points, points_batch, 2)
    assert z.shape == (2, 32, 32, 32) and z.is_contiguous()
    logits = model.decode(z, queries)
    assert logits.shape == (2, 500) and torch.isfinite(logits).all()


# Initialisation and the query geometry ---------------------------------------------------------------

def test_offset_layer_initialisation(gen):
    torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=gen)))
    # A wide offset layer (4096 weights) so the sample std is a tight estimate of the init's std.
    decoder = UnO(ModelConfig.preset("small", decoder_hidden=2048)).decoder
    assert torch.equal(decoder.offset.bias, torch.zeros(2))
    assert abs(decoder.offset.weight.std().item() - 0.01) < 0.0005
    assert abs(decoder.offset.weight.mean().item()) < 0.0005
    preset = UnO(ModelConfig.preset("small")).decoder.offset
    assert torch.equal(preset.bias, torch.zeros(2)) and preset.weight.abs().max() < 0.06


def test_initial_offsets_stay_near_the_query(gen):
    model = small_model(gen).eval()
    points, points_batch, queries = random_inputs(model.cfg, 1, 3000, 2000, gen)
    z = model.encode(points, points_batch, 1)
    captured = {}
    model.decoder.offset.register_forward_hook(lambda m, i, out: captured.setdefault("dq", out))
    model.decode(z, queries)
    # Offsets in cells of Z: within the map, well under the 32-cell map, not all exactly zero.
    assert captured["dq"].abs().max() < 2.0 and captured["dq"].abs().max() > 0


def test_query_locations_follow_pixel_centres(gen):
    """A map whose channels hold each cell's centre (x, y) in metres, gathered at the decoder's location of
    a query, gives back the query's (x, y): metres -> pixel units with centres at i + 0.5."""
    cfg = ModelConfig.preset("small")
    decoder = UnO(cfg).decoder
    rows, cols = cfg.z_shape
    cx = cfg.x_range[0] + (torch.arange(cols) + 0.5) * cfg.z_cell
    cy = cfg.y_range[0] + (torch.arange(rows) + 0.5) * cfg.z_cell
    z = torch.stack(torch.meshgrid(cx, cy, indexing="xy"), dim=-1)[None].contiguous()   # [1, rows, cols, 2]
    # Inside the outer half-cells so bilinear interpolation of this linear map is exact.
    lo = torch.tensor([cfg.x_range[0], cfg.y_range[0]]) + cfg.z_cell
    span = torch.tensor([cfg.x_range[1] - cfg.x_range[0], cfg.y_range[1] - cfg.y_range[0]]) - 2 * cfg.z_cell
    xy = torch.rand(1, 300, 2, generator=gen) * span + lo
    queries = torch.cat([xy, torch.rand(1, 300, 2, generator=gen)], dim=-1)
    got = ops.gather(z, decoder.locate(queries)[:, :, None])
    torch.testing.assert_close(got, xy, atol=1e-4, rtol=0)


# Gradients, determinism, arbitrary queries -----------------------------------------------------------

def test_gradients_reach_every_parameter(gen):
    model = small_model(gen, dropout=0.1).train()
    points, points_batch, queries = random_inputs(model.cfg, 2, 4000, 400, gen)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.05)
    # Zero-initialised layers (ConvONet's residual outputs, Deformable DETR's offsets) pass gradient on
    # only once they have moved, so take one step before looking.
    for _ in range(2):
        optimizer.zero_grad()
        model(points, points_batch, 2, queries).square().mean().backward()
        optimizer.step()
    dead = [name for name, p in model.named_parameters()
            if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().max() == 0]
    assert not dead, dead


def test_gradcheck_decoder_wrt_queries(gen):
    model = small_model(gen).double().eval()
    points, points_batch, queries = random_inputs(model.cfg, 1, 2000, 6, gen)
    z = model.encode(points.double(), points_batch, 1).detach()
    queries = queries.double().requires_grad_()
    assert torch.autograd.gradcheck(lambda q: model.decode(z, q), (queries,), eps=1e-6, atol=1e-5)


def test_eval_is_deterministic(gen):
    model = small_model(gen, dropout=0.5).eval()
    points, points_batch, queries = random_inputs(model.cfg, 2, 3000, 300, gen)
    first = model(points, points_batch, 2, queries)
    second = model(points, points_batch, 2, queries)
    assert torch.equal(first, second)
    model.train()
    assert not torch.equal(model(points, points_batch, 2, queries), first)   # dropout is live in training


@pytest.mark.slow  # 100 s on 2 CPU cores with a cold inductor cache (110 C++ kernel builds), 10 s warm
def test_compiled_model_matches_eager_forward_and_gradients(gen):
    """torch.compile (inductor) of UnO, forward and backward, as ``run.compile=compiled`` trains it:
    the backward graph hands the native ops saved tensors in inductor's own layouts (msda_gather's
    value here with strides (43008, 1, 10752, 1344) for [2, 1344, 4, 8]), which they must read as
    they are. float64 in training mode, the parameters moved off their initialisation: zero
    attention offsets put every sample on a pixel centre, where the bilinear gradient jumps and
    rounding alone could pick either side."""
    model = small_model(gen).double().train()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * 0.05)
    points, points_batch, queries = random_inputs(model.cfg, 2, 2000, 150, gen)
    points, queries = points.double(), queries.double()
    upstream = torch.randn(queries.shape[:2], generator=gen, dtype=torch.float64)

    def output_and_grads(net):
        model.zero_grad(set_to_none=True)
        with uno_ext.value_checks(False):
            out = net(points, points_batch, 2, queries)
        out.backward(upstream)
        return out.detach(), {n: p.grad for n, p in model.named_parameters()}

    compiled_out, compiled_grads = output_and_grads(torch.compile(model))
    eager_out, eager_grads = output_and_grads(model)
    # float64 throughout but for the float32 reference points and positional encodings of the
    # attention, which inductor may round apart from eager by an ulp: differences near 1e-9.
    torch.testing.assert_close(compiled_out, eager_out, rtol=1e-6, atol=1e-8)
    for name, g in eager_grads.items():
        error = (compiled_grads[name] - g).norm() / g.norm().clamp_min(1e-30)
        assert error < 1e-6, (name, error.item())


def test_decode_at_arbitrary_points(gen):
    model = small_model(gen).eval()
    points, points_batch, queries = random_inputs(model.cfg, 2, 3000, 400, gen, margin=5.0)
    z = model.encode(points, points_batch, 2)
    logits = model.decode(z, queries)
    assert torch.isfinite(logits).all()
    # Each query is answered on its own: a subset, in another order, gives the same logits.
    order = torch.randperm(400, generator=gen)[:57]
    torch.testing.assert_close(model.decode(z, queries[:, order]), logits[:, order])
    # Time and height are inputs: moving a query in t or z changes its answer.
    later = queries.clone()
    later[..., 3] += 1.3
    higher = queries.clone()
    higher[..., 2] += 0.7
    assert (model.decode(z, later) - logits).abs().max() > 1e-4
    assert (model.decode(z, higher) - logits).abs().max() > 1e-4


def test_points_outside_the_roi_do_not_change_z(gen):
    model = small_model(gen).eval()
    points, points_batch, _ = random_inputs(model.cfg, 1, 3000, 1, gen)
    far = torch.tensor([[500.0, 0.0, 0.0, -0.5], [0.0, -300.0, 1.0, -1.0]])
    more = torch.cat([points, far])
    torch.testing.assert_close(model.encode(more, torch.zeros(len(more), dtype=torch.int64), 1),
                               model.encode(points, points_batch * 0, 1))


def test_bf16_autocast(gen, device):
    model = small_model(gen).to(device).eval()
    points, points_batch, queries = random_inputs(model.cfg, 1, 3000, 300, gen, device)
    reference = model(points, points_batch, 1, queries)
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        z = model.encode(points, points_batch, 1)
        logits = model.decode(z, queries)
    assert z.dtype == torch.bfloat16 and z.is_contiguous()
    assert torch.isfinite(logits).all()
    # bf16 keeps about 3 significant digits through ~20 layers.
    assert (logits.float() - reference).abs().max() < 0.1 * reference.abs().max() + 0.05


# Bad input -------------------------------------------------------------------------------------------

def test_bad_input_names_the_argument(gen):
    model = small_model(gen).eval()
    points, points_batch, queries = random_inputs(model.cfg, 2, 500, 10, gen)
    z = model.encode(points, points_batch, 2)
    cases = [
        (lambda: model.encode(points[:, :3], points_batch, 2), "'points'"),
        (lambda: model.encode(points[None], points_batch, 2), "'points'"),
        (lambda: model.encode(points.long(), points_batch, 2), "'points'"),
        (lambda: model.encode(points, points_batch[:-1], 2), "'points_batch'"),
        (lambda: model.encode(points, points_batch.int(), 2), "'points_batch'"),
        (lambda: model.encode(points, points_batch, 0), "'batch_size'"),
        (lambda: model.encode(points.index_fill(0, torch.tensor([3]), float("nan")), points_batch, 2),
         "'points'"),
        (lambda: model.decode(z, queries[..., :3]), "'queries'"),
        (lambda: model.decode(z, queries[0]), "'queries'"),
        (lambda: model.decode(z, queries[:1]), "'queries'"),
        (lambda: model.decode(z, queries.index_fill(1, torch.tensor([2]), float("inf"))), "'queries'"),
        (lambda: model.decode(z[:, :16], queries), "'z'"),
        (lambda: model(points, points_batch, 2, queries[..., :2]), "'queries'"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=name):
            call()
