"""The learned rendering head, ray queries, chunked rendering and the ray objectives of the baselines."""

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from uno.data import rays as data_rays
from uno.eval import baselines, ray_training
from uno.model import renderer
from uno.model.renderer import (RendererConfig, RenderHead, in_roi, logits_along_rays, ray_queries,
                                render_rays)

WALL_X = 6.0  # the stand-in world: everything with x > WALL_X is occupied


class WallWorld(torch.nn.Module):
    """A stand-in world model on UnO's interface: occupancy logit +8 beyond x = WALL_X, -8 before it.

    Records every decode call's query count so tests can see what was decoded.
    """

    def __init__(self, x_range=(-20.0, 30.0), y_range=(-20.0, 20.0)):
        super().__init__()
        self.cfg = SimpleNamespace(x_range=x_range, y_range=y_range)
        self.scale = torch.nn.Parameter(torch.tensor(8.0))
        self.decoded = []

    def encode(self, points, points_batch, batch_size):
        return torch.zeros(batch_size, 1, 1, 1)

    def decode(self, z, queries):
        self.decoded.append(queries.shape[1])
        return self.scale * torch.sign(queries[..., 0] - WALL_X)


def wall_window(gen, n_rays=200, sweeps=5):
    """A window dict whose future rays start near the origin and end on the wall x = WALL_X."""
    origins = (torch.rand(n_rays, 3, generator=gen) - 0.5) * torch.tensor([2.0, 2.0, 0.2])
    angle = (torch.rand(n_rays, generator=gen) - 0.5) * 1.4  # within +-40 degrees of +x
    u = torch.stack([torch.cos(angle), torch.sin(angle), torch.zeros_like(angle)], dim=1)
    depth = (WALL_X - origins[:, 0]) / u[:, 0]
    sweep = torch.arange(n_rays) % (sweeps + 1)
    return {"points": torch.rand(10, 4, generator=gen), "rays_origin": origins,
            "rays_point": origins + u * depth[:, None], "rays_time": sweep.float() * 0.6,
            "rays_sweep": sweep}


def test_paper_head_matches_the_appendix():
    cfg = RendererConfig.preset("paper")
    head = RenderHead(cfg)
    assert (cfg.n_points, cfg.step, cfg.rays_per_sweep) == (2000, 0.1, 90)
    assert cfg.conv_length() == 29 and head.flat_features == 232
    convs = [m for m in head.cnn if isinstance(m, torch.nn.Conv1d)]
    assert [c.out_channels for c in convs] == [64, 32, 16, 16, 16, 8]
    assert all(c.kernel_size == (4,) and c.stride == (2,) and c.padding == (0,) for c in convs)
    linears = [m for m in head.mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(232, 64), (64, 32), (32, 16), (16, 1)]
    assert head.occupancy_encoder.out_features == 256 and head.out_of_roi.shape == (2000, 256)
    assert head(torch.randn(3, 2000), torch.rand(3, 2000) > 0.5).shape == (3,)


def test_ray_queries_hand_checked():
    cfg = RendererConfig.preset("small", n_points=8, step=0.5, conv_channels=(4,), kernel=2)
    q = ray_queries(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([0.6]), cfg)
    expected = torch.tensor([[1.0, 2.0 + 0.5 * i, 3.0, 0.6] for i in range(8)])
    torch.testing.assert_close(q[0], expected)


def test_in_roi_is_half_open():
    q = torch.tensor([[-20.0, 0.0], [30.0, 0.0], [29.99, 19.99], [0.0, 20.0]])
    assert in_roi(q, (-20.0, 30.0), (-20.0, 20.0)).tolist() == [True, False, True, False]


def test_out_of_roi_samples_ignore_the_logits(gen):
    head = RenderHead(RendererConfig.preset("small"))
    n = head.cfg.n_points
    logits = torch.randn(4, n, generator=gen)
    outside = torch.zeros(4, n, dtype=torch.bool)
    same = head(logits, outside), head(torch.randn(4, n, generator=gen), outside)
    torch.testing.assert_close(same[0], same[1])
    inside = torch.ones(4, n, dtype=torch.bool)
    assert not torch.allclose(head(logits, inside), head(logits + 3, inside))


