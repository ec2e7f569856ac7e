"""``uno eval`` end to end on the synthetic world: every method of the paper's tables, written as
Markdown and JSON, with the split named; and the per-sweep scoring of ``evaluate_forecasts``."""

import json

import pytest
import torch

from uno.cli import main
from uno.eval import forecast
from uno.train import build_trainer, load_config

TINY = ["optim.total_steps=1", "optim.warmup_steps=0", "loss.n_pos=256", "loss.n_neg=256",
        "run.progress=false", "run.checkpoint_every=1", "data.options.logs=1",
        "data.options.world.duration_s=5.0"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("uno")
    build_trainer(load_config("small", TINY + [f"run.out_dir={out}"])).fit()
    return out / "checkpoint.pt"


def test_uno_eval_writes_paper_shaped_tables(checkpoint, tmp_path, capsys):
    main(["eval", "--checkpoint", str(checkpoint), "--out", str(tmp_path), "--renderer-steps", "1",
          "--windows", "1", "--ray-stride", "400", "--train-baselines", *TINY])
    doc = json.loads((tmp_path / "results.json").read_text())
    methods = {"RayTracing", "UnO", "Unbalanced UnO", "Free-Space-Rendering", "Depth-Rendering",
               "UnO, threshold 0.5", "UnO, threshold 0.8", "UnO, threshold 0.9", "UnO, threshold 0.95"}
    assert set(doc["methods"]) == methods and doc["missing_baselines"] == []
    assert doc["split"].startswith("synthetic held-out logs") and doc["mode"] == "evalkit"
    for summary in doc["methods"].values():
        assert summary["average"]["frames"] == 6  # one window, six future sweeps at 0.5 s
        assert all(summary["average"][k] >= 0 for k in ("NFCD", "CD", "AbsRel", "L1"))
    md = (tmp_path / "results.md").read_text()
    assert md.startswith("Split evaluated: synthetic held-out logs")
    for title in forecast.TABLES:
        assert f"### {title}" in md
    assert "| method | NFCD (m^2) | CD (m^2) | AbsRel (%) | L1 (m) | frames |" in md
    assert "Split evaluated" in capsys.readouterr().out
    for name in ("unbalanced_uno/checkpoint.pt", "free_space_rendering.pt", "depth_rendering.pt",
                 "renderer_uno.pt"):
        assert (tmp_path / name).exists(), name


def test_evaluate_forecasts_scores_each_future_sweep(gen):
    """A perfect method scores 0 on every sweep; one 1 m long scores L1 = 1 m on each."""
    n = 90
    origins = torch.rand(n, 3, generator=gen)
    u = torch.randn(n, 3, generator=gen)
    u[:, 2] *= 0.05
    u /= u.norm(dim=1, keepdim=True)
    depth = 5 + 30 * torch.rand(n, generator=gen)
    sweep = torch.arange(n) % 3
    sample = {"rays_origin": origins, "rays_point": origins + u * depth[:, None],
              "rays_time": sweep.float() * 0.6 + 0.01 * torch.rand(n, generator=gen), "rays_sweep": sweep}
    methods = {"perfect": lambda s, r: r["depth"].clone(), "long": lambda s, r: r["depth"] + 1.0}
    res = forecast.evaluate_forecasts(methods, [sample, sample], [0, 1], "cpu", progress=False)
    assert set(res["perfect"]["per_horizon"]) == {"0.6s", "1.2s"}
    assert res["perfect"]["average"]["frames"] == 4
    assert res["perfect"]["average"]["L1"] == pytest.approx(0.0, abs=1e-6)
    assert res["long"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)
    bad = {"nan": lambda s, r: torch.full_like(r["depth"], float("nan"))}
    with pytest.raises(ValueError, match="method 'nan'"):
        forecast.evaluate_forecasts(bad, [sample], [0], "cpu", progress=False)
