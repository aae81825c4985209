"""The package map of docs/ARCHITECTURE.md, enforced by AST-parsing every module of sarpdsl.

* only ``sarpdsl/language/parser.py`` imports lark; only ``sarpdsl/certification/backend.py``
  imports bound_propagation;
* a package imports only the packages its row of the map allows (imports inside functions count
  too); ``certification`` reaches ``repairing`` only from ``certification/loop.py`` (the
  repair-certify loop), ``certification/ceiling.py`` (the feasibility ceiling: a repair-side
  search over actions with certification-side proofs) and ``certification/switch.py`` (the predictor
  switch: the compiler's residuals gate two repaired policies, ending in the guard layer) and
  ``certification/guard_proof.py`` (guard-tail proofs: it reads the guard's polyhedral rows), and the
  two lowering modules (``repairing/penalty.py``,
  ``certification/compiler.py``) only the base, ``ir`` and ``networks``;
* the map itself has no cycle, and the table in docs/ARCHITECTURE.md is this map.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "sarpdsl"

BASE_MODULES = ("errors", "files", "stdout", "interrupts")  # top-level modules: the base layer

# package -> packages it may import (besides itself). "base" = sarpdsl.errors, .files, .stdout, .interrupts.
ALLOWED: dict[str, set[str]] = {
    "base": set(),
    "ir": {"base"},
    "language": {"base", "ir"},
    "networks": {"base", "ir"},
    "reports": {"base"},
    "repairing": {"base", "ir", "language", "networks", "reports"},
    "certification": {"base", "ir", "language", "networks", "reports", "repairing"},
    "casestudies": {"base", "ir", "language", "networks", "reports", "repairing", "certification"},
    "cli": {"base", "ir", "language", "networks", "reports", "repairing", "certification", "casestudies"},
    "sarpdsl": {"base"},  # sarpdsl/__init__.py: the public names, imported lazily by name
    "__main__": {"cli"},
}
# module -> the only packages it may import (narrower than its package's row)
NARROW: dict[str, set[str]] = {
    "sarpdsl.repairing.penalty": {"base", "ir", "networks"},
    "sarpdsl.certification.compiler": {"base", "ir", "networks"},
}
# (package, imported package) -> the only modules of the package allowed to make that import
ONLY_FROM: dict[tuple[str, str], set[str]] = {
    ("certification", "repairing"): {"sarpdsl.certification.loop", "sarpdsl.certification.ceiling",
                                     "sarpdsl.certification.switch", "sarpdsl.certification.guard_proof"},
}
THIRD_PARTY_OWNER = {"lark": "sarpdsl.language.parser", "bound_propagation": "sarpdsl.certification.backend"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def package_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "sarpdsl"
    if parts[1] == "__main__":
        return "__main__"
    if parts[1] in BASE_MODULES:
        return "base"
    return parts[1]


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[str, int]]:
    """Every absolute module name imported anywhere in ``source`` (relative imports resolved), with its line."""
    out: list[tuple[str, int]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, node.lineno))
            # `from sarpdsl import repairing` imports the subpackage (`from sarpdsl import __version__` does not)
            out += [(f"{target}.{a.name}", node.lineno) for a in node.names
                    if target == "sarpdsl" and ((PKG / a.name).is_dir() or (PKG / f"{a.name}.py").is_file())]
    return out


def violations(module: str, source: str, is_package: bool = False) -> list[str]:
    pkg = package_of(module)
    allowed = NARROW.get(module, ALLOWED[pkg])
    found = []
    for target, line in imports_of(source, module, is_package):
        top = target.split(".")[0]
        if top in THIRD_PARTY_OWNER and module != THIRD_PARTY_OWNER[top]:
            found.append(f"{module}:{line} imports {top}; only {THIRD_PARTY_OWNER[top]} may")
        if top != "sarpdsl" or target == "sarpdsl":
            continue  # sarpdsl/__init__ runs before any submodule anyway; its own row keeps it at the base
        other = package_of(target)
        if other == pkg and module not in NARROW:
            continue
        if other not in allowed and other != pkg:
            found.append(f"{module}:{line} ({pkg}) imports {target} ({other}), which the map does not allow")
        elif (pkg, other) in ONLY_FROM and module not in ONLY_FROM[(pkg, other)]:
            found.append(f"{module}:{line} imports {target}; only {sorted(ONLY_FROM[(pkg, other)])} may reach {other}")
    return found


def _modules() -> list[Path]:
    return sorted(PKG.rglob("*.py"))


def test_every_module_is_on_the_map() -> None:
    for path in _modules():
        assert package_of(module_name(path)) in ALLOWED, f"{path}: package {package_of(module_name(path))} not on the map"


def test_imports_follow_the_map() -> None:
    found: list[str] = []
    for path in _modules():
        found += violations(module_name(path), path.read_text(encoding="utf-8"), path.name == "__init__.py")
    assert not found, "\n".join(found)


def test_the_map_has_no_cycle() -> None:
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        if state.get(node) == 1:
            pytest.fail(f"cycle in the package map: {' -> '.join([*trail, node])}")
        if state.get(node) == 2:
            return
        state[node] = 1
        for nxt in sorted(ALLOWED[node]):
            visit(nxt, [*trail, node])
        state[node] = 2

    for node in ALLOWED:
        visit(node, [])


@pytest.mark.parametrize(
    ("module", "source", "expected"),
    [
        ("sarpdsl.ir.spec", "from sarpdsl.repairing.sarp import repair\n", "which the map does not allow"),
        ("sarpdsl.language.checker", "def f():\n    import sarpdsl.certification\n", "which the map does not allow"),
        ("sarpdsl.repairing.sarp", "from sarpdsl.certification import certify\n", "which the map does not allow"),
        ("sarpdsl.certification.report", "from sarpdsl.repairing.sarp import repair\n", "may reach repairing"),
        ("sarpdsl.repairing.penalty", "from sarpdsl.language.spec import load_spec\n", "which the map does not allow"),
        ("sarpdsl.networks.models", "import lark\n", "only sarpdsl.language.parser may"),
        ("sarpdsl.certification.procedure", "from bound_propagation import Crown\n", "only sarpdsl.certification.backend"),
        ("sarpdsl.reports.html", "from ..certification import certify\n", "which the map does not allow"),
    ],
)
def test_the_checker_catches_violations(module: str, source: str, expected: str) -> None:
    # the control: each of these would be a real violation, so the map test can fail
    found = violations(module, source)
    assert found and expected in found[0], found


def test_architecture_doc_shows_this_map() -> None:
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]*) \|", text, re.M))
    doc_map = {pkg: set(re.findall(r"`(\w+)`", deps)) for pkg, deps in rows.items()}
    assert doc_map == ALLOWED