def test_only_samples_inside_the_roi_are_decoded():
    world = WallWorld(x_range=(-20.0, 10.0))
    cfg = RendererConfig.preset("small")  # 256 samples every 0.2 m
    logits, inside = logits_along_rays(world, None, torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]),
                                       torch.zeros(1), cfg)
    depth = torch.arange(cfg.n_points) * cfg.step
    assert torch.equal(inside[0], depth < 10.0)
    assert world.decoded == [int((depth < 10.0).sum())]
    torch.testing.assert_close(logits[0], torch.where(depth < 10.0, 8 * torch.sign(depth - WALL_X),
                                                      torch.zeros(())))


def unfolded_head(head, logits, inside):
    """The head as the paper draws it: the [R, N, W] map formed, then the whole CNN and the MLP."""
    encoded = logits[..., None] * head.occupancy_encoder.weight[:, 0] + head.occupancy_encoder.bias
    x = torch.where(inside[..., None], encoded, head.out_of_roi) + head.depth_encoding
    return head.mlp(head.cnn(x.transpose(1, 2)).flatten(1))[:, 0]


@pytest.mark.parametrize("preset", ["small", "paper"])
@pytest.mark.parametrize("pattern", ["random", "all inside", "none inside", "interval"])
def test_folded_first_convolution_matches_the_formed_map(preset, pattern, gen):
    """The head's folded first layer gives the value and the parameter gradients of the unfolded head,
    in float64; logits outside the ROI (here inf) are never read."""
    cfg = RendererConfig.preset(preset)
    head = RenderHead(cfg).double()
    with torch.no_grad():
        for p in head.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64) * 0.3)
    rays = 5
    logits = torch.randn(rays, cfg.n_points, generator=gen, dtype=torch.float64) * 3
    inside = {"random": torch.rand(rays, cfg.n_points, generator=gen) < 0.6,
              "all inside": torch.ones(rays, cfg.n_points, dtype=torch.bool),
              "none inside": torch.zeros(rays, cfg.n_points, dtype=torch.bool),
              "interval": torch.arange(cfg.n_points)[None] < torch.tensor([[0], [1], [7], [cfg.n_points // 2],
                                                                           [cfg.n_points - 1]])}[pattern]
    want = unfolded_head(head, logits, inside)
    want_grads = torch.autograd.grad(want.sum(), list(head.parameters()))
    logits = torch.where(inside, logits, torch.full_like(logits, float("inf")))
    got = head(logits, inside)
    got_grads = torch.autograd.grad(got.sum(), list(head.parameters()))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-9)
    for (name, _), g, w in zip(head.named_parameters(), got_grads, want_grads):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-9, msg=name)


def test_head_gradient_reaches_the_logits(gen):
    cfg = RendererConfig.preset("small", n_points=40, conv_channels=(4, 3), mlp_widths=(5,), width=6)
    head = RenderHead(cfg).double()
    logits = torch.randn(3, 40, generator=gen, dtype=torch.float64, requires_grad=True)
    inside = torch.rand(3, 40, generator=gen) < 0.7
    assert torch.autograd.gradcheck(lambda lg: head(lg, inside), (logits,))
    grad, = torch.autograd.grad(head(logits, inside).sum(), logits)
    assert (grad[~inside] == 0).all()


def test_chunked_rendering_matches_one_chunk(gen):
    world = WallWorld()
    head = RenderHead(RendererConfig.preset("small", chunk_rays=7)).eval()
    rays = data_rays.future_rays(wall_window(gen, n_rays=40), "cpu")
    chunked = render_rays(world, head, None, rays["origins"], rays["directions"], rays["times"])
    head.cfg.chunk_rays = 1000
    whole = render_rays(world, head, None, rays["origins"], rays["directions"], rays["times"])
    torch.testing.assert_close(chunked, whole)
    chunks = math.ceil(rays["depth"].shape[0] / 7)
    assert len(world.decoded) == chunks + 1 and max(world.decoded[:chunks]) <= 7 * head.cfg.n_points


