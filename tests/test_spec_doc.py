"""Every ```sarp example in docs/spec-language.md checks (or fails exactly as the page says).

Block kinds (the fence's info string): ``sarp`` and ``sarp header`` are complete specs;
``sarp fragment`` is appended to the latest header; ``sarp error`` must raise `SpecError`, and a
```text block right after it must be the exact message for a file named ``example.sarp``.
A ```text block showing `sarp check` output ("scalar over") must appear verbatim in the output
for one of the shipped specs.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sarpdsl.cli.commands.check import describe
from sarpdsl.errors import SpecError
from sarpdsl.language.spec import load_spec, parse_spec

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "spec-language.md"
FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```\s*$", re.S | re.M)


def _blocks() -> list[tuple[str, str, int]]:
    """-> [(info string, body, line number of the fence)]."""
    text = DOC.read_text(encoding="utf-8")
    return [(m.group(1).strip(), m.group(2), text.count("\n", 0, m.start()) + 1) for m in FENCE.finditer(text)]


def _cases() -> list[tuple[str, str, str, str | None]]:
    """-> [(id, kind, spec text, expected error text or None)]."""
    blocks = _blocks()
    header: str | None = None
    cases = []
    for i, (info, body, line) in enumerate(blocks):
        words = info.split()
        if not words or words[0] != "sarp":
            continue
        kind = words[1] if len(words) > 1 else "spec"
        assert kind in ("spec", "header", "fragment", "error"), f"line {line}: unknown block kind {info!r}"
        if kind == "header":
            header = body
        if kind == "fragment":
            assert header is not None, f"line {line}: a fragment before any header block"
            body = header + body
        expected = None
        if kind == "error" and i + 1 < len(blocks) and blocks[i + 1][0] == "text":
            expected = blocks[i + 1][1].rstrip("\n")
        cases.append((f"line{line}-{kind}", kind, body, expected))
    return cases


CASES = _cases()


def test_the_page_has_examples_of_every_kind() -> None:
    kinds = [c[1] for c in CASES]
    assert kinds.count("spec") >= 5 and "header" in kinds and kinds.count("fragment") >= 4 and kinds.count("error") >= 3


@pytest.mark.parametrize(("kind", "text", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_doc_example(kind: str, text: str, expected: str | None) -> None:
    if kind != "error":
        spec = parse_spec(text, "example.sarp")
        assert kind == "header" or spec.constraints or spec.monitors
        return
    with pytest.raises(SpecError) as exc:
        parse_spec(text, "example.sarp")
    if expected is not None:
        assert str(exc.value) == expected


def test_shown_check_output_is_real() -> None:
    outputs = [describe(load_spec(p), full=True) for p in sorted((ROOT / "specs").glob("*.sarp"))]
    shown = [body for info, body, _ in _blocks() if info == "text" and "scalar over" in body]
    assert shown
    for body in shown:
        assert any(body.rstrip("\n") in out for out in outputs), body


def test_paper_defaults_in_the_table_match_the_code() -> None:
    from sarpdsl.ir.spec import RepairOptions

    text = DOC.read_text(encoding="utf-8")
    d = RepairOptions()
    for name in RepairOptions.field_names():
        m = re.search(rf"^\| `{name}` \| ([^|]+) \|", text, re.M)
        assert m is not None, f"repair option `{name}` is missing from the table"
        assert float(m.group(1)) == float(getattr(d, name)), name
