"""``uno eval`` end to end on the synthetic world: every method of the paper's tables and the oracle, scored
in both protocols (or the one ``--mode`` names), written as Markdown and JSON with the split, horizons and
frames named; horizons by time, the non-overlapping windows, the breakdowns, empty frames, the paired
bootstrap; bad input (horizons the data cannot give, a checkpoint of another preset)."""

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from uno.cli import main
from uno.eval import forecast
from uno.loading.config import load_config
from uno.train.build import build_trainer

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
               "UnO, threshold 0.5", "UnO, threshold 0.8", "UnO, threshold 0.9", "UnO, threshold 0.95",
               "Oracle occupancy"}
    assert doc["missing_baselines"] == [] and doc["split"].startswith("synthetic held-out logs (seeds 10000-10000)")
    assert "horizons 0.5, 1, 1.5, 2, 2.5, 3 s (6 per window, 6 frames)" in doc["split"]
    assert "quick option --windows 1" in doc["split"]
    assert "every 400th ray of each horizon's sweep (quick option --ray-stride)" in doc["split"]
    assert re.search(r"learned renderers: UnO step [01] of 1 \(stopped by max_steps\), Unbalanced UnO step",
                     doc["split"])
    assert set(doc["renderer_fit"]) == {"UnO", "Unbalanced UnO", "Free-Space-Rendering"}
    assert all(f["chosen_step"] in (0, 1) for f in doc["renderer_fit"].values())
    assert set(doc["bootstrap"]["4d-occ"]["methods"]) == methods - {"UnO"}
    assert set(doc["protocols"]) == {"4d-occ", "evalkit"}  # both tables by default
    for protocol in doc["protocols"].values():
        assert set(protocol["methods"]) == methods
        for summary in protocol["methods"].values():
            assert summary["average"]["frames"] == 6  # one window, six horizons 0.5 s apart
            assert set(summary["per_horizon"]) == {"0.5s", "1.0s", "1.5s", "2.0s", "2.5s", "3.0s"}
            assert all(summary["average"][k] >= 0 for k in ("NFCD", "CD", "AbsRel", "L1"))
            assert {"0-20 m", "20-40 m", "40-70 m", ">70 m", "inside region", "outside region", "static",
                    "moving"} == set(summary["breakdown"])
    md = (tmp_path / "results.md").read_text()
    assert md.startswith("Split evaluated: synthetic held-out logs")
    assert 0 < md.index(f"### {forecast.TABLES['4d-occ']}") < md.index(f"### {forecast.TABLES['evalkit']}")
    assert md.count("| method | NFCD (m^2) | CD (m^2) | AbsRel (%) | L1 (m) | frames |") == 2
    assert md.count("paired 95% bootstrap interval over 1 windows") == 2
    assert "L1 (m) by range, motion and region (breakdown)" in md
    assert "Split evaluated" in capsys.readouterr().out
    for name in ("unbalanced_uno/checkpoint.pt", "free_space_rendering/checkpoint.pt",
                 "depth_rendering/checkpoint.pt", "renderer_uno.pt"):
        assert (tmp_path / name).exists(), name


def test_uno_eval_mode_picks_one_protocol(checkpoint, tmp_path, capsys):
    args = ["eval", "--checkpoint", str(checkpoint), "--out", str(tmp_path), "--renderer-steps", "1",
            "--windows", "1", "--rays", "challenge", "--mode", "4d-occ", "--held-out-seed", "777",
            "--horizons", "1,3", *TINY]
    main(args)
    assert "reusing" not in capsys.readouterr().out
    main(args)  # a second run into the same folder goes on with the renderer the first one trained
    assert f"renderer of UnO: reusing {tmp_path / 'renderer_uno.pt'}" in capsys.readouterr().out
    doc = json.loads((tmp_path / "results.json").read_text())
    assert set(doc["protocols"]) == {"4d-occ"} and doc["split"].startswith("synthetic held-out logs (seeds 777-777)")
    assert "the AV2 challenge's 20% subset of each horizon's sweep (every 5th return" in doc["split"]
    assert set(doc["protocols"]["4d-occ"]["methods"]["UnO"]["per_horizon"]) == {"1.0s", "3.0s"}
    assert doc["missing_baselines"] == ["Unbalanced UnO", "Free-Space-Rendering", "Depth-Rendering"]
    assert forecast.TABLES["evalkit"] not in (tmp_path / "results.md").read_text()


