"""The results tables in the README and in docs/results are generated from their JSON (docs/report.py), and
the documents speak of the project, not of the work on it."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def report():
    spec = importlib.util.spec_from_file_location("docs_report", ROOT / "docs" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_generated_table_matches_its_json():
    r = report()
    blocks = [m for path in r.documents() for m in r.BLOCK.finditer(path.read_text())]
    assert len(blocks) >= 6 and {m["name"] for m in blocks} == set(r.GENERATORS)
    assert r.stale() == []


def test_a_typed_number_in_a_table_is_found(tmp_path):
    r = report()
    (tmp_path / "docs").mkdir()
    data = ROOT / "docs" / "results" / "synthetic_medium" / "recall" / "recall.json"
    (tmp_path / "docs" / "recall.json").write_text(data.read_text())
    block = "<!-- report: recall-table docs/recall.json -->\n{}<!-- /report -->\n"
    fresh = r.regenerate(block.format(""), tmp_path)
    (tmp_path / "README.md").write_text(fresh)
    assert r.stale(tmp_path) == []
    (tmp_path / "README.md").write_text(fresh.replace("0.025", "0.250", 1))
    assert r.stale(tmp_path) == ["README.md: recall-table docs/recall.json"]
    with pytest.raises(ValueError, match="unknown table generator 'nope'"):
        r.regenerate("<!-- report: nope docs/recall.json -->\n<!-- /report -->\n", tmp_path)


def test_the_documents_speak_of_the_project_not_of_the_work():
    """No work journal: no sessions, device minutes, machine starts or issue numbers in the docs."""
    journal = re.compile(r"\bsessions?\b|device minutes?|machine starts?|\bissue \d+", re.I)
    files = [ROOT / "README.md", *ROOT.glob("docs/**/*.md"), *ROOT.glob("bench/*.md"), *ROOT.glob("docs/**/*.sh"),
             *ROOT.glob("bench/*.py"), *ROOT.glob("tools/*.py"), *(ROOT / "python" / "uno").rglob("*.py")]
    found = [f"{p.relative_to(ROOT)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
             if journal.search(line)]
    assert found == []


def test_every_relative_link_in_the_documents_resolves():
    documents = [ROOT / "README.md", *ROOT.glob("docs/**/*.md"), ROOT / "bench" / "RESULTS.md"]
    broken = [f"{md.relative_to(ROOT)}: {link}" for md in documents
              for link in re.findall(r"\]\(([^)#]+)", md.read_text())
              if not link.startswith("http") and not (md.parent / link).exists()]
    assert broken == []
