"""Robustness: arbitrary text, arbitrary bytes, mutated valid specs and generated ASTs never raise
anything but `SarpError` (in practice `SpecError`), and never hang.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from _spec_strategies import specs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sarpdsl.errors import SarpError, SpecError
from sarpdsl.language import ast as A
from sarpdsl.language.checker import check
from sarpdsl.language.printer import print_spec
from sarpdsl.language.spec import decode_spec_bytes, load_spec, parse_ast, parse_spec

SPECS = sorted((Path(__file__).resolve().parent.parent / "specs").glob("*.sarp"))
TEXTS = [p.read_text(encoding="utf-8") for p in SPECS]
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# fragments that make mutations land near real syntax
TOKENS = ["[", "]", "(", ")", "|", "..", ":", ":=", "=", ",", "@", "Δ", "<", "<=", "==", "≥", "-", "+", "*", "/", "\n",
          " ", "t", "ch=9", "0", "31", "1e999", "-1", "kPa", "m/s", "deg", "and", "forall", "in", "margin", "tolerance",
          "weight", "certify", "over", "around samples eps", "ensure", "repair {", "}", "signal", "const", "state", "action",
          "feature", "predictor input", "max(", "min(", "sum(", "abs(", "\x00", "\t", "#", "é", "10000000000"]  # fmt: skip


def _only_spec_errors(text: str) -> None:
    try:
        parse_spec(text, "<fuzz>")
    except SpecError as exc:
        assert str(exc)  # a message, always
        assert "Traceback" not in str(exc)


@FUZZ
@given(st.text(max_size=400))
def test_arbitrary_text(text: str) -> None:
    _only_spec_errors(text)


@FUZZ
@given(st.binary(max_size=400))
def test_arbitrary_bytes(data: bytes) -> None:
    try:
        parse_spec(decode_spec_bytes(data, "<bytes>"), "<bytes>")
    except SpecError:
        pass


@st.composite
def mutated(draw: st.DrawFn) -> str:
    text = draw(st.sampled_from(TEXTS))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        kind = draw(st.sampled_from(["insert", "delete", "replace", "dup_line"]))
        if kind == "insert":
            text = text[:i] + draw(st.sampled_from(TOKENS) | st.text(max_size=3)) + text[i:]
        elif kind == "delete":
            j = draw(st.integers(i, min(len(text), i + 12)))
            text = text[:i] + text[j:]
        elif kind == "replace":
            j = draw(st.integers(i, min(len(text), i + 4)))
            text = text[:i] + draw(st.sampled_from(TOKENS)) + text[j:]
        else:
            lines = text.split("\n")
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
            text = "\n".join(lines)
    return text


@FUZZ
@given(mutated())
def test_mutated_valid_specs(text: str) -> None:
    _only_spec_errors(text)


@FUZZ
@given(specs)
def test_generated_asts_through_the_checker(spec: A.Spec) -> None:
    # random ASTs are nearly always semantically wrong: the checker must say so cleanly
    _only_spec_errors(print_spec(spec))


def test_generated_statements_on_a_valid_header() -> None:
    # a valid header makes the checker reach deeper code paths than random ASTs do
    header = TEXTS[SPECS.index(next(p for p in SPECS if p.name == "combined.sarp"))]

    @settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(specs)
    def inner(spec: A.Spec) -> None:
        _only_spec_errors(header + print_spec(spec))

    inner()


@pytest.mark.parametrize(
    "text",
    [
        "state x[4]\naction a[2]\nconstraint c: a <= 1 " + "x" * 1_000_000 + "\n",  # a 1 MB line
        "state x[4]\naction a[2]\nconstraint c: a <= " + "9" * 5000 + "\n",  # a 5000-digit number
        "state x[4]\naction a[2]\nconstraint c: a <= 1e400\n",
        "state x[10000000000]\naction a[2]\n",
        "state x[t=100000, ch=1000]\naction a[2]\n",
        "state x[4]\naction a[2]\nconstraint c: forall t in 1..10000000000: a[1] <= t\n",
        "state x[4]\naction a[2]\nconstraint c: " + " + ".join(["a[1]"] * 3_000) + " <= 1\n",  # a long flat sum
        "state x[4]\naction a[2]\n" + "constraint: a <= 1\n" * 1_000,  # many statements
        "\ufeffstate x[4]\naction a[2]\nconstraint c: a <= 1\n",  # a byte-order mark is fine
        "state x[4]\naction a[2]\nconst big = 1e15 * 1e15 * 1e300 * 1e300\nconstraint c: a <= big\n",  # overflow to inf
        "state x[4]\naction a[2]\nconst z = 0\nconstraint c: a <= 1 / z\n",
        "state x[4]\naction a[2]\nconstraint c: " + "".join(f"forall k{i} in 1..1: " for i in range(5000)) + "a[1] <= 1\n",
        "state x[4]\naction a[2]\nconstraint c: " + " and ".join(["a[1] <= 1"] * 2000) + "\n",
        "state x[4]\naction a[2]\nconstraint c: " + " <= ".join(["a[1]"] * 1000) + "\n",
        "state x[4]\naction a[2]\nconstraint c: " + "q" * 100_000 + " <= 1\n",  # a 100k-character name
        "state x[4]\naction a[2]\nconstraint c: a \x01<= 1\x7f\n",  # control characters
        "state x[4]\r\naction a[2]\r\nconstraint c: a <= 1\r\n",  # CRLF line ends are fine
        "",
    ],
    ids=[
        *("1MB-line", "5000-digits", "1e400", "huge-axis", "huge-tensor", "huge-forall", "long-sum", "many-stmts", "bom"),
        *("overflow", "div-zero", "5000-foralls", "2000-ands", "1000-chain", "long-name", "control-chars", "crlf", "empty"),
    ],
)
def test_pathological_inputs_fail_fast_and_clean(text: str) -> None:
    t0 = time.perf_counter()
    try:
        parse_spec(text, "<patho>")
    except SarpError as exc:
        assert isinstance(exc, SpecError) and str(exc).startswith("<patho>")
    assert time.perf_counter() - t0 < 60  # generous: a hang would take forever


def test_checker_is_linear_in_the_length_of_a_sum() -> None:
    # AST built directly (no parser time): 20k terms took minutes when each `+` copied all terms
    text = "state x[4]\naction a[2]\nconstraint c: a[1] + a[2] <= 1\n"
    base = parse_ast(text)
    decl = base.statements[2]
    assert isinstance(decl, A.ConstraintDecl) and isinstance(decl.formula, A.Conj)
    cmp = decl.formula.parts[0]
    assert isinstance(cmp, A.Comparison)
    term = cmp.operands[0]
    assert isinstance(term, A.BinOp)
    expr: A.Expr = term.left
    for i in range(20_000):
        expr = A.BinOp("+" if i % 2 else "-", expr, term.right)
    long_cmp = A.Comparison((expr, cmp.operands[1]), cmp.ops, None, None)
    spec = A.Spec((*base.statements[:2], A.ConstraintDecl("constraint", "c", long_cmp, None)), path="<long>", source=text)
    t0 = time.process_time()
    checked = check(spec)
    assert time.process_time() - t0 < 20
    assert len(checked.constraints) == 1


@pytest.mark.slow
@pytest.mark.parametrize(
    "text",
    [
        "state x[4]\naction a[2]\nconstraint c: " + " + ".join(["a[1]"] * 50_000) + " <= 1\n",
        "state x[4]\naction a[2]\n" + "constraint: a <= 1\n" * 20_000,
    ],
    ids=["50k-term-sum", "20k-stmts"],
)
def test_large_inputs_scale_linearly(text: str) -> None:
    # about 1 ms of CPU per statement or term; a quadratic pass (the checker once copied every
    # sum's terms at each `+`) would take minutes here
    t0 = time.process_time()
    parse_spec(text, "<big>")
    assert time.process_time() - t0 < 120


def test_binary_file_and_missing_file(tmp_path: Path) -> None:
    f = tmp_path / "model.sarp"
    f.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(SpecError, match=r"invalid UTF-8|NUL byte"):
        load_spec(f)
    with pytest.raises(SpecError, match="cannot read spec file"):
        load_spec(tmp_path / "missing.sarp")
    with pytest.raises(SpecError, match="cannot read spec file"):
        load_spec(tmp_path)  # a directory


def test_oversized_and_endless_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sarpdsl.language.spec as spec_mod

    monkeypatch.setattr(spec_mod, "MAX_SPEC_BYTES", 1000)
    f = tmp_path / "big.sarp"
    f.write_text("# padding\n" * 200)
    with pytest.raises(SpecError, match="larger than the limit of 1000 bytes"):
        load_spec(f)
    if Path("/dev/zero").exists():  # endless
        with pytest.raises(SpecError, match="not a regular file"):
            load_spec("/dev/zero")
    if hasattr(os, "mkfifo"):  # opening a pipe without a writer would block forever
        fifo = tmp_path / "pipe.sarp"
        os.mkfifo(fifo)
        with pytest.raises(SpecError, match="not a regular file"):
            load_spec(fifo)
