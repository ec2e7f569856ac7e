"""The layers of ``uno`` stack one way: every import in the package's source (ast, function bodies
included) points down, ``uno`` uses only ``uno_ext``'s public names, no module imports itself back through
others, and what evaluates or serves a trained model never imports the trainer.

    uno_ext <- uno.registry <- uno.data <- uno.model <- uno.loading <- uno.train / uno.eval / uno.viz
            <- uno.forecaster <- uno.jobs <- uno.cli <- uno (the package's face)

``uno.train``, ``uno.eval`` and ``uno.viz`` are siblings: none imports another.
"""

import ast
from pathlib import Path

import pytest

import uno
import uno_ext

RANK = {"configs": 0, "checkpoints": 0, "registry": 0, "data": 1, "model": 2, "loading": 3, "train": 4, "eval": 4,
        "viz": 4, "forecaster": 5, "jobs": 6, "cli": 7}
"""Rank of each part of ``uno`` (a subpackage or a top-level module); an import must point to a lower rank
or stay inside its own part."""
FACE = 8  # uno/__init__.py: nothing inside the package imports it


def module_name(path: Path, root: Path, package: str) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts])


def imported_names(source: str, module: str, is_package: bool):
    """(line, absolute dotted name) of every import in ``source``: ``from a import b`` yields ``a.b`` (b may
    be a module or a name in ``a``); relative imports are resolved against ``module``."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = module.split(".")
                parent = parent[:len(parent) - node.level + (1 if is_package else 0)]
                base = ".".join(parent + ([base] if base else []))
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"


def rank_of(name: str) -> int:
    parts = name.split(".")
    if len(parts) == 1:
        return FACE
    return RANK.get(parts[1], FACE)


def arrows_back_up(root: Path, package: str = "uno"):
    """'file:line: a -> b' for every import of ``package``'s source under ``root`` that breaks the layers."""
    bad = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root, package)
        part = module.split(".")[1] if "." in module else None
        own = rank_of(module)
        for line, name in imported_names(path.read_text(), module, path.name == "__init__.py"):
            where = f"{path.relative_to(root)}:{line}: {module} -> {name}"
            top = name.split(".")
            if top[0] == "uno_ext":
                if any(p.startswith("_") and not (p.startswith("__") and p.endswith("__")) for p in top[1:]):
                    bad.append(where + " (a private name of uno_ext)")
                continue
            if top[0] != package:
                continue
            target_part = top[1] if len(top) > 1 else None
            if target_part is not None and target_part == part:
                continue
            if target_part is not None and target_part not in RANK:
                # ``from uno import __version__``-style names of the face.
                target_rank = FACE
            else:
                target_rank = rank_of(name)
            if target_rank >= own:
                bad.append(where)
    return bad


def test_every_import_in_uno_points_down_and_uses_public_uno_ext_names():
    root = Path(uno.__file__).parent
    parts = {p.stem if p.is_file() else p.name for p in root.iterdir()
             if (p.is_dir() and (p / "__init__.py").exists()) or (p.suffix == ".py" and p.stem != "__init__")}
    assert parts <= set(RANK), f"parts of uno without a rank: {sorted(parts - set(RANK))}"
    assert arrows_back_up(root) == []


TRAINER_FREE = ("uno.eval", "uno.forecaster", "uno.jobs.benchmark", "uno.jobs.common", "uno.jobs.eval_bev",
                "uno.jobs.export", "uno.jobs.forecast", "uno.jobs.recall", "uno.jobs.weights")
"""What evaluates or serves a trained model: none of it may reach ``uno.train``, directly or through others.
(``uno eval --train-baselines`` trains in ``uno.jobs.world_models``, then calls the benchmark.)"""


def import_graph(root: Path, package: str = "uno") -> dict:
    """{module: {modules of ``package`` it imports}}: ``from a import b`` is an edge to ``a.b`` when that is a
    module or package, else to ``a``."""
    modules = {module_name(p, root, package): p for p in sorted(root.rglob("*.py"))}
    graph = {}
    for module, path in modules.items():
        edges = set()
        for _, name in imported_names(path.read_text(), module, path.name == "__init__.py"):
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != module:
                edges.add(name)
        graph[module] = edges
    return graph