def test_rendered_depths_are_clamped_to_the_samples_reach(gen):
    """render_rays and the benchmark's read-outs of a learned head (LearnedRendering, UnOReadouts) alike."""
    world = WallWorld()
    head = RenderHead(RendererConfig.preset("small")).eval()
    sample = wall_window(gen, n_rays=40)
    rays = data_rays.future_rays(sample, "cpu")
    reach = head.cfg.step * (head.cfg.n_points - 1)  # 51 m: 256 samples every 0.2 m
    for bias, want in ((-1e4, 0.0), (1e4, reach)):  # a head whose regression left the range
        with torch.no_grad():
            head.mlp[-1].bias.fill_(bias)
        readouts = {"render_rays": render_rays(world, head, None, rays["origins"], rays["directions"], rays["times"]),
                    "LearnedRendering": baselines.LearnedRendering(world, head)(sample, rays),
                    "UnOReadouts": baselines.UnOReadouts(world, head, [0.5])(sample, rays)["UnO"]}
        for name, depth in readouts.items():
            assert depth.dtype == torch.float32, name
            torch.testing.assert_close(depth, torch.full_like(depth, want), msg=name)


def test_future_rays_and_per_sweep_picks(gen):
    sample = wall_window(gen, n_rays=60)
    rays = data_rays.future_rays(sample, "cpu")
    assert (rays["sweep"] >= 1).all() and rays["sweep"].shape[0] == 50
    torch.testing.assert_close(rays["directions"].norm(dim=1), torch.ones(50))
    end = rays["origins"] + rays["directions"] * rays["depth"][:, None]
    torch.testing.assert_close(end[:, 0], torch.full((50,), WALL_X))
    pick = data_rays.pick_per_sweep(rays["sweep"], 4, np.random.default_rng(0))
    counts = torch.bincount(rays["sweep"][pick])
    assert counts[1:].tolist() == [4] * 5 and len(set(pick.tolist())) == 20


def test_renderer_learns_depth_from_occupancy(gen):
    """Trained on the wall world, the head's L1 falls well below that of predicting the mean depth."""
    world = WallWorld()
    windows = [wall_window(gen) for _ in range(4)]
    # A narrow head over 12.6 m (the wall is at most ~9 m away) keeps the test fast.
    head = RenderHead(RendererConfig.preset("small", n_points=64, width=16, conv_channels=(16, 8, 8),
                                            rays_per_sweep=12, lr=3e-3))
    torch.manual_seed(0)
    fit = ray_training.fit_renderer(world, head, windows, "cpu", steps=80, progress=False)
    losses = fit["losses"]
    assert not world.scale.requires_grad  # the world model stays frozen
    rays = data_rays.future_rays(wall_window(gen), "cpu")
    pred = baselines.LearnedRendering(world, head)({"points": torch.zeros(1, 4)}, rays)
    mean_l1 = float((rays["depth"] - rays["depth"].mean()).abs().mean())
    assert float((pred - rays["depth"]).abs().mean()) < 0.4 * mean_l1, (losses[:3], losses[-3:])


def test_threshold_and_expected_rendering_on_the_wall(gen):
    world = WallWorld()
    cfg = RendererConfig.preset("small")
    rays = data_rays.future_rays(wall_window(gen, n_rays=30), "cpu")
    sample = {"points": torch.zeros(1, 4)}
    # Occupancy jumps from sigmoid(-8) to sigmoid(8) at the wall: the first sample past it is the hit.
    expected = torch.ceil(rays["depth"] / cfg.step - 1e-4) * cfg.step
    torch.testing.assert_close(baselines.ThresholdRendering(world, cfg, 0.9)(sample, rays), expected,
                               atol=1e-4, rtol=0)
    # sigmoid(-8) ~ 3e-4 before the wall pulls E[l] slightly short of the threshold depth.
    torch.testing.assert_close(baselines.ExpectedDepthRendering(world, cfg)(sample, rays), expected,
                               atol=0.1, rtol=0)


