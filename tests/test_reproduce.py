"""`uno reproduce`: the study's stages end to end on a tiny study (the shipped `cpu` configs, shrunk), resumed from
a fresh work folder, and one clear error for each kind of bad input."""

import json
import shutil
from importlib import resources
from pathlib import Path

import pytest
import yaml

from uno.eval.visibility import EvalGrid
from uno.jobs import reproduce


def _shrunk(source: Path, target: Path, cache: Path, changes: dict) -> str:
    """A shipped config with its sections updated by ``changes`` ({section: {key: value}}), written to ``target``;
    3 logs (>= 100 labelled windows for the BEV budget 100) of a rig of 480 rays per sweep."""
    tree = yaml.safe_load(source.read_text())
    tree["data"]["options"].update(cache_dir=str(cache), logs=3, lidar={"beams": 8, "columns": 60})
    for section, values in changes.items():
        tree.setdefault(section, {}).update(values)
    target.write_text(yaml.safe_dump(tree))
    return str(target)


@pytest.fixture
def tiny_study(tmp_path, monkeypatch):
    """The `cpu` study shrunk to seconds per stage: 3 logs of a rig with 16x fewer rays, 4 training steps, 2 BEV
    budgets, 2 held-out windows."""
    configs = resources.files("uno.configs")
    cache = tmp_path / "cache"
    data = {"num_workers": 0, "batch_size": 1}
    run = {"checkpoint_every": 2, "log_every": 1, "validation_windows": 2, "validation_logs": 1, "held_out_logs": 2}
    optim = {"total_steps": 4, "warmup_steps": 1}
    world = {"data": data, "run": run, "optim": optim, "loss": {"n_pos": 256, "n_neg": 256}}
    study = reproduce.Study(
        world=_shrunk(Path(configs / "cpu.yaml"), tmp_path / "world.yaml", cache, world),
        occ4d=_shrunk(Path(configs / "4docc_cpu.yaml"), tmp_path / "occ4d.yaml", cache,
                      {"data": data, "run": run, "optim": optim}),
        bev=_shrunk(Path(configs / "bev" / "cpu.yaml"), tmp_path / "bev.yaml", cache,
                    {"data": data, "run": {"checkpoint_every": 2, "log_every": 1}, "optim": {"total_steps": 60},
                     "bev": {"patience": 1, "min_delta": 1.0, "val_logs": 1, "val_windows": 2, "val_queries": 512,
                             "queries": 512, "eval_logs": 1}}),
        renderer="cpu", recall_grid=EvalGrid(extent=16.0, voxel=0.5), curve_windows=1, windows=2, renderer_steps=4,
        budgets=("1", "100"), minutes={k: 0.1 for k in reproduce.STUDIES["cpu"].minutes})
    monkeypatch.setitem(reproduce.STUDIES, "tiny", study)
    return tmp_path


@pytest.mark.slow  # a few minutes on 2 cores: 5 world models, renderers, both protocols, recall, 11 BEV runs
def test_the_whole_study_runs_resumes_and_goes_on_from_the_committed_folder(tiny_study, capsys):
    out, work = tiny_study / "study", tiny_study / "work"
    record = reproduce.run_reproduce("tiny", out, work, device="cpu")
    assert all(record["stages"][name]["done"] for name in reproduce.STAGE_NAMES), record["stages"].keys()
    for key in reproduce.WORLD_MODELS:
        entry = record["stages"][f"pretrain-{key}"]
        assert entry["steps"] == 4 and [s for s, _ in entry["history"]] == [2, 4]
        assert (out / "curves" / f"{key}.png").stat().st_size > 0
    results = json.loads((out / "pointcloud" / "results.json").read_text())
    assert set(results["protocols"]) == {"4d-occ", "evalkit"} and len(results["windows"]) == 2
    methods = set(results["protocols"]["4d-occ"]["methods"])
    assert {"UnO", "Unbalanced UnO", "Free-Space-Rendering", "Depth-Rendering", "RayTracing"} <= methods, methods
    recall = json.loads((out / "recall" / "recall.json").read_text())
    assert set(recall["methods"]) == set(reproduce.WORLD_MODELS.values())
    assert (out / "bev" / "bev_results.json").exists()
    committed = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert not any(p.suffix == ".pt" and "snapshots" in p.parts for p in committed)  # snapshots stay in work

    # A fresh clone: the study folder as committed, no work folder. Every stage is done; the benchmark asked for
    # again scores the committed weights with the committed renderers, re-training nothing.
    shutil.rmtree(work)
    fresh = tiny_study / "fresh_work"
    assert all(line.startswith("done") for line in _listed("tiny", out, fresh, capsys))
    reproduce.run_reproduce("tiny", out, fresh, device="cpu", stage="pointcloud")
    again = json.loads((out / "study.json").read_text())
    assert again["stages"]["pretrain-uno"]["files"] == record["stages"]["pretrain-uno"]["files"]
    assert again["stages"]["renderers"]["files"] == record["stages"]["renderers"]["files"]
    assert not (fresh / "pretrain").exists()
    assert "reusing" in capsys.readouterr().out


