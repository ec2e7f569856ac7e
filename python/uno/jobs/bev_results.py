"""``uno bev-study``: the BEV results of Fig. 3 (mAP against labelled frames: UnO fine-tuned, UnO frozen,
ImplicitO, MP3) and Table 2's BEV columns (mAP and Soft-IoU per pre-training procedure, fine-tuned
frozen on 100 frames as the paper does), in stages that each fit one call of a few GPU minutes:

    uno bev-study pretrain uno        --out OUT   # also: unbalanced, fsr, dr
    uno bev-study finetune uno        --out OUT   # also: uno_frozen, implicito, mp3
    uno bev-study ablation            --out OUT   # or one: ablation uno | unbalanced | fsr | dr
    uno bev-study report              --out OUT   # CPU: tables, PNG, JSON
    uno bev-study next --out OUT --minutes 7     # or: the next unfinished stages, in order

Every stage skips what is already complete in OUT and resumes what is not (exactly: checkpoints), and
with ``--minutes M`` pauses cleanly at the first validation after M minutes; run it again to go on. On one
GPU, in calls of at most 9 minutes, repeating a stage until it no longer prints "paused":

    W="--pretrain-override data.num_workers=8"; F="--override data.num_workers=8 --minutes 7"
    uno bev-study pretrain uno --out OUT $W --minutes 7
    uno bev-study pretrain unbalanced --out OUT $W --minutes 7
    uno bev-study pretrain fsr --out OUT $W --minutes 7
    uno bev-study pretrain dr --out OUT $W --minutes 7
    uno bev-study finetune uno --out OUT $F        # then uno_frozen, implicito, mp3
    uno bev-study ablation --out OUT $F
    uno bev-study report --out OUT

or the same plan in one command repeated until it prints the report:
``uno bev-study next --out OUT $W $F``.

Layout: ``OUT/pretrain/<method>/checkpoint.pt`` (copy a checkpoint there to reuse one, or a weights file as
``checkpoint.safetensors``),
``OUT/runs/<method>/<budget>/`` (``checkpoint.pt``, ``finetune.json``, ``bev_eval_<grid>.json``, pictures,
``tb/``), and the report's ``OUT/bev_results.md``, ``OUT/bev_results.json``, ``OUT/fig3_bev_map.png``.
"""

import json
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from uno.eval.bev_metrics import fmt, paired_bootstrap
from uno.jobs.common import LOSS_MODE
from uno.jobs.eval_bev import run_eval_bev
from uno.loading.checkpoint import load_checkpoint
from uno.loading.config import load_config
from uno.train.bev import run_finetune
from uno.train.build import build_trainer
from uno.viz.bev_semantic import plot_label_curve

PRETRAIN = {"uno": "UnO", "unbalanced": "Unbalanced UnO", "fsr": "Free-Space-Rendering", "dr": "Depth-Rendering"}
FINETUNE = {"uno": ("UnO", "bev", False), "uno_frozen": ("UnO frozen", "bev", True),
            "implicito": ("ImplicitO", "implicito", False), "mp3": ("MP3", "mp3", False)}
BUDGETS = ("1", "10", "100", "1000", "all")
ABLATION_BUDGET = "100"  # the paper fine-tunes each pre-trained model on 100 frames, encoder frozen
CLAIM_REFERENCE = "UnO, 10 frames"  # Fig. 3: UnO with 10 labelled frames beats the baselines with all labels


class _Deadline:
    """A Trainer validator that only ends a fit after a checkpoint once ``deadline`` (time.time()) has passed."""

    def __init__(self, deadline: Optional[float]):
        self.deadline = deadline

    def __call__(self, trainer, writer) -> bool:
        return self.deadline is not None and time.time() > self.deadline

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def pretrain(method: str, out: Path, config: str, overrides: Sequence[str], deadline: Optional[float]) -> Path:
    """Trains the world model of a pre-training procedure into ``out/pretrain/<method>/checkpoint.pt`` with
    ``uno train``'s trainer (``loss.mode`` names the procedure); resumable, paused at ``deadline``."""
    folder = out / "pretrain" / method
    path = folder / "checkpoint.pt"
    cfg = load_config(config, [f"run.out_dir={folder}", f"loss.mode={LOSS_MODE[PRETRAIN[method]]}", *overrides])
    trainer = build_trainer(cfg, resume=True)
    trainer.validator = _Deadline(deadline)
    if trainer.step < cfg.optim.total_steps:
        trainer.fit()
    if trainer.step < cfg.optim.total_steps:
        print(f"paused at step {trainer.step} of {cfg.optim.total_steps} (--minutes); run again to go on")
    return path