def test_ray_objectives_hand_checked():
    cfg = RendererConfig.preset("small", n_points=8, step=0.1, conv_channels=(4,), kernel=2)
    logits = torch.full((1, 8), -30.0)
    logits[0, 3] = 30.0  # occupied at sample 3, 0.3 m
    inside = torch.ones(1, 8, dtype=torch.bool)
    loss = renderer.ray_objective("depth_rendering", logits, inside, torch.tensor([0.5]), cfg)
    assert float(loss) == pytest.approx(0.2, abs=1e-6)
    occ = torch.sigmoid(logits)
    free = 1 - torch.cummax(occ, dim=1).values
    visible = torch.tensor([[1.0, 1, 1, 1, 1, 0, 0, 0]])  # samples at 0, ..., 0.4 m lie before a 0.45 m return
    loss = renderer.ray_objective("free_space_rendering", logits, inside, torch.tensor([0.45]), cfg)
    assert float(loss) == pytest.approx(float(F.binary_cross_entropy(free.clamp(1e-6, 1 - 1e-6), visible)))
    assert float(loss) > 1.0  # samples 3 and 4 are called occupied but are visible
    with pytest.raises(ValueError, match="'kind'"):
        renderer.ray_objective("nerf", logits, inside, torch.tensor([0.45]), cfg)


def test_ray_objective_gradient_reaches_the_world_model(gen):
    world = WallWorld()
    cfg = RendererConfig.preset("small")
    rays = data_rays.future_rays(wall_window(gen, n_rays=12), "cpu")
    for kind in renderer.RAY_OBJECTIVES:
        world.zero_grad()
        logits, inside = logits_along_rays(world, None, rays["origins"], rays["directions"], rays["times"], cfg)
        renderer.ray_objective(kind, logits, inside, rays["depth"] + 1.0, cfg).backward()
        assert world.scale.grad is not None and math.isfinite(float(world.scale.grad))
        assert float(world.scale.grad) != 0.0, kind


def test_raytracing_first_hit_on_a_wall_of_points(device):
    ys, zs = torch.meshgrid(torch.arange(-5.0, 5.0, 0.05), torch.arange(-1.0, 2.0, 0.05), indexing="ij")
    wall = torch.stack([torch.full_like(ys, 10.05), ys, zs, torch.zeros_like(ys)], dim=-1).reshape(-1, 4)
    rt = baselines.RayTracing(((-20.0, 20.0), (-20.0, 20.0), (-2.0, 4.0)), voxel=0.1, max_depth=50.0)
    rays = {"origins": torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]], device=device),
            "directions": torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.96, 0.28, 0.0]], device=device)}
    depth = rt({"points": wall.to(device)}, rays)
    # The voxel [10.0, 10.1) holds the wall; the ray backwards hits nothing (max depth); the slanted ray
    # enters the wall's voxel column at x = 10.0, 10 / 0.96 m along it.
    torch.testing.assert_close(depth.cpu(), torch.tensor([10.0, 50.0, 10.0 / 0.96]), atol=1e-4, rtol=0)
    # The grid holds one voxel per distinct floor((p - lower) / voxel) of the wall points.
    cells = torch.floor((wall[:, :3].double() - torch.tensor(rt.lower, dtype=torch.float64)) / 0.1)
    assert int(rt.occupancy_grid(wall.to(device)).sum()) == torch.unique(cells, dim=0).shape[0]