def test_uno_eval_in_parts_reuses_the_oracle_and_the_renderers(checkpoint, tmp_path, capsys):
    """--only oracle, then --only renderers (from a copy of the checkpoint elsewhere), then the full run:
    the last marches no oracle window and trains no renderer; a run after it scores no window again."""
    args = ["--out", str(tmp_path / "eval"), "--renderer-steps", "1", "--ray-stride", "400", *TINY]
    main(["eval", "--checkpoint", str(checkpoint), "--only", "oracle", *args])
    out = capsys.readouterr().out
    assert f"oracle depths of 1 windows in {tmp_path / 'eval' / 'oracle'} (0 of them there already)" in out
    assert len(list((tmp_path / "eval" / "oracle").glob("window_*.npy"))) == 1
    assert not (tmp_path / "eval" / "results.json").exists() and "renderer of" not in out
    copy = tmp_path / "elsewhere" / "uno.pt"
    copy.parent.mkdir()
    copy.write_bytes(checkpoint.read_bytes())
    main(["eval", "--checkpoint", str(copy), "--only", "renderers", "--renderer-minutes", "0", *args])
    out = capsys.readouterr().out
    assert "renderers of UnO in" in out and not (tmp_path / "eval" / "results.json").exists()
    assert "stopped by deadline" in out  # --renderer-minutes 0: one step, then the deadline
    main(["eval", "--checkpoint", str(checkpoint), *args])
    out = capsys.readouterr().out
    assert f"renderer of UnO: reusing {tmp_path / 'eval' / 'renderer_uno.pt'}" in out
    assert f"oracle depths: 1 of 1 windows read from {tmp_path / 'eval' / 'oracle'}" in out
    doc = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert doc["protocols"]["4d-occ"]["methods"]["Oracle occupancy"]["average"]["frames"] == 6
    assert "learned renderers: UnO step" in doc["split"] and "(stopped by deadline)" in doc["split"]
    assert doc["windows_reused"] == 0
    main(["eval", "--checkpoint", str(checkpoint), *args])  # again: every window read back, same tables
    out = capsys.readouterr().out
    assert f"scored windows: 1 of 1 read from {tmp_path / 'eval' / 'windows'}" in out
    again = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert again["windows_reused"] == 1
    assert again["protocols"] == doc["protocols"] and again["bootstrap"] == doc["bootstrap"]


def test_uno_eval_only_names_a_part(checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", str(checkpoint), "--only", "everything", "--out", str(tmp_path)])
    assert "invalid choice: 'everything'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", str(checkpoint), "--rays", "challenge", "--ray-stride", "2"])
    assert "argument '--rays': 'challenge' already scores every 5th ray of each sweep" in capsys.readouterr().err


def ray_sample(gen, n, sweeps, dt, origins=None, depth=None, index=0):
    """A window dict: n rays spread over future sweeps 1..sweeps starting dt apart, nearly horizontal."""
    origins = torch.rand(n, 3, generator=gen) if origins is None else origins
    u = torch.randn(n, 3, generator=gen)
    u[:, 2] *= 0.01  # every return within the near field's 4.5 m of height
    u /= u.norm(dim=1, keepdim=True)
    depth = 5 + 30 * torch.rand(n, generator=gen) if depth is None else depth
    sweep = 1 + torch.arange(n) % sweeps
    return {"rays_origin": origins, "rays_point": origins + u * depth[:, None],
            "rays_time": sweep.float() * dt + 0.01 * torch.rand(n, generator=gen), "rays_sweep": sweep,
            "meta": {"index": index}}