def _finetune_and_eval(run: Path, checkpoint: Optional[Path], head: str, frozen: bool, budget: str, config: str,
                       overrides: Sequence[str], deadline: Optional[float], datasets: dict, grid: Optional[str],
                       windows: Optional[int], stride: int) -> Optional[Dict]:
    """One fine-tuning run and its evaluation; None when it paused at the deadline."""
    done = list(run.glob("bev_eval_*.json"))
    if done:
        return json.loads(done[0].read_text())
    extra = [f"run.out_dir={run}", f"bev.labels={0 if budget == 'all' else int(budget)}", f"bev.head={head}"]
    if frozen:
        extra.append("bev.trainable=decoder")
    summary = run_finetune(str(checkpoint) if checkpoint else None, config, [*extra, *overrides], resume=True,
                           deadline=deadline, datasets=datasets)
    if not summary["finished"]:
        return None
    return run_eval_bev(run / "checkpoint.pt", grid=grid, windows=windows, window_stride=stride, datasets=datasets)


def _stage_runs(jobs: List[tuple], args, datasets: dict, deadline: Optional[float]) -> None:
    for run, checkpoint, head, frozen, budget in jobs:
        if deadline is not None and time.time() > deadline:
            print(f"paused before {run} (--minutes); run the stage again to go on", flush=True)
            return
        result = _finetune_and_eval(run, checkpoint, head, frozen, budget, args.config, args.override, deadline,
                                    datasets, args.grid, args.windows, args.window_stride)
        if result is None:
            print(f"paused in {run} (--minutes); run the stage again to go on", flush=True)
            return


def _ablation_run(out: Path, method: str) -> Path:
    """UnO's ablation run is the UnO-frozen run at the same budget."""
    return out / "runs" / ("uno_frozen" / Path(ABLATION_BUDGET) if method == "uno" else Path("ablation") / method)


def _pretrained(out: Path, method: str) -> Path:
    """``out/pretrain/<method>/checkpoint.pt`` (a ``uno train`` checkpoint), else ``checkpoint.safetensors``
    beside it (a weights file of ``uno weights``, e.g. a copy of the shipped ``uno_small``)."""
    path = out / "pretrain" / method / "checkpoint.pt"
    if not path.exists() and path.with_suffix(".safetensors").exists():
        return path.with_suffix(".safetensors")
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `uno bev-study pretrain {method} "
                                f"--out {out}` first (or copy a {PRETRAIN[method]} checkpoint or weights file there)")
    return path