def reaches(graph: dict, start: str, target_prefix: str):
    """A path of imports from ``start`` to a module named ``target_prefix`` or inside it, or None."""
    seen, stack = {start}, [[start]]
    while stack:
        path = stack.pop()
        for nxt in sorted(graph.get(path[-1], ())):
            if nxt == target_prefix or nxt.startswith(target_prefix + "."):
                return path + [nxt]
            if nxt not in seen:
                seen.add(nxt)
                stack.append(path + [nxt])
    return None


def circles(graph: dict) -> list:
    """Every module that imports itself back through other modules, with one such circle."""
    found = []
    for module in sorted(graph):
        for nxt in sorted(graph[module]):
            back = reaches(graph, nxt, module) if nxt != module else None
            if back and back[-1] == module:
                found.append(" -> ".join([module] + back))
                break
    return found


def test_no_module_imports_itself_back():
    assert circles(import_graph(Path(uno.__file__).parent)) == []


def test_evaluation_and_the_api_never_reach_the_trainer():
    graph = import_graph(Path(uno.__file__).parent)
    starts = [m for m in graph if any(m == t or m.startswith(t + ".") for t in TRAINER_FREE)]
    assert len(starts) > len(TRAINER_FREE)  # the eval package's modules are in
    assert [" -> ".join(p) for p in (reaches(graph, m, "uno.train") for m in starts) if p] == []


def test_the_graph_walkers_find_circles_and_paths(tmp_path):
    files = {"a.py": "from uno import b\n", "b.py": "def f():\n    from uno.c import x\n",
             "c.py": "import uno.a\n", "d.py": "from uno.e import y\n", "e.py": "", "train/__init__.py": "",
             "train/t.py": "", "f.py": "from uno.d import g\nfrom uno.train.t import h\n"}
    for name, text in files.items():
        (tmp_path / "uno" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "uno" / name).write_text(text)
    graph = import_graph(tmp_path / "uno")
    assert [c.split(" -> ")[0] for c in circles(graph)] == ["uno.a", "uno.b", "uno.c"]
    assert reaches(graph, "uno.f", "uno.train") == ["uno.f", "uno.train.t"]
    assert reaches(graph, "uno.d", "uno.train") is None


def test_imports_are_absolute_and_at_the_top():
    """One import style: ``from uno.x import y``, never relative; a ``uno`` import inside a function only in the
    command line (each verb loads its job when it runs) and the package's face (``uno.Forecaster`` on use)."""
    root = Path(uno.__file__).parent
    relative, inside = [], []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text())
        relative += [f"{path.relative_to(root)}:{n.lineno}" for n in ast.walk(tree)
                     if isinstance(n, ast.ImportFrom) and n.level]
        if path.relative_to(root).as_posix() in ("cli.py", "__init__.py"):
            continue
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                inside += [f"{path.relative_to(root)}:{n.lineno}" for n in ast.walk(fn)
                           if isinstance(n, ast.ImportFrom) and (n.module or "").split(".")[0] == "uno"]
    assert relative == [] and inside == []


def test_uno_ext_never_imports_uno():
    root = Path(uno_ext.__file__).parent
    for path in root.rglob("*.py"):
        module = module_name(path, root, "uno_ext")
        for line, name in imported_names(path.read_text(), module, path.name == "__init__.py"):
            assert name.split(".")[0] != "uno", f"{path}:{line} imports {name}"


@pytest.mark.parametrize("part, source, broken", [
    ("eval/x.py", "from uno.train.schedule import make_optimizer\n", True),      # sibling
    ("eval/x.py", "def f():\n    from ..train import build\n", True),           # relative, in a body
    ("data/x.py", "from uno.viz.bev import plot_sweep\n", True),                   # up two ranks
    ("model/x.py", "from uno_ext import _checks\n", True),                         # private uno_ext
    ("model/x.py", "import uno_ext._checks\n", True),
    ("jobs/x.py", "import uno\n", True),                                           # the face
    ("cli.py", "from uno.jobs import demo\nfrom uno_ext import __version__\n", False),
    ("eval/x.py", "from . import baselines\nfrom uno.data.rays import clip_rays_to_roi\n", False),
])
def test_the_walker_finds_each_kind_of_arrow_back_up(tmp_path, part, source, broken):
    path = tmp_path / "uno" / part
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(source)
    assert bool(arrows_back_up(tmp_path / "uno")) == broken
