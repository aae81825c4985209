"""Semantic checks: AST -> `CheckedSpec` (resolved names, index arrays, axes and units).

The checker resolves every name, evaluates every index (1-based, inclusive ranges)
into vectorised arrays of joint-vector positions, and checks units, axes and sizes.
It raises `SpecSemanticError` with a position and a hint for anything wrong:
undefined or duplicate names, indices out of range, empty ranges, unit mismatch,
shape/axis mismatch, non-finite or absurd numbers, too large expansions.

Values inside a formula (`Val`) are linear combinations of *atoms* (gathers, ``|.|``,
reductions) over named axes: first the quantified variables in scope (``forall``), then
the value's *free* axes (kept axes of the signals it reads). `sarpdsl.language.lower` turns
them into IR expressions of shape (K,).

One class per concern, each in its own module and each a subclass of the ones it calls:
`check_base` (names in scope, source text, errors, limits) -> `check_index` (indices and
selections) -> `check_exprs` (values, units, axes) -> `check_decls` (declarations and
`repair { }` options) and `check_constraints` (formulas, comparisons, `certify` domains).
This module joins them and runs the one pass over the statements.
"""

from __future__ import annotations

import numpy as np

from sarpdsl.ir.layout import Layout
from sarpdsl.ir.span import Span
from sarpdsl.ir.spec import RepairOptions
from sarpdsl.language import ast as A
from sarpdsl.language.check_base import DEFAULT_STRICT_MARGIN, MAX_ABS_NUMBER, MAX_INSTANCES, MAX_TENSOR_SIZE
from sarpdsl.language.check_constraints import ConstraintChecker
from sarpdsl.language.check_decls import DeclChecker
from sarpdsl.language.checked import (
    AbsAtom,
    Axis,
    CheckedAtom,
    CheckedConstraint,
    CheckedDomain,
    CheckedSpec,
    Leaf,
    Lin,
    RedAtom,
    Val,
)
from sarpdsl.language.units import unit_name

__all__ = [
    "check",
    "CheckedSpec",
    "CheckedConstraint",
    "CheckedAtom",
    "CheckedDomain",
    "Axis",
    "Lin",
    "Leaf",
    "AbsAtom",
    "RedAtom",
    "Val",
    "unit_name",
    "MAX_TENSOR_SIZE",
    "MAX_INSTANCES",
    "MAX_ABS_NUMBER",
    "DEFAULT_STRICT_MARGIN",
]


class _Checker(DeclChecker, ConstraintChecker):
    """The whole checker: one pass over the statements (`run`), each kind checked by its mixin."""

    # -- pass over statements
    def run(self) -> CheckedSpec:
        stmts = self.spec.statements
        for s in stmts:
            if isinstance(s, A.TensorDeclS):
                self.tensor(s)
        for role in ("state", "action"):
            if role not in self.tensors:
                raise self.err(
                    f"the spec declares no {role} tensor",
                    Span(self.path, 1, 1, 1, 1) if self.source else None,
                    hint=f"add e.g. `{role} {'obs[14]' if role == 'state' else 'act[2]'}`",
                )
        feature = self.tensors.get("feature")
        self._tensor_infos()
        # names resolve in order of declaration, except tensors (declared first, above)
        strict_margin: float | None = None
        options: RepairOptions | None = None
        predictor: np.ndarray | None = None
        predictor_span: Span | None = None
        pending: list[A.Stmt] = []
        per_constraint: list[A.RepairOption] = []
        for s in stmts:
            if isinstance(s, A.ConstDecl):
                self.const(s)
            elif isinstance(s, A.SignalDecl):
                self.signal(s)
            elif isinstance(s, A.PredictorDecl):
                if predictor is not None:
                    raise self.err(
                        "the predictor input is declared twice", s.span, hint="keep one `predictor input = [...]` line"
                    )
                predictor, predictor_span = self.predictor(s), s.span
            elif isinstance(s, A.StrictMarginDecl):
                if strict_margin is not None:
                    raise self.err("`strict_margin` is set twice", s.span, hint="keep one `strict_margin = ...` line")
                strict_margin = self.number(s.value, s.span, "strict_margin")
                if strict_margin <= 0:
                    raise self.err("`strict_margin` must be > 0", s.span, hint="a strict `<` needs a positive margin")
            elif isinstance(s, A.RepairBlock):
                if options is not None:
                    raise self.err("the spec has two `repair { ... }` blocks", s.span, hint="merge them into one")
                options = self.repair(s)
                per_constraint = [o for o in s.options if o.target is not None]
            else:
                pending.append(s)
        if feature is not None and predictor is None:
            raise self.err(
                f"feature `{feature.name}` is declared, but not how the predictive model's input is built",
                feature.span,
                hint=f"add e.g. `predictor input = [{self.tensors['state'].name}, {self.tensors['action'].name}]`",
            )
        if feature is None and predictor is not None:
            raise self.err(
                "`predictor input` is declared, but no feature tensor (the predictive model's output)",
                predictor_span,
                hint="add e.g. `feature pred[t=30, ch=8]`, or remove the predictor input for an action-only spec",
            )
        self.layout = Layout(
            state=self.tensors["state"],
            action=self.tensors["action"],
            feature=feature,
            predictor_input=predictor,
            predictor_span=predictor_span,
        )
        self.strict_margin = DEFAULT_STRICT_MARGIN if strict_margin is None else strict_margin
        constraints: list[CheckedConstraint] = []
        cnames: dict[str, Span] = {}
        count = 0
        for s in pending:
            if isinstance(s, A.ConstraintDecl):
                count += 1
                name = s.name or (f"c{count}" if s.kind == "constraint" else f"m{count}")
                if name in cnames:
                    raise self.err(
                        f"constraint `{name}` is already declared at {cnames[name]}",
                        s.span,
                        hint=_rename_hint(s.kind, name, s.name is None, cnames),
                    )
                cnames[name] = s.span
                if s.weight is not None:
                    self.weighted.add(name)
                constraints.append(self.constraint(s, name))
        constraints = self.per_constraint_options(per_constraint, constraints)
        domains: list[CheckedDomain] = []
        dnames: dict[str, Span] = {}
        for s in pending:
            if isinstance(s, A.CertifyDecl):
                if s.name in dnames:
                    raise self.err(
                        f"certify domain `{s.name}` is already declared at {dnames[s.name]}",
                        s.span,
                        hint=_rename_hint("certify", s.name, False, dnames),
                    )
                dnames[s.name] = s.span
                domains.append(self.domain(s, cnames))
        return CheckedSpec(
            path=self.path,
            source=self.source,
            ast=self.spec,
            layout=self.layout,
            signals={n: s.info for n, s in self.syms.items() if s.info is not None},
            constants={n: s.value for n, s in self.syms.items() if s.kind == "const"},
            constraints=tuple(constraints),
            domains=tuple(domains),
            options=options or RepairOptions(),
            strict_margin=self.strict_margin,
        )


def _rename_hint(kind: str, name: str, unnamed: bool, taken: dict[str, Span]) -> str:
    """``give it another name, e.g. `constraint c_2:` `` (a suggestion not taken yet)."""
    n = 2
    while f"{name}_{n}" in taken:
        n += 1
    new = f"{kind} {name}_{n}:"
    if unnamed:
        return f"an unnamed {kind} is called `{name}` after its position; name it, e.g. `{new}`"
    return f"names must be unique; give it another name, e.g. `{new}`"


def check(spec: A.Spec) -> CheckedSpec:
    """Check a parsed spec. Raises `SpecSemanticError` with position and hint."""
    c = _Checker(spec)
    return c.run()