def _listed(preset, out, work, capsys):
    capsys.readouterr()
    reproduce.run_reproduce(preset, out, work, list_only=True)
    return capsys.readouterr().out.strip().splitlines()


def test_a_study_of_another_preset_or_code_is_refused(tmp_path, monkeypatch):
    out, work = tmp_path / "study", tmp_path / "work"
    reproduce.open_study("cpu", out, work, "cpu", None)
    with pytest.raises(ValueError, match=r"preset 'cpu'.*--out/--work"):
        reproduce.open_study("medium", out, work, "cpu", None)
    monkeypatch.setattr(reproduce, "code_digest", lambda study: "0123456789abcdef")
    with pytest.raises(ValueError, match=r"made by code .* this is preset 'cpu' with code 0123456789abcdef"):
        reproduce.open_study("cpu", out, tmp_path / "other_work", "cpu", None)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "study.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"study.json is corrupt"):
        reproduce.open_study("cpu", tmp_path / "bad", work, "cpu", None)
    with pytest.raises(ValueError, match=r"argument 'preset' must be one of"):
        reproduce.open_study("huge", tmp_path / "x", tmp_path / "y", "cpu", None)


def test_a_stage_before_its_inputs_names_the_stage_that_makes_them(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"weights/uno.safetensors does not exist: stage "
                                                r"'pretrain-uno' makes it \(`uno reproduce --preset cpu"):
        reproduce.run_reproduce("cpu", tmp_path / "study", tmp_path / "work", device="cpu", stage="pointcloud")
    with pytest.raises(FileNotFoundError, match=r"weights/uno.safetensors does not exist: stage 'pretrain-uno'"):
        reproduce.run_reproduce("cpu", tmp_path / "study", tmp_path / "work", device="cpu", stage="bev-uno")
    with pytest.raises(ValueError, match=r"argument 'stage' must be one of"):
        reproduce.run_reproduce("cpu", tmp_path / "study", tmp_path / "work", device="cpu", stage="train")


def test_a_corrupt_committed_file_is_named_with_the_stage_that_wrote_it(tmp_path):
    ctx = reproduce.open_study("cpu", tmp_path / "study", tmp_path / "work", "cpu", None)
    weights = reproduce.weights_path(ctx, "uno")
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"the weights as written")
    ctx.record["stages"]["pretrain-uno"] = {"files": {"weights/uno.safetensors": reproduce.sha256(weights)},
                                            "done": True}
    assert reproduce._require(weights, "pretrain-uno", ctx) == weights
    assert reproduce.done(ctx, "pretrain-uno")
    weights.write_bytes(b"the weights, truncated")
    with pytest.raises(ValueError, match=r"uno.safetensors is not the file stage 'pretrain-uno' wrote"):
        reproduce._require(weights, "pretrain-uno", ctx)
    weights.unlink()
    assert not reproduce.done(ctx, "pretrain-uno")


def test_snapshots_are_kept_at_each_doubling_of_the_checkpoint_interval(tmp_path, monkeypatch):
    class Trainer:
        class cfg:
            class run:
                checkpoint_every = 10

            class optim:
                total_steps = 90

    kept = []
    validator = reproduce.StudyValidator(lambda trainer, writer: None, tmp_path, ctx=type("C", (), {"paused": False}))
    monkeypatch.setattr(reproduce, "_snapshot", lambda trainer, folder: kept.append(trainer.step))
    for step in range(10, 100, 10):
        Trainer.step = step
        assert validator(Trainer, None) is False
    assert kept == [10, 20, 40, 80, 90]