def test_renderer_early_stopping_keeps_the_best_step(gen):
    """The held-out L1 is measured every eval_every steps; the head ends with the weights of the best one."""
    world = WallWorld()
    windows = [wall_window(gen, n_rays=60) for _ in range(6)]
    cfg = RendererConfig.preset("small", n_points=64, width=16, conv_channels=(16, 8, 8), rays_per_sweep=4,
                                lr=3e-3, eval_every=4, patience=2, max_steps=24)
    head = RenderHead(cfg)
    torch.manual_seed(0)
    fit = ray_training.fit_renderer(world, head, windows, "cpu", split=([0, 1, 2, 3], [4, 5]), progress=False)
    steps, losses = zip(*fit["val"])
    assert steps[0] == 0 and all(b - a == 4 for a, b in zip(steps[:-1], steps[1:]))
    assert fit["chosen_step"] == steps[losses.index(min(losses))] and fit["best_val"] == min(losses)
    if fit["stopped"] == "patience":  # the last `patience` measurements did not improve on the best
        assert min(losses[-2:]) >= fit["best_val"] and fit["steps"] < 24
    # The kept weights are the chosen step's: their held-out loss is the best one, recomputed here.
    val = ray_training._validation_windows(windows, [4, 5], cfg, "cpu", 0, None, None)
    val_logits, val_inside, val_depth = ray_training._validation_set(world, val, cfg, "cpu")
    with torch.no_grad():
        again = float((head(val_logits, val_inside) - val_depth).abs().mean())
    assert again == pytest.approx(fit["best_val"], rel=1e-5)


def test_renderer_that_cannot_improve_stops_after_patience(gen):
    world = WallWorld()
    windows = [wall_window(gen) for _ in range(3)]
    cfg = RendererConfig.preset("small", n_points=64, width=16, conv_channels=(16, 8, 8), rays_per_sweep=4,
                                lr=0.0, eval_every=3, patience=2, max_steps=100)
    fit = ray_training.fit_renderer(world, RenderHead(cfg), windows, "cpu", progress=False)
    assert fit["stopped"] == "patience" and fit["steps"] == 6 and fit["chosen_step"] == 0
    assert [s for s, _ in fit["val"]] == [0, 3, 6]


def test_renderer_past_its_deadline_stops_with_its_best_weights(gen):
    world = WallWorld()
    windows = [wall_window(gen) for _ in range(3)]
    cfg = RendererConfig.preset("small", n_points=64, width=16, conv_channels=(16, 8, 8), rays_per_sweep=4,
                                eval_every=3, patience=2, max_steps=100)
    fit = ray_training.fit_renderer(world, RenderHead(cfg), windows, "cpu", progress=False, deadline=time.time() - 1)
    assert fit["stopped"] == "deadline" and fit["steps"] == 1  # one step, then the deadline is seen
    assert [s for s, _ in fit["val"]] == [0, 1]


def test_training_rays_are_drawn_per_horizon(gen):
    """90 rays per horizon in the paper: here 4 from each of the sweeps nearest 0.6 s and 1.8 s, none other."""
    sample = wall_window(gen, n_rays=120)  # future sweeps 1..5 at 0.6 s spacing
    cfg = RendererConfig.preset("small", rays_per_sweep=4)
    rays = ray_training._pick_rays(sample, 0, cfg, "cpu", np.random.default_rng(0), (0.6, 1.8), 0.1)
    assert sorted(rays["sweep"].tolist()) == [1] * 4 + [3] * 4


def test_select_horizons_nearest_sweep_within_half_a_period(gen):
    rays = data_rays.future_rays(wall_window(gen), "cpu")
    assert data_rays.select_horizons(rays, (0.6, 3.0), 0.1, "w") == {"0.6s": 1, "3.0s": 5}
    # Sweeps start at 0.6 s spacing: 0.64 s is within 0.05 s of the first, 0.9 s of none.
    assert data_rays.select_horizons(rays, (0.64,), 0.1, "w") == {"0.6s": 1}
    with pytest.raises(ValueError, match="window 7: no future sweep within half a sweep period .* of horizon 0.9 s"):
        data_rays.select_horizons(rays, (0.9,), 0.1, "window 7")


