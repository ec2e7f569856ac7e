"""``uno eval-recall`` end to end on tiny quickly trained checkpoints (UnO small and the 4D-Occ-style
model) on the synthetic held-out logs and on the real AV2 sample; the 4D-Occ-style model's parts
(voxelized input, the nearest output time, rendering, its objective in the trainer)."""

import dataclasses
import json

import pytest
import torch

from uno.cli import main
from uno.model.occ4d import Occ4D, Occ4DConfig
from uno.loading.config import load_config
from uno.train.build import build_trainer

from conftest import AV2_SAMPLE, needs_av2_sample

TINY = ["optim.total_steps=1", "optim.warmup_steps=0", "loss.n_pos=256", "loss.n_neg=256",
        "run.progress=false", "run.checkpoint_every=1", "data.options.logs=1",
        "data.options.world.duration_s=5.0", "data.num_workers=0"]
# The eval's grid for CPU tests: 16 m x 16 m (inside the small UnO's ROI) at 0.8 m.
GRID = ["--extent", "16", "--voxel", "0.8", "--z-range", "0", "2.4"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    out = tmp_path_factory.mktemp("recall")
    build_trainer(load_config("small", TINY + [f"run.out_dir={out / 'uno'}"])).fit()
    build_trainer(load_config("4docc_small", TINY + ["model.overrides.rays_per_window=256",
                                                     f"run.out_dir={out / '4docc'}"])).fit()
    return {"UnO": out / "uno" / "checkpoint.pt", "4D-Occ": out / "4docc" / "checkpoint.pt"}


def test_eval_recall_on_the_synthetic_held_out_logs(checkpoints, tmp_path, capsys):
    main(["eval-recall", "--checkpoint", f"UnO={checkpoints['UnO']}", "--checkpoint",
          f"4D-Occ={checkpoints['4D-Occ']}", "--out", str(tmp_path), "--windows", "1", "--held-out-seed", "20500",
          *GRID, *TINY])
    doc = json.loads((tmp_path / "recall.json").read_text())
    assert doc["split"].startswith("synthetic held-out logs (seeds 20500+); 1 windows spread over the "
                                   "non-overlapping ones (quick option --windows 1): 1 of")
    assert doc["bootstrap"]["windows"] == 1 and doc["bootstrap"]["reference"] == "UnO"
    assert set(doc["methods"]) == {"UnO", "4D-Occ"}
    assert doc["points"]["positives"] > 0 and doc["points"]["negatives"] > doc["points"]["positives"]
    for m in doc["methods"].values():
        assert m["classes"] and all(0 <= c["recall"] <= 1 for c in m["classes"].values())
        assert (m["threshold"] is not None) == m["reached"]
    md = (tmp_path / "recall.md").read_text()
    assert "| method | threshold | precision | recall | 95% interval | difference to UnO [95%] |" in md
    assert "| 4D-Occ |" in md and "paired bootstrap over the 1 windows" in md
    assert (tmp_path / "recall_per_class.png").stat().st_size > 5000
    assert "Geometric 4D occupancy" in capsys.readouterr().out


@needs_av2_sample
def test_eval_recall_runs_on_a_real_dataset_root(tmp_path):
    """The sample log has two sweeps 0.1 s apart: one window, evaluated at t = 0.1 s."""
    root = AV2_SAMPLE
    av2 = TINY[:-3] + ["data.num_workers=0", "data.dataset=av2", f"data.root={root}", "data.batch_size=1",
                       "data.options={window: {history: 1, interval_s: 0.1, horizon_s: 0.1}}"]
    build_trainer(load_config("small", av2 + [f"run.out_dir={tmp_path / 'uno'}"])).fit()
    main(["eval-recall", "--checkpoint", f"UnO={tmp_path / 'uno' / 'checkpoint.pt'}", "--out",
          str(tmp_path / "eval"), "--eval-root", str(root), "--times", "0.1", *GRID, *av2])
    doc = json.loads((tmp_path / "eval" / "recall.json").read_text())
    assert doc["split"] == (f"av2 at {root}; every window whose span does not overlap another's (one per log): "
                            "1 of 1 windows")
    assert doc["points"]["positives"] > 0
    assert all(name.isupper() for name in doc["methods"]["UnO"]["classes"])  # AV2 categories


def test_checkpoint_argument_must_be_name_equals_path(tmp_path, capsys):
    with pytest.raises(SystemExit) as failed:
        main(["eval-recall", "--checkpoint", "just/a/path.pt", "--out", str(tmp_path)])
    assert failed.value.code == 2 and "must be NAME=PATH" in capsys.readouterr().err


# --------------------------------------------------------------------------- the 4D-Occ-style model

CFG = Occ4DConfig.preset("small", x_range=(-4.0, 4.0), y_range=(-4.0, 4.0), z_range=(0.0, 2.0),
                         voxel_size=0.5, widths=(4, 8), max_depth=8.0, render_step=0.5, history=2,
                         times=(0.5, 1.0))


def test_voxelized_input_stacks_sweeps_newest_first():
    model = Occ4D(CFG)
    points = torch.tensor([[0.1, 0.1, 0.1, 0.0], [-3.9, 3.9, 1.9, -0.3], [0.1, 0.1, 0.1, -0.6],
                           [2.2, -1.1, 0.7, 0.0], [9.0, 0.0, 0.0, 0.0]])
    batch = torch.tensor([0, 0, 0, 1, 1])
    grid = model.voxelize(points, batch, 2).view(2, 2, 4, 16, 16)  # [B, H, nz, ny, nx]
    assert grid.sum() == 3  # the third sweep of window 0 and the point outside are left out
    assert grid[0, 0, 0, 8, 8] == 1 and grid[0, 1, 3, 15, 0] == 1 and grid[1, 0, 1, 5, 12] == 1


def test_decode_reads_the_cell_at_the_nearest_output_time():
    model = Occ4D(CFG)
    grid = torch.randn(1, 2, 4, 16, 16)
    queries = torch.tensor([[[0.1, 0.1, 0.1, 0.6], [0.1, 0.1, 0.1, 0.9], [5.0, 0.0, 0.0, 0.5]]])
    logits = model.decode(grid, queries)
    assert logits[0, 0] == grid[0, 0, 0, 8, 8] and logits[0, 1] == grid[0, 1, 0, 8, 8]
    assert logits[0, 2] == -30.0


def test_render_of_a_wall_gives_its_depth_and_empty_space_the_range():
    model = Occ4D(CFG)
    grid = torch.full((1, 2, 4, 16, 16), -30.0)
    grid[0, 1, :, :, 12] = 30.0  # a wall at x in [2, 2.5) in output time 1 only
    rays = torch.tensor([[[-3.0, 0.2, 1.0, 1.0, 0.0, 0.0, 1.0], [-3.0, 0.2, 1.0, 1.0, 0.0, 0.0, 0.0]]])
    depth = model.render(grid, rays)
    # Samples every 0.5 m from x = -3: the first inside the wall is at 5.0 m (x = 2.0).
    assert depth[0, 0].item() == pytest.approx(5.0, abs=1e-4)
    assert depth[0, 1].item() == pytest.approx(8.0, abs=1e-4)  # no wall at time 0: escapes


def test_training_objective_is_the_mean_l1_depth_error():
    depth = torch.tensor([[1.0, 4.0]], requires_grad=True)
    loss, hits = Occ4D.training_objective(depth, torch.tensor([[1.5, 1.0]]))
    assert loss.item() == pytest.approx(1.75)
    assert hits.tolist() == [[1.0, 2.0], [0.0, 0.0]]
    loss.backward()
    assert depth.grad.tolist() == [[-0.5, 0.5]]


def test_a_square_outside_the_model_region_names_extent():
    from uno.eval.recall import RecallConfig
    from uno.jobs.recall import check_roi
    from uno.eval.visibility import EvalGrid

    check_roi("m", CFG, RecallConfig(grid=EvalGrid(extent=8.0, voxel=0.5)))
    with pytest.raises(ValueError, match=r"argument 'extent'.*checkpoint 'm''s region x \(-4.0, 4.0\)"):
        check_roi("m", CFG, RecallConfig(grid=EvalGrid(extent=9.0, voxel=0.5)))


def test_the_trainer_minimises_the_models_own_objective(tmp_path):
    """With a model that has a training_objective, a trainer step's loss is that objective (the L1
    depth error of the rendered rays), not UnO's BCE."""
    from uno.loading.config import TrainConfig, from_dict
    from uno.train.occ4d_batch import RenderRayBatch
    from uno.train.trainer import Trainer, mix_seed

    cfg = from_dict(TrainConfig, {"model": {"architecture": "4docc"}, "data": {"batch_size": 1},
                                  "optim": {"total_steps": 2, "warmup_steps": 0},
                                  "run": {"out_dir": str(tmp_path), "progress": False, "device": "cpu"}}, "")
    gen = torch.Generator().manual_seed(0)
    window = {"points": torch.cat([6 * torch.rand(50, 3, generator=gen) - 3, torch.zeros(50, 1)], 1),
              "rays_origin": torch.zeros(40, 3), "rays_point": 6 * torch.rand(40, 3, generator=gen) - 3,
              "rays_time": torch.full((40,), 0.5), "rays_pos_mask": torch.ones(40, dtype=torch.bool),
              "rays_neg_mask": torch.ones(40, dtype=torch.bool), "rays_sweep": torch.ones(40, dtype=torch.int64),
              "meta": {"index": 0}}
    window["rays_point"][:, 2] = window["rays_point"][:, 2].abs() * 0.6  # inside z in [0, 2)
    torch.manual_seed(0)
    model = Occ4D(dataclasses.replace(CFG, rays_per_window=32))
    make_batch = RenderRayBatch(model.cfg)
    inputs, labels = make_batch([window], [mix_seed(cfg.run.seed, 0, 0)], torch.device("cpu"))
    with torch.no_grad():
        expected, _ = Occ4D.training_objective(
            model(inputs["points"], inputs["points_batch"], 1, inputs["queries"]), labels)
    trainer = Trainer(cfg, model, [window], make_batch)
    loss, hits = trainer.train_step([window], 0)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert expected.item() > 1.0  # metres of depth error at initialisation, not a BCE
    assert hits[0, 1] == 32 and hits[1].tolist() == [0.0, 0.0]
