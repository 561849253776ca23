"""The tree's layering, from the imports themselves (every ``import`` and ``from ... import`` in
every module, at any depth, read with ``ast``): ``common/`` imports no service, and a service
imports no other service; test rigs, fixtures and judgement live in ``tests/`` and ``bench/``.

``STILL_CROSSING`` lists the imports that still cross, each to be moved (issue 16); the test
fails on any crossing not listed and on a listed one that is gone, so the list only shrinks."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.support.stack import ROOT

STILL_CROSSING: set[tuple[str, str]] = set()


def imports(source: str, package: str) -> set[str]:
    """Every module ``source`` (a module of ``package``) imports: absolute names, relative imports
    resolved, imports inside functions included."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                found.add(f"{base}.{node.module}" if node.module else base)
            elif node.module:
                found.add(node.module)
    return found


def room(rel: str) -> str:
    """``common``, or ``services.<name>``, of a file's path in the tree."""
    parts = rel.split("/")
    return "common" if parts[0] == "common" else f"services.{parts[1]}"


def crossings() -> set[tuple[str, str]]:
    """(file, the service it imports) for every import across rooms."""
    out = set()
    for path in sorted([*ROOT.glob("common/**/*.py"), *ROOT.glob("services/**/*.py")]):
        rel = path.relative_to(ROOT).as_posix()
        package = ".".join(Path(rel).with_suffix("").parts[:-1] if path.name != "__init__.py" else Path(rel).parent.parts)
        for name in imports(path.read_text(), package):
            parts = name.split(".")
            if parts[0] == "services" and len(parts) > 1 and f"services.{parts[1]}" != room(rel):
                out.add((rel, f"services.{parts[1]}"))
    return out


def test_common_imports_no_service_and_no_service_imports_another():
    found = crossings()
    new = sorted(found - STILL_CROSSING)
    assert not new, "imports across rooms (common -> services, or services.X -> services.Y): " + "; ".join(f"{f} imports {m}" for f, m in new)
    gone = sorted(STILL_CROSSING - found)
    assert not gone, "no longer crossing, strike from STILL_CROSSING: " + "; ".join(f"{f} -> {m}" for f, m in gone)


def test_no_test_module_imports_another():
    """What tests share lives in ``tests/support/`` (launchers, rigs, references) and fixtures in
    ``conftest.py``; a test module imports neither another test module nor the conftest."""
    found = []
    for path in sorted(ROOT.glob("tests/**/*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for name in imports(path.read_text(), "tests"):
            leaf = name.split(".")[-1]
            if name.startswith("tests.") and (leaf.startswith("test_") or leaf == "conftest"):
                found.append(f"{rel} imports {name}")
    assert not found, "; ".join(found)


def test_the_walk_sees_imports_in_functions_and_relative_ones():
    source = "import os\ndef f():\n    from services.vision import cli\n    import services.base.grid as g\nfrom . import ik\nfrom ..sim import twin\n"
    assert imports(source, "services.motion") == {"os", "services.vision", "services.base.grid", "services.motion", "services.sim"}
    assert room("services/motion/cli.py") == "services.motion" and room("common/cli.py") == "common"