def test_oracle_reads_the_first_occupied_sample(gen):
    """The oracle marches the exact occupancy block by block; it equals querying every sample at once."""
    cfg = RendererConfig.preset("small")
    rays = data_rays.future_rays(wall_window(gen, n_rays=30), "cpu")
    rays["directions"][0] = torch.tensor([-1.0, 0.0, 0.0])  # away from the wall: never hits

    def wall(index, q):
        assert index == 3
        return q[:, 0] > WALL_X

    depth = baselines.OracleOccupancy(wall, cfg, block=7)({"meta": {"index": 3}}, rays)
    q = ray_queries(rays["origins"].double(), rays["directions"].double(), rays["times"].double(), cfg)
    hit = q[..., 0] > WALL_X
    expected = torch.where(hit.any(dim=1), hit.double().argmax(dim=1) * cfg.step, torch.tensor(cfg.max_depth))
    torch.testing.assert_close(depth, expected.float())
    assert depth[0] == pytest.approx(cfg.max_depth)


def test_oracle_depths_are_cached_per_window_and_rays(gen, tmp_path):
    """A window's oracle depths are marched once into cache_dir and read back for the same rays; other rays,
    another renderer spacing or a damaged file are marched again."""
    cfg = RendererConfig.preset("small")
    rays = data_rays.future_rays(wall_window(gen, n_rays=30), "cpu")
    queried = []

    def wall(index, q):
        queried.append(q.shape[0])
        return q[:, 0] > WALL_X

    oracle = baselines.OracleOccupancy(wall, cfg, block=7, cache_dir=tmp_path / "oracle")
    first = oracle({"meta": {"index": 3}}, rays)
    assert queried and oracle.reused == 0
    files = list((tmp_path / "oracle").glob("window_3_*.npy"))
    assert len(files) == 1
    queried.clear()
    again = baselines.OracleOccupancy(wall, cfg, block=7, cache_dir=tmp_path / "oracle")({"meta": {"index": 3}}, rays)
    assert queried == [] and torch.equal(again, first)
    ulp = {**rays, **{k: torch.nextafter(rays[k], torch.full_like(rays[k], 2.0)) for k in ("origins", "directions")}}
    oracle({"meta": {"index": 3}}, ulp)  # geometry worked out by another numpy or device: the same rays
    assert queried == [] and oracle.reused == 1
    baselines.OracleOccupancy(wall, cfg, cache_dir=tmp_path / "oracle", data_key="other data")(
        {"meta": {"index": 3}}, rays)
    assert queried  # another data config or split: marched again
    queried.clear()
    fewer = {k: v[:20] for k, v in rays.items()}
    torch.testing.assert_close(oracle({"meta": {"index": 3}}, fewer), first[:20])
    assert queried and len(list((tmp_path / "oracle").glob("*.npy"))) == 3  # the other data_key's too
    coarse = RendererConfig.preset("small", step=0.4)
    queried.clear()
    baselines.OracleOccupancy(wall, coarse, cache_dir=tmp_path / "oracle")({"meta": {"index": 3}}, rays)
    assert queried
    files[0].write_bytes(b"not an array")
    queried.clear()
    repaired = oracle({"meta": {"index": 3}}, rays)
    assert queried and torch.equal(repaired, first)
    assert not list((tmp_path / "oracle").glob("*.partial.npy"))


def test_uno_readouts_decode_once_for_every_row(gen):
    world = WallWorld()
    cfg = RendererConfig.preset("small", chunk_rays=8)
    head = RenderHead(cfg).eval()
    rays = data_rays.future_rays(wall_window(gen, n_rays=30), "cpu")
    sample = {"points": torch.zeros(1, 4)}
    rows = baselines.UnOReadouts(world, head, (0.5, 0.9))(sample, rays)
    decodes = len(world.decoded)
    assert set(rows) == {"UnO", "UnO, threshold 0.5", "UnO, threshold 0.9"} and decodes == math.ceil(25 / 8)
    torch.testing.assert_close(rows["UnO"], baselines.LearnedRendering(world, head)(sample, rays))
    torch.testing.assert_close(rows["UnO, threshold 0.9"], baselines.ThresholdRendering(world, cfg, 0.9)(sample, rays))


