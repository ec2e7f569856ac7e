"""The BEV stage on the real Trainer: label budgets, early stopping and its exact resume, the commands
end to end on the small preset, and one clear error for each bad input."""

import json
import shutil

import numpy as np
import pytest
import torch

from uno.data import Av2Dataset, WindowConfig
from uno.data.bev_labels import BoxTracks, bev_labels, resolve_classes
from uno.loading.checkpoint import load_checkpoint, save_checkpoint
from uno.loading.build import build_model
from uno.loading.checkpoint import rng_state
from uno.loading.config import load_config
from uno.data.labelled import LabelledWindows, budget_indices
from uno.loading.finetune_config import BevSection, FinetuneConfig, load_finetune_config
from uno.train.bev.batch import BevQueryBatch, draw_queries
from uno.train.bev.early_stopping import EarlyStopping
from uno.train.bev.loop import finetune_overrides, run_finetune
from uno.train.trainer import Trainer, seed_everything

from conftest import AV2_SAMPLE, needs_av2_sample


def test_budgets_are_nested_fixed_by_the_seed_and_bounded():
    small = budget_indices(500, 10, seed=3)
    assert small == budget_indices(500, 100, seed=3)[:10] == budget_indices(500, 0, seed=3)[:10]
    assert len(set(budget_indices(500, 0, seed=3))) == 500
    assert small != budget_indices(500, 10, seed=4)
    with pytest.raises(ValueError, match="label budget 1000 is larger than the 500 labelled training frames"):
        budget_indices(500, 1000, seed=0)
    assert finetune_overrides("d", "all", True, None) == ["run.out_dir=d", "bev.labels=0", "bev.trainable=decoder"]
    for bad in ("0", "ten", "-1"):
        with pytest.raises(ValueError, match="--labels"):
            finetune_overrides("d", bad, False, None)


def test_shipped_configs_and_bad_values():
    for name in ("small", "medium", "paper"):
        cfg = load_finetune_config(name)
        assert cfg.model.preset == name and cfg.bev.classes == ["vehicle"]
    for name in ("medium", "paper"):  # the paper's 80 m x 80 m, on its main evaluation grid
        assert load_finetune_config(name).bev.region == 40.0 and load_finetune_config(name).bev.eval_grid == "main"
    with pytest.raises(ValueError, match="bev.head"):
        load_finetune_config("small", ["bev.head=mp4"])
    with pytest.raises(ValueError, match="trains from scratch"):
        load_finetune_config("small", ["bev.head=mp3", "bev.trainable=decoder"])
    with pytest.raises(ValueError, match="unknown keys"):
        load_finetune_config("small", ["bev.clases=[vehicle]"])


# --- a stand-in model on hand-made tracks: exact resume of training with early stopping ---------------

class TinyBev(torch.nn.Module):
    """Mean point feature + (x, y, t) -> MLP with dropout -> one logit per class; encode/decode like the
    real BEV models."""

    def __init__(self):
        super().__init__()
        self.points = torch.nn.Linear(4, 8)
        self.head = torch.nn.Sequential(torch.nn.Linear(11, 16), torch.nn.ReLU(), torch.nn.Dropout(0.1),
                                        torch.nn.Linear(16, 1))

    def encode(self, points, points_batch, batch_size):
        return torch.relu(self.points(points)).mean(0, keepdim=True).expand(batch_size, -1)

    def decode(self, z, queries):
        return self.head(torch.cat([z[:, None].expand(-1, queries.shape[1], -1), queries / 10], -1))

    def forward(self, points, points_batch, batch_size, queries):
        return self.decode(self.encode(points, points_batch, batch_size), queries)


def _samples(n):
    out = []
    for i in range(n):
        g = torch.Generator().manual_seed(i)
        pose = np.array([[2.0 * i - 5, 0.0, 0.3, 4.0, 2.0], [2.0 * i - 3, 1.0, 0.3, 4.0, 2.0]])
        tracks = BoxTracks(np.array([0.0, 3.0]), np.array([0, 1]), np.array([0, 0]), np.array([0, 0]), pose)
        out.append({"points": torch.rand(30, 4, generator=g), "bev_tracks": tracks})
    return out