def evaluate(methods, samples, horizons=(0.6, 1.2), period=0.1, **kw):
    return forecast.evaluate_forecasts(methods, samples, range(len(samples)), "cpu", horizons, period,
                                       progress=False, **kw)


def test_horizons_are_times_whatever_the_stride(gen):
    """Future sweeps every 0.1 s (stride 1): only the sweeps nearest 0.6 s and 1.2 s are frames."""
    sample = ray_sample(gen, 300, sweeps=30, dt=0.1)
    seen = []

    def perfect(s, r):
        seen.append(sorted(torch.unique(r["sweep"]).tolist()))
        return r["depth"].clone()

    methods = {"perfect": perfect, "long": lambda s, r: r["depth"] + 1.0}
    res = evaluate(methods, [sample, sample], modes=("evalkit",))["evalkit"]
    assert seen == [[6, 12], [6, 12]]  # a method predicts only the rays it is scored on
    assert set(res["perfect"]["per_horizon"]) == {"0.6s", "1.2s"}
    assert res["perfect"]["average"]["frames"] == 4 and res["perfect"]["average"]["empty"] == 0
    assert res["perfect"]["average"]["L1"] == pytest.approx(0.0, abs=1e-6)
    assert res["long"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)
    assert len(res["long"]["per_window"]) == 2 and res["long"]["per_window"][0]["L1"] == pytest.approx(1.0, abs=1e-5)
    bad = {"nan": lambda s, r: torch.full_like(r["depth"], float("nan"))}
    with pytest.raises(ValueError, match="method 'nan'"):
        evaluate(bad, [sample])
    with pytest.raises(ValueError, match="argument 'modes'"):
        evaluate(methods, [sample], modes=("chamfer",))


def test_ray_stride_keeps_every_nth_ray_of_each_sweep_from_its_first(gen):
    """Rays of sweeps 1..30 interleaved (ray i in sweep 1 + i % 30), depth 5 m + i cm: the horizons 0.6 s and
    1.2 s are sweeps 6 and 12, whose rays are i = 5, 35, 65, ... and 11, 41, 71, ... (ten each)."""
    sample = ray_sample(gen, 300, sweeps=30, dt=0.1, depth=5 + 0.01 * torch.arange(300.0))

    def kept(stride):
        rays, chosen = forecast.frame_rays(sample, "cpu", (0.6, 1.2), 0.1, stride, "window 0")
        assert sorted(chosen.values()) == [6, 12]
        return torch.round((rays["depth"] - 5) / 0.01).long().tolist()

    assert kept(1) == sorted(list(range(5, 300, 30)) + list(range(11, 300, 30)))
    assert kept(3) == [5, 11, 95, 101, 185, 191, 275, 281]  # not every 3rd of the two sweeps' rays together
    assert kept(forecast.CHALLENGE_RAY_STRIDE) == [5, 11, 155, 161]  # the challenge's rays[::5] of each sweep


def test_a_horizon_the_data_cannot_give_is_an_error(gen):
    sample = ray_sample(gen, 60, sweeps=6, dt=0.5)  # sweeps at 0.5, 1.0, ... 3.0 s
    with pytest.raises(ValueError, match="window 0: no future sweep within half a sweep period \\(0.050 s\\) of "
                                         "horizon 0.6 s"):
        evaluate({"m": lambda s, r: r["depth"]}, [sample], horizons=(0.6,))


def test_each_method_predicts_once_and_both_protocols_score_those_depths(gen):
    """Depths 1 m long along rays from one origin, all inside the near field: both protocols give L1 = 1 m
    on every frame, from one prediction per window."""
    sample = ray_sample(gen, 60, sweeps=2, dt=0.6, origins=torch.zeros(60, 3))
    calls = []

    def long(s, r):
        calls.append(1)
        return r["depth"] + 1.0

    res = evaluate({"long": long}, [sample] * 3)
    assert len(calls) == 3
    assert set(res) == {"evalkit", "4d-occ"}
    for mode in ("evalkit", "4d-occ"):
        assert res[mode]["long"]["average"]["frames"] == 6
        assert res[mode]["long"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)


