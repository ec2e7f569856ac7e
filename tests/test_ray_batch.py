"""The ray-objective world models (Depth- and Free-Space-Rendering) trained by ``uno train``'s trainer
(``loss.mode``): the batch holds real future rays of each horizon's sweep, and the trainer's loss equals the
ray objective computed the benchmark's way (``logits_along_rays``: only the ROI's samples decoded)."""

import pytest
import torch

from uno.data.windows import EVAL_HORIZONS_S
from uno.model.renderer import RendererConfig, logits_along_rays, ray_objective
from uno.loading.config import load_config
from uno.train.build import build_trainer

TINY = ["optim.total_steps=2", "optim.warmup_steps=0", "data.options.logs=1", "data.num_workers=0",
        "run.progress=false", "run.device=cpu"]  # the checks below run on the CPU


@pytest.fixture(scope="module", params=["depth_rendering", "free_space_rendering"])
def trainer(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param)
    return build_trainer(load_config("small", TINY + [f"loss.mode={request.param}", f"run.out_dir={out}"]))


def _rays_of(queries: torch.Tensor, step: float):
    """(origins, unit directions, times) of [R, N, 4] ray samples 0, step, 2 step, ..."""
    origins = queries[:, 0, :3]
    return origins, (queries[:, 1, :3] - origins) / step, queries[:, 0, 3]


def test_the_batch_holds_future_rays_of_each_horizons_sweep(trainer):
    rcfg = RendererConfig.preset("small")
    sample = trainer.dataset[3]
    inputs, labels = trainer.prepare([sample], 0).batches[0][0]
    R, N = labels["depth"].shape[1], rcfg.n_points
    horizons = EVAL_HORIZONS_S["synthetic"]
    assert R == rcfg.rays_per_sweep * len(horizons)
    assert inputs["queries"].shape == (1, R * N, 4) and labels["inside"].shape == (1, R, N)
    origins, directions, times = _rays_of(inputs["queries"][0].view(R, N, 4), rcfg.step)
    # Each picked ray is one of the window's future rays: same origin, and its return at the label's depth.
    future = sample["rays_sweep"] >= 1
    o, p, t = sample["rays_origin"][future], sample["rays_point"][future], sample["rays_time"][future]
    returns = origins + directions * labels["depth"][0][:, None]
    gap = torch.cdist(torch.cat([origins, returns], 1).double(), torch.cat([o, p], 1).double(),
                      compute_mode="donot_use_mm_for_euclid_dist").min(1)  # direct differences: no BLAS path
    assert gap.values.max() < 1e-3
    assert torch.allclose(times, t[gap.indices], atol=1e-6)
    # rays_per_sweep rays from the sweep nearest each horizon.
    sweeps = sample["rays_sweep"][future][gap.indices]
    counts = torch.unique(sweeps, return_counts=True)[1]
    assert len(counts) == len(horizons) and (counts == rcfg.rays_per_sweep).all()
    again, _ = trainer.prepare([sample], 0).batches[0][0]
    other, _ = trainer.prepare([sample], 1).batches[0][0]
    assert torch.equal(again["queries"], inputs["queries"]) and not torch.equal(other["queries"], inputs["queries"])


def test_the_trainers_loss_is_the_ray_objective_on_those_rays(trainer):
    rcfg = RendererConfig.preset("small")
    model = trainer.model.eval()
    sample = trainer.dataset[5]
    inputs, labels = trainer.prepare([sample], 0).batches[0][0]
    with torch.no_grad():
        loss, hits = trainer.objective(model(**inputs), labels)
        R = labels["depth"].shape[1]
        origins, directions, times = _rays_of(inputs["queries"][0].view(R, rcfg.n_points, 4), rcfg.step)
        z = model.encode(inputs["points"], inputs["points_batch"], 1)
        logits, inside = logits_along_rays(model, z, origins, directions, times, rcfg)
        expected = ray_objective(trainer.cfg.loss.mode, logits, inside, labels["depth"][0], rcfg)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    assert torch.equal(inside, labels["inside"][0]) and torch.equal(hits, torch.zeros(2, 2))


def test_uno_train_trains_and_resumes_a_ray_objective_world_model(trainer):
    trainer.model.train()
    trainer.fit()
    assert trainer.step == 2 and trainer.checkpoint_path.exists()
    cfg = trainer.cfg
    resumed = build_trainer(load_config("small", TINY + [f"loss.mode={cfg.loss.mode}", "optim.total_steps=3",
                                                         f"run.out_dir={cfg.run.out_dir}"]), resume=True)
    assert resumed.step == 2
    losses = resumed.fit()
    assert resumed.step == 3 and len(losses) == 1 and torch.isfinite(torch.tensor(losses)).all()


def test_the_bev_runs_pretrain_stage_trains_fsr_with_the_trainer(tmp_path):
    from uno.jobs.bev_results import pretrain
    from uno.loading.checkpoint import load_checkpoint

    path = pretrain("fsr", tmp_path, "small", ["optim.total_steps=1", "optim.warmup_steps=0", "data.options.logs=1",
                                              "data.num_workers=0", "run.progress=false"], None)
    state = load_checkpoint(path)
    assert state["step"] == 1 and state["config"]["loss"]["mode"] == "free_space_rendering"
