"""The committed CPU study (docs/results/synthetic_cpu): every file study.json names is there with its sha256, the
committed world models and renderers, loaded afresh, score one held-out window as the study's table says, and the
committed BEV models score their held-out windows as their evaluations say."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch

from uno.eval.recall import RecallConfig
from uno.jobs.benchmark import run_benchmark
from uno.jobs.eval_bev import run_eval_bev
from uno.jobs.recall import run_recall
from uno.jobs.reproduce import STUDIES
from uno.loading.models import load_bev_model

STUDY = Path(__file__).resolve().parents[1] / "docs" / "results" / "synthetic_cpu"
RECORD = json.loads((STUDY / "study.json").read_text())
# Re-scoring the same bf16 weights with the same code on another CPU changes only the order of float32 sums
# (thread count, SIMD width): a window's mean over ~40 000 rays moves by ~1e-6 relative; a threshold read-out
# whose occupancy sits at tau within rounding may flip one sample (0.075 m) on a handful of rays: < 1e-4.
RELATIVE = 1e-3


def test_every_file_the_study_wrote_is_committed_unchanged():
    files = {f: sha for stage in RECORD["stages"].values() for f, sha in stage.get("files", {}).items()}
    assert files or not RECORD["stages"], "stages recorded without their files"
    for name, sha in files.items():
        assert hashlib.sha256((STUDY / name).read_bytes()).hexdigest() == sha, name
    weights = sum((STUDY / name).stat().st_size for name in files if name.endswith((".pt", ".safetensors")))
    assert weights <= 20 * 2 ** 20, f"the study's weights take {weights / 2 ** 20:.1f} MB (at most 20 MB)"


@pytest.mark.slow  # ~2 min on 2 cores: four world models and three renderers over every ray of one window
def test_committed_world_models_rescore_one_held_out_window(tmp_path):
    committed = json.loads((STUDY / "pointcloud" / "results.json").read_text())
    for renderer in (STUDY / "pointcloud").glob("renderer_*"):
        shutil.copy2(renderer, tmp_path / renderer.name)  # the committed heads, not new ones
    weights = STUDY / "weights"
    again = run_benchmark(weights / "uno.safetensors", tmp_path, windows=1, progress=False,
                          baseline_checkpoints={"Unbalanced UnO": weights / "unbalanced.safetensors",
                                                "Free-Space-Rendering": weights / "fsr.safetensors",
                                                "Depth-Rendering": weights / "dr.safetensors"})
    window = json.loads((tmp_path / "results.json").read_text())["windows"][0]
    row = committed["windows"].index(window)
    for mode, methods in again.items():
        for method, summary in methods.items():
            mine = summary["per_window"][0]
            theirs = committed["protocols"][mode]["methods"][method]["per_window"][row]
            for metric, value in theirs.items():
                assert mine[metric] == pytest.approx(value, rel=RELATIVE), (mode, method, metric)


@pytest.mark.slow  # ~1 min on 2 cores: the 4D-Occ-style model over every window of the split
def test_the_committed_4docc_model_rescores_its_recall(tmp_path):
    committed = json.loads((STUDY / "recall" / "recall.json").read_text())
    again = run_recall({"4D-Occ": str(STUDY / "weights" / "4docc.pt")}, tmp_path,
                       RecallConfig(grid=STUDIES["cpu"].recall_grid), device="cpu", progress=False)
    assert again["windows"] == committed["windows"]
    # Recall at precision 0.7 is one model's own scores against the labels: scoring it alone changes nothing.
    assert again["methods"]["4D-Occ"]["recall"] == pytest.approx(committed["methods"]["4D-Occ"]["recall"],
                                                                 rel=RELATIVE)


# The BEV runs were evaluated on their float32 best-validation weights; the committed ones are those in bfloat16
# (relative rounding 2^-9), which moved mAP and Soft-IoU by ~2.5e-4 (0.025 points) on the runs checked here.
BEV_ABSOLUTE = 2e-3


@pytest.mark.parametrize("run", ["uno/10", "uno_frozen/10", "mp3/all"])  # fine-tuned, frozen on its base, scratch
def test_committed_bev_models_rescore_their_evaluation(tmp_path, run):
    committed = json.loads(next((STUDY / "bev" / "runs" / run).glob("bev_eval_*.json")).read_text())
    again = run_eval_bev(STUDY / "bev" / "runs" / run / "weights.pt", out_dir=tmp_path, window_stride=5,
                         pictures=False, progress=False)
    assert again["windows"] == committed["windows"]
    assert again["mAP"] == pytest.approx(committed["mAP"], abs=BEV_ABSOLUTE)
    assert again["soft_iou"] == pytest.approx(committed["soft_iou"], abs=BEV_ABSOLUTE)


def test_a_frozen_bev_model_names_a_missing_or_other_world_model_it_builds_on(tmp_path):
    source = STUDY / "bev" / "runs" / "uno_frozen" / "10" / "weights.pt"
    base = torch.load(source, weights_only=True)["base"]
    moved = tmp_path / "bev" / "runs" / "uno_frozen" / "10" / "weights.pt"
    moved.parent.mkdir(parents=True)
    shutil.copy2(source, moved)
    with pytest.raises(FileNotFoundError, match=r"builds on the world model .*uno.safetensors, which does not exist"):
        load_bev_model(moved)
    other = moved.parent / base["file"]
    other.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(STUDY / "weights" / "fsr.safetensors", other)
    with pytest.raises(ValueError, match=r"sha256 differs .* not the world model it was fine-tuned from"):
        load_bev_model(moved)
    shutil.copy2(STUDY / "weights" / "uno.safetensors", other)
    assert load_bev_model(moved)[2] == ("vehicle",)  # the world model it was fine-tuned from: it loads