def report(out: Path) -> Dict:
    """Collects every finished run into ``bev_results.json`` / ``.md`` and the Fig. 3-shaped PNG."""
    rows, windows = {}, {}  # windows: {budget: {label: per-window records}} for the paired intervals
    for method, (label, _, _) in FINETUNE.items():
        for run in sorted((out / "runs" / method).glob("*"), key=lambda r: (not r.name.isdigit(), int(r.name)
                                                                             if r.name.isdigit() else 0)):
            budget = run.name
            evals = sorted(run.glob("bev_eval_*.json"))
            if evals:
                e, f = json.loads(evals[0].read_text()), json.loads((run / "finetune.json").read_text())
                rows.setdefault(label, []).append({"budget": budget, "frames": f["labelled_frames"],
                                                   "mAP": e["mAP"], "soft_iou": e["soft_iou"],
                                                   "best_step": f["best_step"], "last_step": f["last_step"],
                                                   "early_stopped": f["early_stopped"], "grid": e["grid"]["name"],
                                                   "train_wall_s": f["wall_s"], "device": e["device"]})
                if "per_window" in e:
                    windows.setdefault(budget, {})[label] = (e["windows"], e["per_window"])
    ablation, ablation_windows = {}, {}
    for method, label in PRETRAIN.items():
        evals = sorted(_ablation_run(out, method).glob("bev_eval_*.json"))
        if evals:
            e = json.loads(evals[0].read_text())
            ablation[label] = {"mAP": e["mAP"], "soft_iou": e["soft_iou"], "grid": e["grid"]["name"]}
            if "per_window" in e:
                ablation_windows[label] = (e["windows"], e["per_window"])
    for label, rs in rows.items():
        for r in rs:
            r["mAP_difference_to_uno"] = _difference(windows.get(r["budget"], {}), label, "UnO")
    for label, r in ablation.items():
        r["mAP_difference_to_uno"] = _difference(ablation_windows, label, "UnO")
    # Fig. 3's claim: UnO fine-tuned on 10 labelled frames against each baseline trained on all of them.
    uno_10 = windows.get("10", {}).get("UnO")
    claim = {label: _difference({label: windows["all"][label], CLAIM_REFERENCE: uno_10}, label, CLAIM_REFERENCE)
             for label in ("ImplicitO", "MP3") if uno_10 and label in windows.get("all", {})}
    result = {"fig3": rows, "table2_bev": ablation, "fig3_claim": claim}
    (out / "bev_results.json").write_text(json.dumps(result, indent=2))
    md = report_markdown(result)
    (out / "bev_results.md").write_text(md)
    plot_label_curve(out / "fig3_bev_map.png", {label: [(r["frames"], r["mAP"]) for r in rs]
                                                 for label, rs in rows.items()},
                     title="BEV semantic occupancy, synthetic held-out logs")
    print(md)
    return result