def test_both_protocols_at_once_give_each_protocols_own_numbers(gen):
    """The clouds' NFCD and CD are computed once for both protocols: the same numbers as each run alone,
    per horizon; origins spread 30 m (some rays leave the near field) so that the protocols' L1 differ."""
    samples = [ray_sample(gen, 80, sweeps=2, dt=0.6, origins=torch.rand(80, 3, generator=gen) * 30, index=i)
               for i in range(2)]

    def noisy(s, r):
        return (r["depth"] * (1 + 0.3 * torch.sin(torch.arange(r["depth"].shape[0])))).clamp(min=0)

    both = evaluate({"noisy": noisy}, samples)
    for mode in ("evalkit", "4d-occ"):
        alone = evaluate({"noisy": noisy}, samples, modes=(mode,))[mode]["noisy"]
        assert both[mode]["noisy"]["per_horizon"] == alone["per_horizon"]
        assert both[mode]["noisy"]["breakdown"] == alone["breakdown"]
    assert both["evalkit"]["noisy"]["average"]["CD"] == both["4d-occ"]["noisy"]["average"]["CD"]
    assert both["evalkit"]["noisy"]["average"]["L1"] != both["4d-occ"]["noisy"]["average"]["L1"]


def test_a_frame_with_no_scored_ray_is_reported(gen):
    """The 1.2 s sweep's returns all lie within 1 cm of the sensor: 4d-occ scores none of them, and says so."""
    depth = torch.where(torch.arange(40) % 2 == 0, torch.tensor(10.0), torch.tensor(0.005))
    sample = ray_sample(gen, 40, sweeps=2, dt=0.6, depth=depth)
    res = evaluate({"m": lambda s, r: r["depth"] + 1.0}, [sample])
    occ = res["4d-occ"]["m"]
    assert occ["average"]["frames"] == 1 and occ["average"]["empty"] == 1
    assert occ["per_horizon"]["1.2s"] == {"NFCD": None, "CD": None, "AbsRel": None, "L1": None, "frames": 0,
                                          "empty": 1}
    assert res["evalkit"]["m"]["average"]["frames"] == 2
    md = forecast.markdown_tables(res, "s")
    assert "| 1 (+1 empty) |" in md and "n/a" in md


def test_breakdown_by_range_region_and_motion(gen):
    """Rays from the origin along +x with returns at 10, 30, 50 and 90 m; the region ends at x = 40; the
    30 m return is moving. Each group scores exactly its rays."""
    n = 8
    depth = torch.tensor([10.0, 30.0, 50.0, 90.0] * 2)
    sample = {"rays_origin": torch.zeros(n, 3), "rays_point": torch.stack([depth, torch.zeros(n), torch.zeros(n)], 1),
              "rays_time": torch.tensor([0.6] * 4 + [1.2] * 4), "rays_sweep": torch.tensor([1] * 4 + [2] * 4),
              "meta": {"index": 0}}
    err = torch.tensor([1.0, 2.0, 3.0, 4.0] * 2)

    def moving(s, points, times):
        assert torch.allclose(points[:, 0], depth + forecast.MOVING_NUDGE_M)  # tested just behind the return
        return (depth == 30.0)

    res = evaluate({"m": lambda s, r: r["depth"] + err}, [sample], modes=("evalkit",),
                   roi=((-10.0, 40.0), (-10.0, 10.0)), moving_fn=moving)["evalkit"]["m"]["breakdown"]
    l1 = {g: b["average"]["L1"] for g, b in res.items()}
    assert l1 == pytest.approx({"0-20 m": 1.0, "20-40 m": 2.0, "40-70 m": 3.0, ">70 m": 4.0, "inside region": 1.5,
                                "outside region": 3.5, "static": 8 / 3, "moving": 2.0})
    assert all(b["average"]["frames"] == 2 for b in res.values())


