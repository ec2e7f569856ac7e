"""The committed CPU study (docs/results/synthetic_cpu): every file study.json names is there with its sha256, and
the committed world models and renderers, loaded afresh, score one held-out window as the study's table says."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from uno.eval.recall import RecallConfig
from uno.jobs.benchmark import run_benchmark
from uno.jobs.recall import run_recall
from uno.jobs.reproduce import STUDIES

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