def _trainer(out, resume=False, steps=12):
    cfg = FinetuneConfig(bev=BevSection(region=8.0, queries=256, patience=2, val_queries=512))
    cfg.run.out_dir, cfg.run.progress, cfg.run.checkpoint_every, cfg.run.log_every = str(out), False, 2, 2
    cfg.optim.total_steps, cfg.optim.warmup_steps, cfg.optim.lr = steps, 1, 3e-2
    cfg.data.batch_size = 2
    data = _samples(6)
    val = []
    for j, s in enumerate(_samples(3)):
        q = draw_queries(512, 8.0, 3.0, torch.Generator().manual_seed(j))
        val.append({"points": s["points"], "queries": q, "labels": bev_labels(s["bev_tracks"], q, 1)})
    seed_everything(0)
    stopper = EarlyStopping(val, cfg.bev.patience, 0.0)
    return Trainer(cfg, TinyBev(), data, BevQueryBatch(cfg.bev, 1), resume=resume, validator=stopper), stopper


def test_early_stopping_resumes_exactly(tmp_path):
    full, full_stop = _trainer(tmp_path / "full")
    full_losses = full.fit()
    cut, _ = _trainer(tmp_path / "cut")
    head = cut.fit(until_step=5)  # an extra checkpoint at step 5, where the validator does not check
    torch.manual_seed(999)
    again, again_stop = _trainer(tmp_path / "cut", resume=True)
    assert again.step == 5
    tail = again.fit()
    assert head + tail == full_losses
    assert again_stop.state_dict()["history"] == full_stop.state_dict()["history"]
    assert again_stop.best_step == full_stop.best_step
    for k, v in full_stop.best_model.items():
        assert torch.equal(v, again_stop.best_model[k]), k
    saved = load_checkpoint(tmp_path / "full" / "checkpoint.pt")["validator"]
    assert saved["best_step"] == full_stop.best_step and len(saved["history"]) == len(full_stop.history)


def test_early_stopping_stops_after_patience_and_keeps_the_best():
    stopper = EarlyStopping([], patience=2, min_delta=0.01)
    losses = iter([0.5, 0.4, 0.395, 0.41, 0.2])

    class Fake:
        cfg = FinetuneConfig()
        model = torch.nn.Linear(1, 1)

    fake = Fake()
    fake.cfg.run.checkpoint_every = 10
    stopper.loss = lambda trainer: next(losses)
    decisions = []
    for step in (10, 20, 30, 40, 50):
        fake.step = step
        decisions.append(stopper(fake, None))
    assert decisions == [False, False, False, True, True]
    assert stopper.best_step == 20 and stopper.best_loss == 0.4 and stopper.stopped
    fake.step = 55  # not a checkpoint step: no check
    assert stopper(fake, None) is True and len(stopper.history) == 4


# --- the commands, end to end on the small preset, and the bad inputs ------------------------------

FAST = ["data.options.logs=1", "data.num_workers=0", "optim.total_steps=2", "optim.warmup_steps=1",
        "run.checkpoint_every=1", "bev.val_logs=1", "bev.val_windows=1", "bev.val_queries=2048",
        "bev.queries=1024", "bev.eval_logs=1", "run.progress=false"]


@pytest.fixture(scope="module")
def uno_checkpoint(tmp_path_factory):
    """A UnO checkpoint of the small preset (untrained weights: the plumbing is under test here)."""
    path = tmp_path_factory.mktemp("uno") / "checkpoint.pt"
    cfg = load_config("small")
    torch.manual_seed(0)
    model = build_model(cfg.model)
    save_checkpoint(path, {"model": model.state_dict(), "optimizer": {}, "scheduler": {}, "step": 0, "sampler": {},
                           "rng": rng_state(), "config": cfg.to_dict()})
    return path


