"""Printer round trip: ``parse(print_spec(ast)) == ast`` for shipped specs and generated ASTs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from _spec_strategies import specs
from hypothesis import HealthCheck, given, settings

from sarpdsl.language import ast as A
from sarpdsl.language.parser import parse
from sarpdsl.language.printer import fmt_number, print_spec
from sarpdsl.language.spec import load_spec, parse_spec

SPECS = sorted((Path(__file__).resolve().parent.parent / "specs").glob("*.sarp"))


@pytest.mark.parametrize("path", SPECS, ids=[p.name for p in SPECS])
def test_shipped_specs_round_trip(path: Path) -> None:
    ast = parse(path.read_text(encoding="utf-8"), str(path))
    text = print_spec(ast)
    again = parse(text, "<printed>")
    assert again == ast
    assert print_spec(again) == text  # canonical form is a fixed point
    # ... and means the same: identical constraints after checking and lowering
    a, b = load_spec(path), parse_spec(text, "<printed>")
    ca, cb = (*a.constraints, *a.monitors), (*b.constraints, *b.monitors)
    assert [(c.name, c.count, c.axes, c.labels, c.unit, c.weight, c.sense, c.bound, c.margin) for c in ca] == [
        (c.name, c.count, c.axes, c.labels, c.unit, c.weight, c.sense, c.bound, c.margin) for c in cb
    ]
    x = torch.randn(5, a.layout.joint_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for c1, c2 in zip(ca, cb):
        assert torch.equal(c1.residual.evaluate(x), c2.residual.evaluate(x))


def test_canonical_forms() -> None:
    text = "state x[4]\naction a[2] deg\nconstraint c: abs(delta a) ≤ 5 deg and -(a[1] + 2) * 3 >= 0 - -a[ 2 ]@(t + 1)\n"
    printed = print_spec(parse(text))
    assert printed == "state x[4]\naction a[2] deg\nconstraint c: |Δa| <= 5 deg and -(a[1] + 2) * 3 >= 0 - -a[2]@(t+1)\n"
    assert fmt_number(5.0) == "5" and fmt_number(0.1) == "0.1" and fmt_number(1e20) == "1e+20"


def test_parenthesization_keeps_the_tree() -> None:
    cases = ["a - (b - c) <= 1", "(a - b) - c <= 1", "a / (b * c) <= 1", "-(a * b) <= 1", "-a * b <= 1", "x[(i - 1) - 1] <= 1",
             "x[i - (1 - 1)]@(t + 1) <= 1"]  # fmt: skip
    for body in cases:
        ast = parse(f"constraint c: {body}\n")
        assert parse(print_spec(ast)) == ast, body


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(specs)
def test_generated_asts_round_trip(spec: A.Spec) -> None:
    text = print_spec(spec)
    assert parse(text, "<generated>") == spec, text