def report_markdown(result: Dict) -> str:
    """``bev_results.md`` of a report's JSON (``{"fig3": {method: [rows]}, "table2_bev": {pre-training: row}}``):
    the Fig. 3-shaped table and Table 2's BEV columns, with the paired intervals."""
    rows, ablation = result["fig3"], result["table2_bev"]
    lines = ["# BEV semantic occupancy (synthetic held-out logs)", "",
             "## mAP / Soft-IoU against labelled frames (Fig. 3 shape)", "",
             "| method | labelled frames | mAP | mAP - UnO's [95%] | Soft-IoU | best step | steps run | "
             "early-stopped | train s | device | grid |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, rs in rows.items():
        for r in rs:
            lines.append(f"| {label} | {r['frames']} | {fmt(r['mAP'])} | {_span(r['mAP_difference_to_uno'])} | "
                         f"{fmt(r['soft_iou'])} | {r['best_step']} | "
                         f"{r['last_step']} | {r['early_stopped']} | {r['train_wall_s']:.0f} | {r['device']} | "
                         f"{r['grid']} |")
    lines += ["", f"## Pre-training procedures, fine-tuned frozen on {ABLATION_BUDGET} frames (Table 2's BEV columns)",
              "", "| pre-training | mAP | mAP - UnO's [95%] | Soft-IoU | grid |", "|---|---|---|---|---|"]
    for label, r in ablation.items():
        lines.append(f"| {label} | {fmt(r['mAP'])} | {_span(r['mAP_difference_to_uno'])} | {fmt(r['soft_iou'])} | "
                     f"{r['grid']} |")
    if result.get("fig3_claim"):
        lines += ["", "## Fig. 3's claim: the baselines with all labels against UnO with 10", "",
                  "| baseline, all labelled frames | mAP - mAP of UnO fine-tuned on 10 frames [95%] |", "|---|---|"]
        lines += [f"| {label} | {_span(interval)} |" for label, interval in result["fig3_claim"].items()]
    lines += ["", "Intervals: paired bootstrap over the evaluated windows (1000 resamples, "
              "`uno.eval.bev_metrics.paired_bootstrap`), against UnO fine-tuned at the same budget (Fig. 3) or "
              "UnO's pre-training (Table 2); percentage points; '-' for UnO itself or runs on other windows."]
    return "\n".join(lines) + "\n"


def _difference(scored: Dict[str, tuple], label: str, reference: str) -> Optional[List[float]]:
    """95% paired-bootstrap interval of ``label``'s mAP minus ``reference``'s over their common evaluation
    windows; None for the reference itself, when either is missing or they were scored on other windows."""
    if label == reference or label not in scored or reference not in scored:
        return None
    (mine, records), (theirs, ref_records) = scored[label], scored[reference]
    if mine != theirs:
        return None
    return paired_bootstrap({label: records, reference: ref_records}, reference)["models"][label]["mAP_difference"]


def _span(interval: Optional[List[float]]) -> str:
    return "-" if interval is None else f"[{100 * interval[0]:+.1f}, {100 * interval[1]:+.1f}]"


def _jobs(stage: str, method: Optional[str], out: Path, budgets: Sequence[str]) -> List[tuple]:
    if stage == "ablation":  # all pre-training procedures, or the one named (runs in parallel processes)
        return [(_ablation_run(out, m), _pretrained(out, m), "bev", True, ABLATION_BUDGET)
                for m in ([method] if method else PRETRAIN)]
    _, head, frozen = FINETUNE[method]
    checkpoint = _pretrained(out, "uno") if head == "bev" else None
    return [(out / "runs" / method / b, checkpoint, head, frozen, b) for b in budgets]


def _complete(stage: str, method: Optional[str], out: Path, a) -> bool:
    """Whether a stage of the plan has nothing left to do."""
    if stage == "pretrain":
        path = out / "pretrain" / method / "checkpoint.pt"
        if not path.exists():
            return False
        total = load_config(a.pretrain_config, a.pretrain_override).optim.total_steps
        return load_checkpoint(path)["step"] >= total
    if stage == "report":
        return False
    runs = ([_ablation_run(out, m) for m in PRETRAIN] if stage == "ablation"
            else [out / "runs" / method / b for b in _budgets(a)])
    return all(any(r.glob("bev_eval_*.json")) for r in runs)


def _budgets(a) -> List[str]:
    budgets = [b.strip() for b in a.budgets.split(",") if b.strip()]
    bad = [b for b in budgets if b != "all" and not b.isdigit()]
    if bad:
        raise ValueError(f"argument '--budgets': not numbers of frames or 'all': {bad}")
    return budgets


PLAN = ([("pretrain", m) for m in PRETRAIN] + [("finetune", m) for m in FINETUNE]
        + [("ablation", None), ("report", None)])


def run_stage(stage: str, method: Optional[str], a, out: Path, deadline: Optional[float], datasets: dict) -> None:
    """Runs one stage of ``PLAN``: pre-train ``method``, its fine-tuning or ablation runs, or the report."""
    if stage == "pretrain":
        print(pretrain(method, out, a.pretrain_config, a.pretrain_override, deadline))
    elif stage in ("finetune", "ablation"):
        _stage_runs(_jobs(stage, method, out, _budgets(a)), a, datasets, deadline)
    else:
        report(out)


def run_next(a, out: Path, deadline: Optional[float], datasets: dict) -> None:
    """Works through ``PLAN`` in order from the first stage not complete until the deadline."""
    ran = False
    for stage, method in PLAN:
        if _complete(stage, method, out, a):
            continue
        if ran and deadline is not None and time.time() > deadline:
            print(f"next call: {stage} {method or ''}".rstrip(), flush=True)
            return
        print(f"== {stage} {method or ''}".rstrip(), flush=True)
        run_stage(stage, method, a, out, deadline, datasets)
        ran = True
        if stage != "report" and not _complete(stage, method, out, a):
            return


def run_bev_study(a) -> None:
    """``uno bev-study``: the stage ``a.stage`` (or ``next``: the unfinished stages in order) with the options
    of the command line's namespace ``a`` (``uno.cli``)."""
    out = Path(a.out)
    deadline = time.time() + 60 * a.minutes if a.minutes else None
    datasets: dict = {}
    if a.stage == "next":
        run_next(a, out, deadline, datasets)
        return
    run_stage(a.stage, a.method, a, out, deadline, datasets)