@pytest.mark.slow  # ~50 s on 2 cores (three synthetic worlds, the small UnO on the CPU)
def test_finetune_then_eval_bev_end_to_end(tmp_path, uno_checkpoint, capsys):
    from uno.cli import main

    out = tmp_path / "bev"
    main(["finetune", "--checkpoint", str(uno_checkpoint), "--labels", "3", "--out", str(out), "--frozen", *FAST])
    summary = json.loads((out / "finetune.json").read_text())
    assert summary["labelled_frames"] == 3 and summary["trainable"] == "decoder"
    assert summary["best_step"] in (1, 2) and len(summary["validation"]) == 2
    assert (out / "tb").is_dir()
    main(["eval-bev", "--checkpoint", str(out / "checkpoint.pt"), "--windows", "1", "--held-out-seed", "20500"])
    result = json.loads((out / "bev_eval_small.json").read_text())
    assert result["split"].startswith("1 synthetic held-out logs (seeds 20500+)")
    assert result["grid"]["name"] == "small" and 0.0 <= result["mAP"] <= 1.0 and 0.0 <= result["soft_iou"] <= 1.0
    assert set(result["per_time"]) == {"0.0", "0.5", "1.0", "1.5", "2.0", "2.5", "3.0"}
    assert (out / f"bev_vehicle_window{result['windows'][0]}.png").stat().st_size > 10_000
    assert "n/a" not in (out / "bev_eval_small.md").read_text()

    # Resuming into that folder with another class list, or another model, is refused by name.
    with pytest.raises(ValueError, match=r"bev.classes = \['vehicle'\], but this run has \['pedestrian'\]"):
        run_finetune(str(uno_checkpoint), "small", FAST + [f"run.out_dir={out}", "bev.labels=3",
                                                           "bev.trainable=decoder", "bev.classes=[pedestrian]"],
                     resume=True)
    capsys.readouterr()
    with pytest.raises(SystemExit, match="1"):  # the command line's one-line failure (tests/test_cli_errors.py)
        main(["eval-bev", "--checkpoint", str(uno_checkpoint)])
    assert "not a BEV fine-tuning checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="1"):
        main(["finetune", "--checkpoint", str(out / "checkpoint.pt"), "--labels", "1", "--out", str(tmp_path / "x")])
    assert "is a BEV fine-tuning checkpoint" in capsys.readouterr().err


def test_shipped_weights_are_a_starting_point_for_fine_tuning():
    from safetensors.torch import load_file

    from uno.model.weights import resolve
    from uno.train.bev.loop import default_config_name, pretrained_uno

    assert default_config_name("uno_small", None) == "small"
    uno = pretrained_uno("uno_small", load_finetune_config("small"))
    stored = load_file(str(resolve("uno_small")))  # bf16 on disk, float32 in the model
    name = next(k for k, v in stored.items() if v.is_floating_point() and v.numel() > 100)
    assert torch.equal(uno.state_dict()[name], stored[name].float())
    with pytest.raises(ValueError, match="weights 'uno_small' hold a 'small' model, but this run's model is preset "
                                         "'paper'"):
        pretrained_uno("uno_small", load_finetune_config("paper"))