def test_window_store_gives_back_finished_windows_and_the_same_results(gen, tmp_path):
    """A run stopped after its first window goes on from there: the second run scores only window 1 and its
    results equal one uninterrupted run's, bit for bit (per horizon, breakdowns, per window)."""
    samples = [ray_sample(gen, 80, sweeps=2, dt=0.6, origins=torch.rand(80, 3, generator=gen) * 30, index=i)
               for i in range(2)]
    calls = []

    def noisy(s, r):
        calls.append(s["meta"]["index"])
        return (r["depth"] * (1 + 0.3 * torch.sin(torch.arange(r["depth"].shape[0])))).clamp(min=0)

    whole = evaluate({"noisy": noisy}, samples, roi=((0.0, 15.0), (0.0, 15.0)))

    def stop_after_first(s, r):
        if s["meta"]["index"] == 1:
            raise KeyboardInterrupt
        return noisy(s, r)

    store = forecast.WindowStore(tmp_path / "windows", ["the same setup"])
    with pytest.raises(KeyboardInterrupt):
        evaluate({"noisy": stop_after_first}, samples, roi=((0.0, 15.0), (0.0, 15.0)), store=store)
    assert len(list((tmp_path / "windows").glob("window_0_*.json"))) == 1
    assert not list((tmp_path / "windows").glob("*.partial"))
    calls.clear()
    store = forecast.WindowStore(tmp_path / "windows", ["the same setup"])
    resumed = evaluate({"noisy": noisy}, samples, roi=((0.0, 15.0), (0.0, 15.0)), store=store)
    assert calls == [1] and store.reused == 1
    assert resumed == whole


def test_window_store_scores_again_under_another_key_or_a_corrupt_file(gen, tmp_path):
    sample = ray_sample(gen, 40, sweeps=2, dt=0.6)
    calls = []

    def method(s, r):
        calls.append(1)
        return r["depth"] + 1.0

    evaluate({"m": method}, [sample], store=forecast.WindowStore(tmp_path, ["weights A"]))
    other = forecast.WindowStore(tmp_path, ["weights B"])
    evaluate({"m": method}, [sample], store=other)
    assert len(calls) == 2 and other.reused == 0
    for path in tmp_path.glob("window_0_*.json"):
        path.write_text(path.read_text()[:20])  # truncated
    again = forecast.WindowStore(tmp_path, ["weights A"])
    res = evaluate({"m": method}, [sample], store=again)
    assert len(calls) == 3 and again.reused == 0
    assert res["evalkit"]["m"]["average"]["L1"] == pytest.approx(1.0, abs=1e-5)


def test_module_digest_names_the_weights_not_the_object():
    from uno.jobs.benchmark import module_digest
    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    b = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    b.load_state_dict(a.state_dict())
    assert module_digest(a) == module_digest(b)
    with torch.no_grad():
        b[0].weight[1, 2] = torch.nextafter(b[0].weight[1, 2], torch.tensor(2.0))  # one bit
    assert module_digest(a) != module_digest(b)
    float32 = module_digest(a)
    assert module_digest(a.to(torch.bfloat16)) != float32  # the same values in another dtype


def test_non_overlapping_windows_share_no_sweep():
    from uno.data.windows import WindowConfig, window_sweeps

    ts = np.arange(100, dtype=np.int64) * 100_000_000  # 10 Hz
    cfg = WindowConfig(history=3, interval_s=0.3, horizon_s=1.0)
    logs = [SimpleNamespace(sweep_timestamps_ns=ts)] * 2
    index = [(li, ref) for li in range(2) for ref in range(100) if window_sweeps(ts, ref, cfg) is not None]
    chosen, how = forecast.non_overlapping_windows(SimpleNamespace(index=index, logs=logs, cfg=cfg))
    # A window spans 0.6 s of history and 1 s of future: 17 sweeps, so one every 17 sweeps per log.
    refs = [index[i] for i in chosen]
    assert refs == [(li, ref) for li in range(2) for ref in range(6, 90, 17)]
    assert "one every 17 sweeps per log" in how


