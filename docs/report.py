"""Regenerates every results table in the Markdown files of this repository from the committed JSON.

A generated table sits between two markers that name its generator and its JSON file:

    <!-- report: pointcloud-table docs/results/synthetic_medium/eval/results.json -->
    ...
    <!-- /report -->

    python docs/report.py           # rewrites every block in README.md and docs/**/*.md
    python docs/report.py --check   # exit status 1, naming each block that differs from its JSON

``tests/test_docs.py`` runs the check, so a typed number in a table fails the tests.
"""

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Callable, Dict, List

from uno.eval.forecast import COLUMNS, LABELS, ROWS, bootstrap_tables
from uno.eval.recall import format_table
from uno.jobs.bev_results import report_markdown
from uno.jobs.reproduce import STAGE_NAMES, TOLERANCE, WORLD_MODELS

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- report: (?P<name>[\w-]+) (?P<json>\S+) -->\n)(?P<body>.*?)(<!-- /report -->)", re.S)


# Tables 1 and 3 side by side: (protocol, metric) per column
AVERAGE_CELLS = (("4d-occ", "NFCD"), ("4d-occ", "CD"), ("4d-occ", "AbsRel"), ("4d-occ", "L1"), ("evalkit", "AbsRel"),
                 ("evalkit", "L1"))
AVERAGE_HEADER = ["| method | NFCD (m^2) | CD (m^2) | AbsRel 4d-occ (%) | L1 4d-occ (m) | AbsRel evalkit (%) | "
                  "L1 evalkit (m) |", "|---|---:|---:|---:|---:|---:|---:|"]


def _averages_rows(averages: Dict[str, Dict[str, Dict]], methods, labels: Dict[str, str]) -> List[str]:
    """The header and a row per method of ``averages`` ({protocol: {method: average over frames}}), in Tables
    1/3's units, each method named by ``labels`` where it has a label there."""
    scale = {key: s for key, _, s in COLUMNS}
    lines = list(AVERAGE_HEADER)
    for r in methods:
        values = [averages[mode][r][key] * scale[key] for mode, key in AVERAGE_CELLS]
        lines.append(f"| {labels.get(r, r)} | " + " | ".join(f"{v:.3f}" for v in values) + " |")
    return lines


def pointcloud_table(results: Dict) -> str:
    """Tables 1 and 3 side by side: each method's NFCD and CD (4d-occ) and its AbsRel and L1 in both protocols,
    averaged over every frame of the split."""
    averages = {mode: {m: r["average"] for m, r in p["methods"].items()} for mode, p in results["protocols"].items()}
    methods = averages["4d-occ"]
    rows = [r for r in ROWS if r in methods] + [r for r in methods if r not in ROWS]
    return "\n".join(_averages_rows(averages, rows, LABELS)) + "\n"


def pointcloud_differences(results: Dict) -> str:
    """Every method's difference to UnO in each protocol and metric, with its paired bootstrap interval."""
    return bootstrap_tables(results["bootstrap"]).rstrip() + "\n"


def recall_table(results: Dict) -> str:
    """Recall at precision 0.7 per method and class, with the paired intervals (``uno.eval.recall``)."""
    return format_table(results) + "\n"


def bev_tables(results: Dict) -> str:
    """Fig. 3's mAP against labelled frames and Table 2's BEV columns (``uno bev-study report``)."""
    md = report_markdown(results)
    return md.split("\n", 2)[2].replace("## ", "### ")  # the file's title line is the README's to give


def demo_tables(score: Dict) -> str:
    """``uno demo``'s ``score.json``: occupancy AP of the CPU run, the shipped reference and persistence on all
    and on moving-object queries, and the point cloud forecasts' L1 / AbsRel against RayTracing."""
    runs = [("reference (shipped uno_small)", "reference"), ("CPU run", "model"), ("persistence", "persistence")]
    times = sorted(score["model"]["all"]["ap_at"], key=float)
    lines = ["| queries | model | AP, all times | forecast AP (t > 0) | " + " | ".join(f"t = {float(t):g} s" for t in times)
             + " |", "|---|---|" + "---:|" * (2 + len(times))]
    for subset in ("all", "moving"):
        for label, key in runs:
            if key in score:
                r = score[key][subset]
                lines.append(f"| {subset} | {label} | {r['ap']:.3f} | {r['ap_forecast']:.3f} | "
                             + " | ".join(f"{r['ap_at'][t]:.3f}" for t in times) + " |")
    clouds = score["pointclouds"]
    models = [(label, key) for label, key in runs[:2] if key in clouds]
    lines += ["", "| t | rays | " + " | ".join(f"{label} L1 m / AbsRel %" for label, _ in models)
              + " | RayTracing L1 m / AbsRel % |", "|---|---:|" + "---:|" * (len(models) + 1)]
    first = clouds[models[0][1]]
    for t in sorted(first, key=float):
        cells = [f"{clouds[key][t]['model']['l1_m']:.2f} / {100 * clouds[key][t]['model']['absrel']:.1f}"
                 for _, key in models]
        ray = first[t]["RayTracing"]
        lines.append(f"| {t} s | {first[t]['rays']} | " + " | ".join(cells)
                     + f" | {ray['l1_m']:.2f} / {100 * ray['absrel']:.1f} |")
    return "\n".join(lines) + "\n"