def test_bad_inputs_get_one_clear_error_each(tmp_path, uno_checkpoint):
    with pytest.raises(ValueError, match=r"model.preset = 'small', but this run has 'paper'"):
        run_finetune(str(uno_checkpoint), "paper", ["bev.labels=1", f"run.out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="label budget 5000 is larger than the 44 labelled training frames"):
        run_finetune(str(uno_checkpoint), "small", FAST + ["bev.labels=5000", f"run.out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="--checkpoint is only for head 'bev'"):
        run_finetune(str(uno_checkpoint), "small", FAST + ["bev.head=mp3", f"run.out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="fine-tunes a pre-trained UnO"):
        run_finetune(None, "small", FAST + [f"run.out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="not inside the model's region"):
        run_finetune(str(uno_checkpoint), "small", FAST + ["bev.region=40", f"run.out_dir={tmp_path}"])


@needs_av2_sample
def test_a_log_without_annotations_asked_for_labels(tmp_path):
    log = tmp_path / "val" / "log"
    shutil.copytree(AV2_SAMPLE / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede", log)
    (log / "annotations.feather").unlink()
    data = Av2Dataset(tmp_path, WindowConfig(history=1, interval_s=0.1, horizon_s=0.0))
    _, group = resolve_classes(["vehicle"], data.class_names, "av2")
    with pytest.raises(ValueError, match="log log has no box annotations"):
        LabelledWindows(data, [0], group, 3.0, 40.0)


def study(*argv):
    """``uno bev-study ARGV`` without the command line's error handling: the job's exceptions come through."""
    from uno.cli import parser
    from uno.jobs.bev_results import run_bev_study

    return run_bev_study(parser().parse_args(["bev-study", *argv]))


def test_results_report_collects_runs_into_tables_and_the_figure(tmp_path):
    from uno.cli import main
    from uno.eval.bev_metrics import BevMetrics

    def per_window(sharp):  # four windows of 50 points, scores 'sharp' towards the labels
        g, metrics = torch.Generator().manual_seed(0), BevMetrics(["vehicle"], [0.0])
        for _ in range(4):
            labels = torch.rand(1, 50, 1, generator=g) < 0.3
            metrics.add((sharp * labels + (1 - sharp) * torch.rand(1, 50, 1, generator=g)).double(), labels)
        return metrics.summary()["per_window"]

    def fake(run, frames, m, sharp=None):
        run.mkdir(parents=True)
        (run / "finetune.json").write_text(json.dumps({"labelled_frames": frames, "best_step": 300, "last_step": 800,
                                                       "early_stopped": True, "wall_s": 12.0}))
        scored = {} if sharp is None else {"windows": [0, 5, 10, 15], "per_window": per_window(sharp)}
        (run / "bev_eval_small.json").write_text(json.dumps({"mAP": m, "soft_iou": m / 2, "grid": {"name": "small"},
                                                             "device": "NVIDIA H100", **scored}))

    for method, base, sharp in (("uno", 0.3, 0.8), ("implicito", 0.1, 0.0), ("mp3", 0.05, None)):
        for frames, name in ((1, "1"), (10, "10"), (1400, "all")):
            fake(tmp_path / "runs" / method / name, frames, base + frames / 10_000, sharp if name == "10" else None)
    fake(tmp_path / "runs" / "uno_frozen" / "100", 100, 0.4)
    fake(tmp_path / "runs" / "ablation" / "fsr", 100, 0.2)
    study("report", "--out", str(tmp_path))
    result = json.loads((tmp_path / "bev_results.json").read_text())
    assert [r["frames"] for r in result["fig3"]["UnO"]] == [1, 10, 1400]
    assert result["table2_bev"] == {
        "UnO": {"mAP": 0.4, "soft_iou": 0.2, "grid": "small", "mAP_difference_to_uno": None},
        "Free-Space-Rendering": {"mAP": 0.2, "soft_iou": 0.1, "grid": "small", "mAP_difference_to_uno": None}}
    lo, hi = result["fig3"]["ImplicitO"][1]["mAP_difference_to_uno"]  # at 10 frames: noise against sharp scores
    assert lo <= hi < 0
    md = (tmp_path / "bev_results.md").read_text()
    assert f"| ImplicitO | 10 | 10.1 | [{100 * lo:+.1f}, {100 * hi:+.1f}] | 5.1 | 300 | 800 | True | 12 | NVIDIA H100 | " \
           "small |" in md
    assert "| ImplicitO | 1 | 10.0 | - | 5.0 |" in md and "| UnO | 10 | 30.1 | - |" in md
    assert (tmp_path / "fig3_bev_map.png").stat().st_size > 10_000
    with pytest.raises(FileNotFoundError, match="pretrain uno"):
        study("finetune", "uno", "--out", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="pretrain dr"):  # one pre-training's ablation run alone
        study("ablation", "dr", "--out", str(tmp_path))
    with pytest.raises(SystemExit, match="2"):
        main(["bev-study", "ablation", "uno_frozen", "--out", str(tmp_path)])


def test_a_weights_file_can_be_the_pretraining(tmp_path):
    """OUT/pretrain/uno/checkpoint.safetensors (e.g. the shipped uno_small) stands in for checkpoint.pt;
    a checkpoint.pt beside it wins; neither is the clear error."""
    from uno.jobs.bev_results import _pretrained
    folder = tmp_path / "pretrain" / "uno"
    folder.mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="checkpoint or weights file"):
        _pretrained(tmp_path, "uno")
    (folder / "checkpoint.safetensors").write_bytes(b"weights")
    assert _pretrained(tmp_path, "uno") == folder / "checkpoint.safetensors"
    (folder / "checkpoint.pt").write_bytes(b"checkpoint")
    assert _pretrained(tmp_path, "uno") == folder / "checkpoint.pt"


def test_results_next_walks_the_plan_in_order(tmp_path, monkeypatch):
    from uno.jobs import bev_results

    ran = []

    def fake_stage(stage, method, a, out, deadline, datasets):
        ran.append((stage, method))
        if stage == "pretrain":
            path = out / "pretrain" / method / "checkpoint.pt"
            path.parent.mkdir(parents=True)
            save_checkpoint(path, {"model": {}, "optimizer": {}, "scheduler": {}, "step": 10**9, "sampler": {},
                                   "rng": rng_state(), "config": {}})

    monkeypatch.setattr(bev_results, "run_stage", fake_stage)
    study("next", "--out", str(tmp_path))
    # Every world model trains with the trainer (resumable), so one call walks on until a stage stays
    # unfinished: here the fake finetune stage, which writes no evaluation.
    assert ran == [("pretrain", "uno"), ("pretrain", "unbalanced"), ("pretrain", "fsr"), ("pretrain", "dr"),
                   ("finetune", "uno")]
    study("next", "--out", str(tmp_path))
    assert ran[5:] == [("finetune", "uno")]  # done stages are skipped; the unfinished one runs again
