"""Every module of ``python/uno`` opens with a docstring saying what it owns, and every public definition has
one: module-level functions and classes whose names do not start with "_", and the public methods (properties
included) of public classes. Walked with ``ast``, so nothing is imported."""

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "uno"
DEFINITIONS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
METHODS = (ast.FunctionDef, ast.AsyncFunctionDef)


def _public(node: ast.AST) -> bool:
    return not node.name.startswith("_")


def missing_in_source(source: str, where: str, module: str = "") -> list[str]:
    """``where:line what`` for the module docstring (absent, or only the module's dotted name ``module``) and
    each public definition of ``source`` without a docstring."""
    tree = ast.parse(source, filename=where)
    missing = []
    doc = ast.get_docstring(tree)
    if doc is None or not doc.strip() or doc.strip().rstrip(".") == module:
        missing.append(f"{where}:1 module docstring" + ("" if doc is None else " says only its name"))
    for node in tree.body:
        if not isinstance(node, DEFINITIONS) or not _public(node):
            continue
        if ast.get_docstring(node) is None:
            missing.append(f"{where}:{node.lineno} {node.name}")
        if isinstance(node, ast.ClassDef):
            for member in node.body:
                if isinstance(member, METHODS) and _public(member) and ast.get_docstring(member) is None:
                    missing.append(f"{where}:{member.lineno} {node.name}.{member.name}")
    return missing


def missing_docstrings(root: Path) -> list[str]:
    """What ``missing_in_source`` finds in every ``*.py`` under ``root`` (a package folder), sorted by file."""
    missing = []
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        missing += missing_in_source(path.read_text(encoding="utf-8"), str(path.relative_to(root.parent)),
                                     ".".join(parts))
    return missing


def test_every_public_definition_and_module_has_a_docstring():
    assert PACKAGE.is_dir(), PACKAGE
    missing = missing_docstrings(PACKAGE)
    assert not missing, f"{len(missing)} without a docstring:\n" + "\n".join(missing)


def test_the_walker_finds_what_is_missing(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text('"""pkg"""\n')
    (package / "sub" / "__init__.py").write_text('"""Owns the sub-things."""\n')
    (package / "sub" / "mod.py").write_text(
        "def bare(x):\n    return x\n\n\n"
        'def _private(x):\n    return x\n\n\n'
        'def documented(x):\n    """x -> x."""\n    return x\n\n\n'
        'class Thing:\n    """A thing."""\n\n'
        "    def method(self):\n        pass\n\n"
        "    @property\n    def size(self):\n        return 1\n\n"
        "    def _helper(self):\n        pass\n\n"
        '    def fine(self):\n        """Fine."""\n\n\n'
        "class _Hidden:\n    def method(self):\n        pass\n\n\n"
        "class Bare:\n    pass\n")
    found = missing_docstrings(package)
    assert [re.sub(r":\d+ ", " ", f) for f in found] == [
        "pkg/__init__.py module docstring says only its name",
        "pkg/sub/mod.py module docstring",
        "pkg/sub/mod.py bare",
        "pkg/sub/mod.py Thing.method",
        "pkg/sub/mod.py Thing.size",
        "pkg/sub/mod.py Bare",
    ], found
    assert found[2].startswith("pkg/sub/mod.py:1 "), found  # where to look: the definition's line
    (package / "sub" / "mod.py").write_text('"""Owns nothing."""\n\n\ndef documented():\n    """Nothing."""\n')
    (package / "__init__.py").write_text('"""pkg: the package of the test."""\n')
    assert missing_docstrings(package) == []
