"""``uno eval`` end to end on the synthetic world: every method of the paper's tables, scored in both
protocols (or the one ``--mode`` names), written as Markdown and JSON with the split named; the per-sweep
scoring of ``evaluate_forecasts`` (one prediction per window, every protocol); the Markdown tables."""

import json

import pytest
import torch

from uno.cli import main
from uno.eval import forecast
from uno.train import build_trainer, load_config

from conftest import AV2_SAMPLE, needs_av2_sample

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
    assert doc["missing_baselines"] == [] and doc["split"].startswith("synthetic held-out logs")
    assert set(doc["protocols"]) == {"4d-occ", "evalkit"}  # both tables by default
    for protocol in doc["protocols"].values():
        assert set(protocol["methods"]) == methods
        for summary in protocol["methods"].values():
            assert summary["average"]["frames"] == 6  # one window, six future sweeps at 0.5 s
            assert all(summary["average"][k] >= 0 for k in ("NFCD", "CD", "AbsRel", "L1"))
    md = (tmp_path / "results.md").read_text()
    assert md.startswith("Split evaluated: synthetic held-out logs")
    assert 0 < md.index(f"### {forecast.TABLES['4d-occ']}") < md.index(f"### {forecast.TABLES['evalkit']}")
    assert md.count("| method | NFCD (m^2) | CD (m^2) | AbsRel (%) | L1 (m) | frames |") == 2
    assert "Split evaluated" in capsys.readouterr().out
    for name in ("unbalanced_uno/checkpoint.pt", "free_space_rendering.pt", "depth_rendering.pt",
                 "renderer_uno.pt"):
        assert (tmp_path / name).exists(), name


def test_uno_eval_mode_picks_one_protocol(checkpoint, tmp_path):
    main(["eval", "--checkpoint", str(checkpoint), "--out", str(tmp_path), "--renderer-steps", "1",
          "--windows", "1", "--ray-stride", "400", "--mode", "4d-occ", *TINY])
    doc = json.loads((tmp_path / "results.json").read_text())
    assert set(doc["protocols"]) == {"4d-occ"}
    assert doc["missing_baselines"] == ["Unbalanced UnO", "Free-Space-Rendering", "Depth-Rendering"]
    assert forecast.TABLES["evalkit"] not in (tmp_path / "results.md").read_text()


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
    res = forecast.evaluate_forecasts(methods, [sample, sample], [0, 1], "cpu", modes=("evalkit",),
                                      progress=False)["evalkit"]
    assert set(res["perfect"]["per_horizon"]) == {"0.6s", "1.2s"}
    assert res["perfect"]["average"]["frames"] == 4
    assert res["perfect"]["average"]["L1"] == pytest.approx(0.0, abs=1e-6)
    assert res["long"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)
    bad = {"nan": lambda s, r: torch.full_like(r["depth"], float("nan"))}
    with pytest.raises(ValueError, match="method 'nan'"):
        forecast.evaluate_forecasts(bad, [sample], [0], "cpu", progress=False)
    with pytest.raises(ValueError, match="argument 'modes'"):
        forecast.evaluate_forecasts(methods, [sample], [0], "cpu", modes=("chamfer",), progress=False)


def test_each_method_predicts_once_and_both_protocols_score_those_depths(gen):
    """Depths 1 m long along rays from one origin, all inside the near field: both protocols give L1 = 1 m
    on every frame, from one prediction per window."""
    n = 60
    u = torch.randn(n, 3, generator=gen)
    u[:, 2] *= 0.01  # every point within the near field's 4.5 m of height
    u /= u.norm(dim=1, keepdim=True)
    depth = 5 + 30 * torch.rand(n, generator=gen)
    sweep = 1 + torch.arange(n) % 2
    origins = torch.zeros(n, 3)
    sample = {"rays_origin": origins, "rays_point": origins + u * depth[:, None],
              "rays_time": sweep.float() * 0.5, "rays_sweep": sweep}
    calls = []

    def long(s, r):
        calls.append(1)
        return r["depth"] + 1.0

    res = forecast.evaluate_forecasts({"long": long}, [sample] * 3, [0, 1, 2], "cpu", progress=False)
    assert len(calls) == 3
    assert set(res) == {"evalkit", "4d-occ"}
    for mode in ("evalkit", "4d-occ"):
        assert res[mode]["long"]["average"]["frames"] == 6
        assert res[mode]["long"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)


def _summary(values, horizons=("0.5s", "3.0s", "1.0s")):
    metrics = dict(zip(("NFCD", "CD", "AbsRel", "L1"), values))
    return {"average": {**metrics, "frames": 3 * len(horizons)},
            "per_horizon": {h: {**metrics, "frames": 3} for h in horizons}}


def test_markdown_tables_rows_in_paper_order_best_in_bold_horizons_in_time_order():
    results = {"4d-occ": {"UnO": _summary((0.5, 4.0, 0.1, 2.0)), "RayTracing": _summary((0.7, 3.0, 0.2, 1.5))}}
    md = forecast.markdown_tables(results, "the held-out split")
    assert md.startswith("Split evaluated: the held-out split.")
    assert forecast.TABLES["evalkit"] not in md
    ray = md.index("| RayTracing | 0.700 | **3.000** | 20.000 | **1.500** | 9 |")
    uno = md.index("| UnO (learned renderer) | **0.500** | 4.000 | **10.000** | 2.000 | 9 |")
    assert ray < uno  # baselines first, UnO last
    assert "| method | 0.5s | 1.0s | 3.0s |" in md


@needs_av2_sample
def test_uno_eval_runs_on_a_real_dataset_root(tmp_path):
    """The same command on an Argoverse 2 root (the shared sample log): --eval-root is the split scored."""
    root = AV2_SAMPLE
    av2 = TINY[:-2] + ["data.dataset=av2", f"data.root={root}", "data.batch_size=1",
                       "data.options={window: {history: 1, interval_s: 0.1, horizon_s: 0.1}}"]
    build_trainer(load_config("small", av2 + [f"run.out_dir={tmp_path / 'uno'}"])).fit()
    main(["eval", "--checkpoint", str(tmp_path / "uno" / "checkpoint.pt"), "--out", str(tmp_path / "eval"),
          "--renderer-steps", "1", "--ray-stride", "400", "--eval-root", str(root), *av2])
    doc = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert doc["split"].startswith(f"av2 at {root}, 1 of 1 windows")
    for protocol in doc["protocols"].values():
        assert protocol["methods"]["UnO"]["average"]["frames"] == 1  # one window, one future sweep