def _side(lo: float, hi: float) -> int:
    """+1 when a paired interval of (method - UnO) lies above 0, -1 below, 0 when it holds 0."""
    return 1 if lo > 0 else -1 if hi < 0 else 0


def _finding(sides: List[int]) -> str:
    """The verdict of a claim "UnO is better" over comparisons, each +1 (UnO better), 0 (tied), -1 (worse)."""
    if any(s < 0 for s in sides):
        return "does not hold"
    if all(s > 0 for s in sides):
        return "holds"
    return "tied" if len(sides) == 1 else f"tied on {sides.count(0)} of {len(sides)}"


def pointcloud_findings(results: Dict) -> str:
    """Tables 1/3 (UnO's error below every baseline's) and Table 6 (the learned renderer's below every
    threshold's) as the paper states them: per method and protocol, over the metrics, how many paired intervals of
    (method - UnO) lie above 0 (UnO better), hold 0 (tied) or lie below (UnO worse), and the verdict."""
    lines = ["| comparison | paper's finding | protocol | UnO better | tied | UnO worse | verdict |",
             "|---|---|---|---:|---:|---:|---|"]
    for mode, b in results["bootstrap"].items():
        for method, metrics in b["methods"].items():
            sides = [_side(m["lo"], m["hi"]) for m in metrics.values()]
            if method.startswith("Oracle"):
                claim, verdict = "a floor: below UnO", "below UnO" if all(s < 0 for s in sides) else "not below"
            else:
                claim = ("Table 6: the learned renderer beats it" if method.startswith("UnO, threshold")
                         else "Tables 1/3: UnO beats it")
                verdict = _finding(sides)
            lines.append(f"| {LABELS.get(method, method)} | {claim} | {mode} | {sides.count(1)} | {sides.count(0)} | "
                         f"{sides.count(-1)} | {verdict} |")
    return "\n".join(lines) + "\n"


def recall_findings(results: Dict) -> str:
    """Fig. 4 as the paper states it (UnO's recall at precision 0.7 above every other model's): the paired
    interval of (method - UnO) in recall over all classes, and the verdict."""
    lines = ["| model | recall | UnO's recall | recall - UnO's [95%] | verdict |", "|---|---:|---:|---|---|"]
    methods, boot = results["methods"], results["bootstrap"]["methods"]
    for method, row in methods.items():
        if method == "UnO":
            continue
        lo, hi = boot[method]["difference"]
        verdict = _finding([-_side(lo, hi)])
        lines.append(f"| {method} | {row['recall']:.4f} | {methods['UnO']['recall']:.4f} | [{lo:+.4f}, {hi:+.4f}] | "
                     f"{verdict} |")
    return "\n".join(lines) + "\n"