def test_window_stream_is_seeded_and_the_same_with_workers(gen):
    windows = [wall_window(gen, n_rays=12) for _ in range(5)]
    here = list(ray_training.window_stream(windows, [1, 3, 4], 6, seed=3))
    there = list(ray_training.window_stream(windows, [1, 3, 4], 6, seed=3, workers=1))
    assert [i for i, _ in here] == [i for i, _ in there] and {i for i, _ in here} <= {1, 3, 4}
    for (i, a), (_, b) in zip(here, there):
        assert torch.equal(a["rays_point"], windows[i]["rays_point"]) and torch.equal(b["rays_point"], a["rays_point"])


def test_readouts_of_a_real_model_on_device(device, gen):
    """The small UnO read out on ``device`` (bf16 autocast on CUDA): one decode gives the rows the separate
    methods give there, and the learned depth is the float32 CPU one up to bf16 rounding."""
    from uno.model import ModelConfig, UnO

    torch.manual_seed(0)
    model = UnO(ModelConfig.preset("small")).eval()
    cfg = RendererConfig.preset("small", chunk_rays=16)
    head = RenderHead(cfg).eval()
    sample = {"points": (torch.rand(2000, 4, generator=gen) - 0.5) * torch.tensor([40.0, 40.0, 4.0, 1.0])}
    rays = data_rays.future_rays(wall_window(gen, n_rays=60), "cpu")
    cpu = baselines.UnOReadouts(model, head, (0.5,))(sample, rays)
    model.to(device)
    head.to(device)
    on = {k: v.to(device) for k, v in rays.items()}
    rows = baselines.UnOReadouts(model, head, (0.5,))(sample, on)
    torch.testing.assert_close(rows["UnO"], baselines.LearnedRendering(model, head)(sample, on))
    torch.testing.assert_close(rows["UnO, threshold 0.5"], baselines.ThresholdRendering(model, cfg, 0.5)(sample, on))
    torch.testing.assert_close(rows["UnO"].cpu(), cpu["UnO"], atol=0.5, rtol=0.05)


def test_renderers_trained_together_load_each_window_once(gen):
    """Two heads trained together see the same windows and rays as each alone: the same weights, and each
    window is loaded once for both."""
    world = WallWorld()
    cfg = RendererConfig.preset("small", n_points=64, width=16, conv_channels=(16, 8, 8), rays_per_sweep=4,
                                eval_every=3, patience=5, max_steps=6)

    class Counted(list):
        loads = 0

        def __getitem__(self, i):
            Counted.loads += 1
            return list.__getitem__(self, i)

    windows = Counted(wall_window(gen, n_rays=30) for _ in range(4))
    torch.manual_seed(0)
    alone = RenderHead(cfg)
    a, b = RenderHead(cfg), RenderHead(cfg)
    a.load_state_dict(alone.state_dict())
    b.load_state_dict(alone.state_dict())
    split = ([0, 1, 2], [3])
    ray_training.fit_renderer(world, alone, windows, "cpu", split=split, progress=False)
    Counted.loads = 0
    fits = ray_training.fit_renderers({"a": (world, a), "b": (world, b)}, windows, "cpu", split=split,
                                      progress=False)
    assert Counted.loads == 1 + 6  # the validation window, then one window per step
    assert fits["a"]["steps"] == fits["b"]["steps"] == 6
    for head in (a, b):
        for (k, v), w in zip(head.state_dict().items(), alone.state_dict().values()):
            torch.testing.assert_close(v, w, msg=k)
