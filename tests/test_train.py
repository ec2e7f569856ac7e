"""Configs and overrides, the paper's schedule, the BCE objective, checkpoint files."""

import argparse
import math

import pytest
import torch

from uno.loading.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from uno.loading.config import load_config, preset_names
from uno.train import class_hits, lr_at, make_optimizer, make_scheduler, occupancy_bce
from uno.loading.config import OptimSection

from _train_standin import make_trainer, tiny_config


# --- configs --------------------------------------------------------------------------------

def test_shipped_configs_exist_and_paper_has_the_papers_numbers():
    assert {"paper", "small"} <= set(preset_names())
    cfg = load_config("paper")
    o = cfg.optim
    assert (o.lr, o.warmup_start_lr, o.warmup_steps, o.total_steps, o.weight_decay) == \
        (8e-4, 8e-5, 1000, 50_000, 1e-4)
    assert (cfg.loss.n_pos, cfg.loss.n_neg, cfg.loss.mode) == (900_000, 900_000, "balanced")
    assert cfg.model.preset == "paper" and cfg.data.batch_size == 1


def test_small_preset_keeps_the_papers_warmup_fraction():
    o = load_config("small").optim
    assert o.warmup_steps / o.total_steps == pytest.approx(1000 / 50_000, rel=0.5)
    assert o.lr == 8e-4 and o.warmup_start_lr == 8e-5


def test_overrides_set_nested_keys_with_yaml_types():
    cfg = load_config("small", ["optim.lr=1e-3", "run.progress=false", "optim.betas=[0.8, 0.9]",
                                "model.overrides.feature_dim=32", "loss.n_pos=10", "optim.grad_clip=2"])
    assert cfg.optim.lr == 1e-3 and isinstance(cfg.optim.lr, float)
    assert cfg.run.progress is False
    assert cfg.optim.betas == [0.8, 0.9]
    assert cfg.model.overrides == {"feature_dim": 32}
    assert cfg.loss.n_pos == 10
    assert cfg.optim.grad_clip == 2.0 and isinstance(cfg.optim.grad_clip, float)