def test_paired_bootstrap_of_constant_differences_is_exact():
    per = lambda vals: [{"NFCD": v, "CD": v, "AbsRel": v / 10, "L1": v} for v in vals]  # noqa: E731
    results = {"4d-occ": {"UnO": {"per_window": per([1.0, 2.0, 3.0, 4.0])},
                          "RayTracing": {"per_window": per([1.5, 2.5, 3.5, 4.5])},
                          "Depth-Rendering": {"per_window": per([2.0, 1.0, 4.0, 3.0])}}}
    b = forecast.paired_bootstrap(results, samples=500)["4d-occ"]
    assert b["windows"] == 4
    assert b["methods"]["RayTracing"]["L1"] == pytest.approx({"diff": 0.5, "lo": 0.5, "hi": 0.5})
    dr = b["methods"]["Depth-Rendering"]["L1"]  # differences +1, -1, +1, -1
    assert dr["diff"] == pytest.approx(0.0) and -1.0 <= dr["lo"] < 0 < dr["hi"] <= 1.0
    assert "| RayTracing | +0.500 [+0.500, +0.500] |" in forecast.bootstrap_tables({"4d-occ": b})


def _summary(values, horizons=("0.5s", "3.0s", "1.0s")):
    metrics = dict(zip(("NFCD", "CD", "AbsRel", "L1"), values))
    return {"average": {**metrics, "frames": 3 * len(horizons), "empty": 0},
            "per_horizon": {h: {**metrics, "frames": 3, "empty": 0} for h in horizons}}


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
def test_uno_eval_runs_on_a_real_dataset_root(tmp_path, capsys):
    """The same command on an Argoverse 2 root (the shared sample log): --eval-root is the split scored."""
    root = AV2_SAMPLE
    av2 = TINY[:-2] + ["data.dataset=av2", f"data.root={root}", "data.batch_size=1",
                       "data.options={window: {history: 1, interval_s: 0.1, horizon_s: 0.1}}"]
    build_trainer(load_config("small", av2 + [f"run.out_dir={tmp_path / 'uno'}"])).fit()
    with pytest.raises(SystemExit) as failed:
        main(["eval", "--checkpoint", str(tmp_path / "uno" / "checkpoint.pt"), "--out", str(tmp_path / "eval"),
              "--eval-root", str(root), *av2])  # the sample log's windows reach 0.1 s, not the AV2 horizons
    assert failed.value.code == 1
    assert re.search("no future sweep within half a sweep period .* of horizon 0.6 s", capsys.readouterr().err)
    with pytest.raises(SystemExit):  # real data has no exact occupancy to march
        main(["eval", "--checkpoint", str(tmp_path / "uno" / "checkpoint.pt"), "--out", str(tmp_path / "eval"),
              "--eval-root", str(root), "--horizons", "0.1", "--only", "oracle", *av2])
    assert "the oracle needs data with an exact occupancy (the synthetic world), not av2" in capsys.readouterr().err
    main(["eval", "--checkpoint", str(tmp_path / "uno" / "checkpoint.pt"), "--out", str(tmp_path / "eval"),
          "--renderer-steps", "1", "--ray-stride", "400", "--eval-root", str(root), "--horizons", "0.1", *av2])
    doc = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert doc["split"].startswith(f"av2 at {root}; every window whose span does not overlap")
    for protocol in doc["protocols"].values():
        assert protocol["methods"]["UnO"]["average"]["frames"] == 1  # one window, one future sweep


def test_baseline_checkpoint_of_another_preset_is_refused(checkpoint, tmp_path, capsys):
    other = tmp_path / "other"
    build_trainer(load_config("small", TINY + [f"run.out_dir={other}", "model.overrides={decoder_hidden: 8}"])).fit()
    for argv, message in (
            (["--unbalanced", str(other / "checkpoint.pt"), *TINY],
             "Unbalanced UnO checkpoint .*other/checkpoint.pt: its model.overrides"),
            ([*TINY, "model.preset=paper"], "override 'model.preset=paper': the model is the checkpoint's")):
        with pytest.raises(SystemExit) as failed:
            main(["eval", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "e"), *argv])
        assert failed.value.code == 1
        assert re.search(message, capsys.readouterr().err)
