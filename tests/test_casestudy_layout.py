"""The case-study layout: the prosthesis stages import each other in one direction only (no cycle,
the report never imports the pipeline) and the shared harness imports no case study."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CS = ROOT / "sarpdsl" / "casestudies"
PKG = "sarpdsl.casestudies.prosthesis"
# pipeline order: a module may import only modules listed before it
ORDER = ("data", "settings", "models", "replay", "scoring", "report", "case", "pipeline")


def _imports(path: Path) -> set[str]:
    """Every module named by an import statement in ``path`` (top level and inside functions)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def test_prosthesis_modules_import_only_earlier_stages() -> None:
    found = {p.stem for p in (CS / "prosthesis").glob("*.py")} - {"__init__"}
    assert found == set(ORDER), f"new module {found - set(ORDER)}: add it to ORDER"
    for k, name in enumerate(ORDER):
        deps = {m.removeprefix(PKG + ".").split(".")[0] for m in _imports(CS / "prosthesis" / f"{name}.py")
                if m.startswith(PKG + ".")}
        later = deps & set(ORDER[k:])
        assert not later, f"{name} imports {sorted(later)}, which come at or after it in {ORDER}"
        assert PKG not in _imports(CS / "prosthesis" / f"{name}.py"), f"{name} imports the package __init__"


def test_harness_imports_no_case_study() -> None:
    bad = {m for m in _imports(CS / "harness.py") if m.startswith("sarpdsl.casestudies")}
    assert not bad


@pytest.mark.parametrize("name", ORDER)
def test_each_stage_imports_on_its_own(name: str) -> None:
    # a fresh interpreter, so an import cycle cannot hide behind modules already loaded
    proc = subprocess.run([sys.executable, "-c", f"import {PKG}.{name}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_package_reexports_its_stages() -> None:
    p = importlib.import_module(PKG)
    for name in p.__all__:
        assert hasattr(p, name), name
    assert p.run_demo is importlib.import_module(f"{PKG}.pipeline").run_demo