def test_config_from_a_yaml_path(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("optim:\n  total_steps: 77\n  warmup_steps: 7\nrun:\n  seed: 5\n")
    cfg = load_config(path, ["run.seed=6"])
    assert (cfg.optim.total_steps, cfg.run.seed, cfg.optim.lr) == (77, 6, 8e-4)


@pytest.mark.parametrize("override, message", [
    ("optim.learning_rate=1", "unknown keys ['learning_rate']"),
    ("optimizer.lr=1", "unknown keys ['optimizer']"),
    ("optim.total_steps=many", "'optim.total_steps' must be int"),
    ("optim.total_steps=true", "'optim.total_steps' must be int"),
    ("loss.mode=sometimes", "'loss.mode' must be one of"),
    ("optim.nonfinite=ignore", "'optim.nonfinite' must be one of"),
    ("optim.accumulation=0", "'optim.accumulation' must be >= 1"),
    ("data.batch_size=0", "'data.batch_size' must be >= 1"),
    ("optim.lr", "must look like 'section.key=value'"),
    ("optim..lr=1", "must look like 'section.key=value'"),
    ("optim.lr.x=1", "'lr' is a value, not a section"),
])
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_config("small", [override])


def test_unknown_config_name_and_missing_file(tmp_path):
    with pytest.raises(ValueError, match="unknown config 'nope'"):
        load_config("nope")
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        load_config(tmp_path / "missing.yaml")


# --- schedule -------------------------------------------------------------------------------

PAPER = OptimSection()


@pytest.mark.parametrize("step, lr", [
    (0, 8e-5),                          # warm-up starts at 8e-5
    (500, 8e-5 + 0.5 * (8e-4 - 8e-5)),  # linear
    (1000, 8e-4),                       # peak at the end of the warm-up
    (25_500, 4e-4),                     # half-way through the cosine
    (50_000, 0.0),                      # zero at 50k
])
def test_schedule_values_at_key_steps(step, lr):
    assert lr_at(step, PAPER) == pytest.approx(lr, abs=1e-12)


def test_scheduler_drives_adamw_through_the_schedule():
    model = torch.nn.Linear(2, 1)
    opt = make_optimizer(model, PAPER)
    sched = make_scheduler(opt, PAPER)
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["weight_decay"] == 1e-4
    seen = {}
    for step in range(1201):
        seen[step] = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
    assert seen[0] == pytest.approx(8e-5) and seen[1000] == pytest.approx(8e-4)
    cosine_1200 = 0.5 * 8e-4 * (1 + math.cos(math.pi * 200 / 49_000))
    assert seen[1200] == pytest.approx(cosine_1200, rel=1e-9)


def test_config_rejects_warmup_longer_than_the_run_when_read():
    with pytest.raises(ValueError, match=r"optim.warmup_steps must be in \[0, optim.total_steps\), got 10 and 10"):
        OptimSection(warmup_steps=10, total_steps=10)
    with pytest.raises(ValueError, match="got 22 and 20"):  # before any synthetic log is built
        load_config("small", ["optim.total_steps=20"])


# --- objective ------------------------------------------------------------------------------

def test_bce_is_the_papers_mean_over_queries(gen):
    logits = torch.randn(3, 50, generator=gen, dtype=torch.float64) * 3
    labels = torch.rand(3, 50, generator=gen) < 0.5
    f = torch.sigmoid(logits)
    expected = -(torch.log(1 - f[~labels]).sum() + torch.log(f[labels]).sum()) / labels.numel()
    assert occupancy_bce(logits, labels).item() == pytest.approx(expected.item(), rel=1e-6)


def test_bce_rejects_mismatched_labels():
    with pytest.raises(ValueError, match="'labels'"):
        occupancy_bce(torch.zeros(2, 3), torch.zeros(2, 4, dtype=torch.bool))


def test_class_hits_counts_right_predictions(gen):
    logits = torch.randn(2, 40, generator=gen)
    labels = torch.rand(2, 40, generator=gen) < 0.3
    hits = class_hits(logits, labels)
    pos_right = sum(1 for l, y in zip(logits.flatten(), labels.flatten()) if y and l > 0)
    neg_right = sum(1 for l, y in zip(logits.flatten(), labels.flatten()) if not y and l <= 0)
    assert hits.tolist() == [[pos_right, int(labels.sum())], [neg_right, int((~labels).sum())]]


# --- checkpoint files -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def checkpoint_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt")
    make_trainer(tiny_config(out, 4)).fit()
    return out / "checkpoint.pt"


def test_checkpoint_round_trip_holds_the_resume_state(checkpoint_file):
    state = load_checkpoint(checkpoint_file)
    assert state["step"] == 4 and state["sampler"]["next_step"] == 4
    assert set(state["model"]) == set(make_trainer(tiny_config(checkpoint_file.parent)).model.state_dict())
    assert state["config"]["optim"]["total_steps"] == 4
    assert len(state["rng"]) == 1 and isinstance(state["rng"][0]["torch"], torch.Tensor)


def test_truncated_checkpoint_is_a_clear_error(checkpoint_file, tmp_path):
    data = checkpoint_file.read_bytes()
    for size in (0, 100, len(data) // 2, len(data) - 10):
        cut = tmp_path / f"cut{size}.pt"
        cut.write_bytes(data[:size])
        with pytest.raises(CheckpointError, match="truncated or corrupt"):
            load_checkpoint(cut)


def test_foreign_checkpoints_are_clear_errors(tmp_path):
    bare = tmp_path / "bare.pt"
    torch.save({"weight": torch.ones(3)}, bare)
    with pytest.raises(CheckpointError, match="not a uno training checkpoint"):
        load_checkpoint(bare)

    pickled = tmp_path / "object.pt"
    torch.save({"format": "uno-train-checkpoint", "args": argparse.Namespace(lr=1.0)}, pickled)
    with pytest.raises(CheckpointError, match="not tensors or plain containers"):
        load_checkpoint(pickled)

    noise = tmp_path / "noise.pt"
    noise.write_bytes(torch.randint(0, 256, (4096,), dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(noise)

    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_of_another_version_or_missing_entries(checkpoint_file, tmp_path):
    state = torch.load(checkpoint_file, weights_only=True)
    old = tmp_path / "old.pt"
    torch.save({**state, "version": 0}, old)
    with pytest.raises(CheckpointError, match="format version 0"):
        load_checkpoint(old)
    partial = tmp_path / "partial.pt"
    torch.save({k: v for k, v in state.items() if k != "optimizer"}, partial)
    with pytest.raises(CheckpointError, match=r"lacks the entries \['optimizer'\]"):
        load_checkpoint(partial)


def test_save_is_atomic_and_leaves_no_temp_files(checkpoint_file, tmp_path):
    state = load_checkpoint(checkpoint_file)
    target = tmp_path / "c.pt"
    save_checkpoint(target, state)
    before = target.read_bytes()

    def fail(*args, **kwargs):
        raise OSError("disk full")

    original = torch.save
    torch.save = fail
    try:
        with pytest.raises(OSError, match="disk full"):
            save_checkpoint(target, {**state, "step": 99})
    finally:
        torch.save = original
    assert target.read_bytes() == before  # the old checkpoint survives a failed write
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]
    with pytest.raises(ValueError, match="lacks keys"):
        save_checkpoint(target, {"model": {}})


def test_resume_with_another_batch_is_refused(checkpoint_file):
    cfg = tiny_config(checkpoint_file.parent, 4, "data.batch_size=3")
    with pytest.raises(CheckpointError, match="data order would not continue"):
        make_trainer(cfg, resume=True)


# --- from a config to a model and back ------------------------------------------------------

def test_replace_nested_descends_into_dataclasses():
    from dataclasses import dataclass, field

    from uno.registry import replace_nested

    @dataclass
    class Inner:
        a: int = 1
        b: float = 2.0

    @dataclass
    class Outer:
        inner: Inner = field(default_factory=Inner)
        c: str = "x"

    got = replace_nested(Outer(), {"inner": {"b": 5.0}, "c": "y"})
    assert got == Outer(Inner(1, 5.0), "y")
    with pytest.raises(ValueError, match="Inner has no field 'z'"):
        replace_nested(Outer(), {"inner": {"z": 1}})


def test_load_model_rebuilds_the_checkpointed_model(tmp_path, gen):
    from uno.loading.build import build_model
    from uno.loading.models import load_model

    cfg = load_config("small", ["model.overrides.features=16", "model.overrides.msda_heads=4"])
    model = build_model(cfg.model)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen))
    save_checkpoint(tmp_path / "c.pt", {"model": model.state_dict(), "optimizer": {}, "scheduler": {},
                                        "step": 3, "sampler": {}, "rng": [], "config": cfg.to_dict()})
    loaded = load_model(tmp_path / "c.pt")
    assert loaded.cfg.features == 16 and not loaded.training
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name


def test_rays_leaving_the_roi_end_at_its_edge_and_lose_their_positive(gen):
    from uno.data.rays import clip_rays_to_roi

    roi = ((-16.0, 24.0), (-20.0, 20.0))
    origins = torch.tensor([[0.0, 0.0, 1.6], [0.0, 0.0, 1.6], [1.0, 2.0, 1.5], [0.0, 0.0, 1.6]])
    points = torch.tensor([[10.0, 5.0, 0.0],     # inside: unchanged
                           [48.0, 0.0, -1.6],    # leaves through x = 24 half-way
                           [-19.0, -38.0, 1.5],  # leaves through y = -20 (u = 0.55) before x = -16 (0.85)
                           [0.0, 30.0, 1.6]])    # straight along +y, parallel to the x slabs
    starts, clipped, pos = clip_rays_to_roi(origins, points, torch.ones(4, dtype=torch.bool), roi)
    expected = torch.tensor([[10.0, 5.0, 0.0], [24.0, 0.0, 0.0], [1 - 0.55 * 20, -20.0, 1.5],
                             [0.0, 20.0, 1.6]])
    torch.testing.assert_close(clipped, expected)
    assert torch.equal(starts, origins)
    assert pos.tolist() == [True, False, False, False]
    inside = torch.rand(50, 3, generator=gen) * 10 - 5
    starts, same, pos_in = clip_rays_to_roi(torch.rand(50, 3, generator=gen), inside,
                                            torch.ones(50, dtype=torch.bool), roi)
    assert torch.equal(same, inside) and pos_in.all()


def test_rays_from_a_sensor_outside_the_roi_start_at_its_edge():
    from uno.data.rays import clip_rays_to_roi

    # Within 3 s the ego drives out of a small ROI: its future rays start beyond x = 24.
    roi = ((-16.0, 24.0), (-20.0, 20.0))
    origins = torch.tensor([[30.0, 0.0, 1.6], [30.0, 0.0, 1.6], [30.0, 0.0, 1.6], [30.0, 0.0, 1.6]])
    points = torch.tensor([[10.0, 4.0, 0.0],    # enters through x = 24 (u = 0.3), return inside
                           [-30.0, 0.0, 1.6],   # crosses the whole ROI: x = 24 (u = 0.1) to -16 (0.766..)
                           [50.0, 0.0, 0.0],    # looks forward, away from the ROI
                           [26.0, 30.0, 1.6]])  # sideways, never inside
    pos = torch.ones(4, dtype=torch.bool)
    starts, ends, pos = clip_rays_to_roi(origins, points, pos, roi)
    torch.testing.assert_close(starts[:2], torch.tensor([[24.0, 1.2, 1.12], [24.0, 0.0, 1.6]]))
    torch.testing.assert_close(ends[:2], torch.tensor([[10.0, 4.0, 0.0], [-16.0, 0.0, 1.6]]))
    assert torch.equal(starts[2:], ends[2:])  # zero length: the sampler never draws them
    assert pos.tolist() == [True, False, False, False]


def _window_rays(gen, rays: int, points: int) -> dict:
    """A window dict of random rays from about the sensor, many leaving the small ROI, some parallel to its
    slabs (a zero x or y step), some of zero length."""
    origins = torch.randn(rays, 3, generator=gen) * 2
    points_ = origins + torch.randn(rays, 3, generator=gen) * 20
    points_[::7, 0] = origins[::7, 0]
    points_[::11, 1] = origins[::11, 1]
    points_[::13] = origins[::13]
    pos = torch.rand(rays, generator=gen) < 0.6
    return {"points": torch.randn(points, 4, generator=gen) * 10, "rays_origin": origins, "rays_point": points_,
            "rays_time": torch.rand(rays, generator=gen) * 3, "rays_pos_mask": pos,
            "rays_neg_mask": torch.ones(rays, dtype=torch.bool)}


def _clip_reference(origins, points, pos_mask, roi):
    """clip_rays_to_roi as first written: bounds made on the device, one window at a time."""
    lo = torch.tensor([roi[0][0], roi[1][0]], dtype=points.dtype, device=points.device)
    hi = torch.tensor([roi[0][1], roi[1][1]], dtype=points.dtype, device=points.device)
    o, d = origins[:, :2], points[:, :2] - origins[:, :2]
    inside = (o >= lo) & (o < hi)
    safe = torch.where(d != 0, d, torch.ones_like(d))
    to_lo, to_hi = (lo - o) / safe, (hi - o) / safe
    inf = torch.full_like(d, float("inf"))
    enter = torch.where(d != 0, torch.minimum(to_lo, to_hi), torch.where(inside, -inf, inf))
    leave = torch.where(d != 0, torch.maximum(to_lo, to_hi), torch.where(inside, inf, -inf))
    u_in = enter.amax(dim=1).clamp(min=0.0)
    u_out_raw = leave.amin(dim=1)
    u_out = torch.maximum(u_out_raw.clamp(max=1.0), u_in.clamp(max=1.0))
    u_in = u_in.clamp(max=1.0)
    ray = points - origins
    return (torch.where((u_in == 0)[:, None], origins, origins + u_in[:, None] * ray),
            torch.where((u_out == 1)[:, None], points, origins + u_out[:, None] * ray),
            pos_mask & (u_out_raw >= 1.0) & (u_in < 1.0))


@pytest.mark.parametrize("mode", ["balanced", "unbalanced"])
def test_pseudo_label_batch_is_the_per_window_clip_and_draw(gen, device, mode):
    """The batch clips all windows' rays at once; the result is bit for bit the per-window clip and draw."""
    from uno.data import pseudo_labels
    from uno.data.pseudo_labels import RAY_KEYS
    from uno.train.build import PseudoLabelBatch
    from uno.loading.config import LossSection

    roi = ((-16.0, 24.0), (-20.0, 20.0))
    loss = LossSection(mode=mode, n_pos=300, n_neg=500)
    samples = [_window_rays(gen, 4000, 900), _window_rays(gen, 2500, 700)]
    seeds = [123456789, 42]
    inputs, labels = PseudoLabelBatch(loss, roi)(samples, seeds, torch.device(device))
    queries, expected_labels = [], []
    for sample, seed in zip(samples, seeds):
        rays = {k: sample[k].to(device) for k in RAY_KEYS}
        rays["rays_origin"], rays["rays_point"], rays["rays_pos_mask"] = _clip_reference(
            rays["rays_origin"], rays["rays_point"], rays["rays_pos_mask"], roi)
        q, y = pseudo_labels(rays, loss.n_pos, loss.n_neg, delta=loss.delta, seed=seed, mode=mode)
        queries.append(q[0])
        expected_labels.append(y[0])
    assert torch.equal(inputs["queries"], torch.stack(queries))
    assert torch.equal(labels, torch.stack(expected_labels))
    assert torch.equal(inputs["points"], torch.cat([s["points"] for s in samples]).to(device))
    assert inputs["points_batch"].tolist() == [0] * 900 + [1] * 700 and inputs["batch_size"] == 2