def bev_findings(results: Dict) -> str:
    """Fig. 3 and Table 2's BEV columns as the paper states them: UnO fine-tuned above every baseline at each
    budget, UnO's pre-training above the others, and UnO with 10 labelled frames above the baselines with all;
    each from the paired interval of (other - UnO) in mAP."""
    lines = ["| paper's finding | comparison | mAP - UnO's [95%], points | verdict |", "|---|---|---|---|"]
    order = {1: "fine-tuned above", 0: "tied", -1: "frozen above"}
    for label, rows in results["fig3"].items():
        for r in rows:
            if r["mAP_difference_to_uno"] is not None:
                lo, hi = r["mAP_difference_to_uno"]
                frames = f"{r['frames']} labelled frame{'' if r['frames'] == 1 else 's'}"
                if label == "UnO frozen":  # the paper shows both, and states no order between them
                    lines.append(f"| Fig. 3: UnO fine-tuned against frozen (no order stated) | {label}, {frames} | "
                                 f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {order[-_side(lo, hi)]} |")
                    continue
                lines.append(f"| Fig. 3: UnO fine-tuned beats it | {label}, {frames} | "
                             f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {_finding([-_side(lo, hi)])} |")
    for label, r in results["table2_bev"].items():
        if r["mAP_difference_to_uno"] is not None:
            lo, hi = r["mAP_difference_to_uno"]
            lines.append(f"| Table 2: UnO's pre-training beats it | {label} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | "
                         f"{_finding([-_side(lo, hi)])} |")
    for label, interval in results.get("fig3_claim", {}).items():
        lo, hi = interval
        lines.append(f"| Fig. 3: UnO with 10 frames beats it with all labels | {label}, all frames | "
                     f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {_finding([-_side(lo, hi)])} |")
    return "\n".join(lines) + "\n"


def reason_findings(summary: Dict) -> str:
    """A reason test of ``uno reproduce`` (``reasons/<name>/summary.json``): the variant's averages beside the
    committed models', per comparison and protocol how many paired intervals of (method - variant) put the variant
    ahead, tied or behind, and recall at precision 0.7 against every world model."""
    variant = summary["variant"]
    lines = _averages_rows(summary["averages"], summary["averages"]["4d-occ"], {})
    lines += ["", f"The variant: {variant} ({summary['change']}).", "",
              "| comparison | protocol | variant better | tied | variant worse | the variant beats it |",
              "|---|---|---:|---:|---:|---|"]
    for mode, b in summary["bootstrap"].items():
        for method, metrics in b["methods"].items():
            sides = [_side(m["lo"], m["hi"]) for m in metrics.values()]
            lines.append(f"| {method} | {mode} | {sides.count(1)} | {sides.count(0)} | {sides.count(-1)} | "
                         f"{_finding(sides)} |")
    lines += ["", "| model | recall at precision 0.7 | recall - the variant's [95%] | the variant beats it |",
              "|---|---:|---|---|"]
    for method, recall in summary["recall"].items():
        if method != variant:
            lo, hi = summary["recall_bootstrap"]["methods"][method]["difference"]
            lines.append(f"| {method} | {recall:.4f} | [{lo:+.4f}, {hi:+.4f}] | {_finding([-_side(lo, hi)])} |")
    lines.append(f"| {variant} | {summary['recall'][variant]:.4f} | | |")
    return "\n".join(lines) + "\n"


def convergence_table(study: Dict) -> str:
    """``uno reproduce``'s ``study.json``: each world model's (and each reason stage's variant's) steps, held-out
    objective at the last step and at half of it, the change over that doubling and whether it is under the
    tolerance."""
    lines = ["| world model | steps | held-out objective | at half the steps | change | converged (change < "
             f"{100 * TOLERANCE:g}%) | wall min |",
             "|---|---:|---:|---:|---:|---|---:|"]
    rows = [(f"pretrain-{name}", label) for name, label in WORLD_MODELS.items()]
    rows += [(stage, f"UnO of stage {stage}") for stage in study["stages"] if stage.startswith("reason-")]
    for stage, label in rows:
        entry = study["stages"].get(stage)
        if not entry or not entry.get("done"):
            lines.append(f"| {label} | not trained | | | | | |")
            continue
        last_step, last = entry["history"][-1]
        half = [v for s, v in entry["history"] if s <= last_step / 2][-1]
        lines.append(f"| {label} | {entry['steps']} | {last:.4f} | {half:.4f} | "
                     f"{100 * entry['change_over_last_doubling']:.1f}% | "
                     f"{'yes' if entry['converged'] else 'no'} | "
                     f"{entry['wall_s'] / 60:.1f} |")
    return "\n".join(lines) + "\n"


def stages_table(study: Dict) -> str:
    """``study.json``'s stages: wall minutes and the machine of each one done, and the total."""
    lines = ["| stage | wall min | machine |", "|---|---:|---|"]
    total = 0.0
    for name in STAGE_NAMES:
        entry = study["stages"].get(name, {})
        if entry.get("done"):
            total += entry["wall_s"]
            lines.append(f"| {name} | {entry['wall_s'] / 60:.1f} | {entry['machine']} |")
        else:
            lines.append(f"| {name} | not done | |")
    lines.append(f"| all stages done | {total / 60:.1f} | |")
    return "\n".join(lines) + "\n"


GENERATORS: Dict[str, Callable[[Dict], str]] = {
    "pointcloud-table": pointcloud_table, "pointcloud-differences": pointcloud_differences,
    "recall-table": recall_table, "bev-tables": bev_tables, "demo-tables": demo_tables,
    "convergence-table": convergence_table, "stages-table": stages_table,
    "pointcloud-findings": pointcloud_findings, "recall-findings": recall_findings, "bev-findings": bev_findings,
    "reason-findings": reason_findings,
}


def documents(root: Path = ROOT) -> List[Path]:
    """The Markdown files that may hold generated blocks: the README and everything under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def regenerate(text: str, root: Path = ROOT) -> str:
    """``text`` with each block's body made anew from its JSON; ValueError naming an unknown generator."""
    def fill(m: re.Match) -> str:
        if m["name"] not in GENERATORS:
            raise ValueError(f"unknown table generator '{m['name']}' (have {sorted(GENERATORS)})")
        results = json.loads((root / m["json"]).read_text())
        return m.group(1) + GENERATORS[m["name"]](results) + m.group(5)
    return BLOCK.sub(fill, text)


def stale(root: Path = ROOT) -> List[str]:
    """'file: generator json' of every block whose text differs from what its JSON gives."""
    out = []
    for path in documents(root):
        text = path.read_text()
        for old, new in zip(BLOCK.finditer(text), BLOCK.finditer(regenerate(text, root))):
            if old["body"] != new["body"]:
                out.append(f"{path.relative_to(root)}: {old['name']} {old['json']}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table differs from its JSON")
    a = p.parse_args(argv)
    if a.check:
        bad = stale()
        print("\n".join(f"stale: {b}" for b in bad) or "every generated table matches its JSON")
        return 1 if bad else 0
    for path in documents():
        text = path.read_text()
        new = regenerate(text)
        if new != text:
            path.write_text(new)
            print(f"rewrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
