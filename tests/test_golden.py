"""Golden files for every spec in ``specs/``: the `sarp check` summary and the canonical printed form.

``tests/golden/<stem>.check.txt`` holds what ``sarp check --full specs/<stem>.sarp`` prints (number
of scalar constraints, axes, units, residual form, domains, repair options) and
``tests/golden/<stem>.printed.txt`` holds ``print_spec(parse(...))``. Any change in either output
fails the test. After a deliberate change, regenerate and review the diff:

    SARP_UPDATE_GOLDEN=1 .venv/bin/pytest -q tests/test_golden.py
    git diff tests/golden/
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path

import pytest

from sarpdsl.cli.commands.check import describe
from sarpdsl.language.parser import parse
from sarpdsl.language.printer import print_spec
from sarpdsl.language.spec import parse_spec

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "golden"
SPECS = sorted((ROOT / "specs").glob("*.sarp"))
UPDATE = os.environ.get("SARP_UPDATE_GOLDEN") == "1"
KINDS = ("check", "printed")


def _render(path: Path, kind: str) -> str:
    text = path.read_text(encoding="utf-8")
    shown = f"specs/{path.name}"  # a fixed relative path, whatever the checkout location
    if kind == "check":
        return describe(parse_spec(text, shown), full=True) + "\n"
    return print_spec(parse(text, shown))


def _show(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _compare(actual: str, golden: Path) -> None:
    if UPDATE:
        golden.parent.mkdir(parents=True, exist_ok=True)
        golden.write_text(actual, encoding="utf-8")
        pytest.skip(f"updated {_show(golden)} (SARP_UPDATE_GOLDEN=1); review with git diff")
    if not golden.is_file():
        pytest.fail(f"missing golden file {_show(golden)}; create it with SARP_UPDATE_GOLDEN=1")
    expected = golden.read_text(encoding="utf-8")
    if actual != expected:
        diff = "".join(
            difflib.unified_diff(
                expected.splitlines(keepends=True), actual.splitlines(keepends=True), str(golden.name), "actual"
            )
        )
        pytest.fail(f"output differs from {_show(golden)} (regenerate with SARP_UPDATE_GOLDEN=1):\n{diff}")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("path", SPECS, ids=[p.stem for p in SPECS])
def test_golden(path: Path, kind: str) -> None:
    _compare(_render(path, kind), GOLDEN / f"{path.stem}.{kind}.txt")


def test_no_stale_golden_files() -> None:
    expected = {f"{p.stem}.{k}.txt" for p in SPECS for k in KINDS}
    present = {p.name for p in GOLDEN.glob("*.txt")}
    stale, missing = sorted(present - expected), sorted(expected - present)
    assert present == expected, f"golden files without a spec: {stale}; missing golden files: {missing}"


def test_golden_comparison_can_fail(tmp_path: Path) -> None:
    # the comparison itself must notice a one-character change
    spec = SPECS[0]
    bad = tmp_path / "bad.txt"
    bad.write_text(_render(spec, "check").replace("scalar", "scalars", 1), encoding="utf-8")
    if UPDATE:
        pytest.skip("update mode")
    with pytest.raises(pytest.fail.Exception, match="output differs"):
        _compare(_render(spec, "check"), bad)
